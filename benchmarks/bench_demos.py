"""Demo collection speed, store size and keyframe quality, measured.

For each task: collect ``--demos`` expert demos into a fresh store (``--preset``, default tiny)
and print demos/minute (wall, with the physics / rendering split), the store's bytes per
keyframe sample, whether one keyframe was extracted per expert keyframe and how far the TCP
poses measured at the extracted keyframes lie from the expert's commanded ones, and (``--replay``) whether executing the stored keyframe targets through the
planner solves the task again. Ends with the load speed of the store.

    .venv/bin/python benchmarks/bench_demos.py --tasks DNAct-SlideBlock-v0 --demos 3
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    import envs
    from dnact_rl import keys
    from dnact_rl.config import PRESETS, make_config
    from dnact_rl.data.collect import collect_demos, keyframe_targets
    from dnact_rl.geometry import quaternion_angle
    from storage.demo_store import DemoStore

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=None, help="env ids (default: every task)")
    ap.add_argument("--demos", type=int, default=2, help="demos per task (default 2)")
    ap.add_argument("--preset", default="tiny", choices=PRESETS)
    ap.add_argument("--replay", action="store_true", help="also execute the stored keyframe targets and report success")
    ap.add_argument("--out", type=Path, default=None, help="store folder (default: a temporary one)")
    args = ap.parse_args(argv)

    cfg = make_config(args.preset, **{"demos.demos_per_task": args.demos})
    tasks = args.tasks or envs.list_tasks()
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_demos_")
        out = Path(tmp.name)
    else:
        out = args.out
    print(f"preset {args.preset}: {len(cfg.env.camera_names)} cameras {cfg.env.image_size}px, {args.demos} demos per task")
    print(f"{'task':28s} {'demos/min':>9s} {'physics s':>9s} {'render s':>9s} {'success':>8s} {'kf/demo':>7s} "
          f"{'bytes/kf':>9s} {'kf=expert':>9s} {'pos err mm':>10s} {'rot err°':>8s}" + (f" {'kf replay':>9s}" if args.replay else ""))
    store = DemoStore(out)
    for task in tasks:
        # one untimed warm-up simulator build + render (shader compilation) would distort the first task only
        t0 = time.perf_counter()
        rep = collect_demos(cfg, out, tasks=[task], progress=False).tasks[task]
        wall = time.perf_counter() - t0
        ids = store.episode_ids(task)
        size = sum(store.path_of(e).stat().st_size for e in ids)
        samples = sum(int(store.read_header(e)["meta"]["num_keyframe_samples"]) for e in ids)
        match, pos, rot = 0, [], []
        eps = [store.load_episode(e) for e in ids]
        for ep in eps:
            # the TCP poses measured at the extracted keyframes vs the expert's commanded keyframes
            _, _, t = keyframe_targets({k: v.numpy() for k, v in ep.steps.items()}, cfg.demos.velocity_threshold,
                                       cfg.demos.stopped_buffer, "measured")
            x = ep.extra["expert_actions"].numpy()
            if t.shape == x.shape:
                match += 1
                pos.append(np.linalg.norm(t[:, :3] - x[:, :3], axis=1).max() * 1000)
                rot.append(float(quaternion_angle(t[:, 3:7], x[:, 3:7]).max()))
        line = (f"{task:28s} {60 * rep.collected / wall if wall else float('nan'):9.2f} {rep.physics_seconds:9.1f} "
                f"{rep.render_seconds:9.1f} {rep.success_rate:8.0%} {samples / max(len(ids), 1):7.1f} "
                f"{size / max(samples, 1):9.0f} {match:4d}/{len(ids):<4d} {max(pos, default=float('nan')):10.1f} "
                f"{max(rot, default=float('nan')):8.2f}")
        if args.replay:
            from envs.simulator import KeyframeSimulator

            sim = KeyframeSimulator(task, cfg.env, render=False)
            ok = 0
            for ep in eps:
                sim.reset(seed=ep.meta["seed"], variation=ep.meta["variation"])
                for a in ep.keyframes[keys.ACTION].numpy():
                    sim.execute_keyframe(a)
                ok += sim.success()
            sim.close()
            line += f" {ok:4d}/{len(eps):<4d}"
        print(line, flush=True)
    ids = store.episode_ids()
    t0 = time.perf_counter()
    n = sum(store.load_episode(e).keyframes.batch_size[0] for e in ids)
    dt = time.perf_counter() - t0
    print(f"load (checksums verified, point cloud derived): {len(ids) / dt:.1f} episodes/s, {n / dt:.1f} keyframe samples/s")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
