"""Env runtime benchmark: physics steps/s, planning time, keyframe-step time with 1 vs 4 cameras.

Prints measured numbers (no assertions):

* physics — control steps/s of ``env.step`` with ``pd_joint_pos`` and ``obs_mode="none"`` (each
  control step is ``sim_freq / control_freq`` PhysX steps), and the same through
  ``KeyframeSimulator`` with per-step recording;
* planner — collision checks/s, IK + plan time of the expert's keyframes (linear / RRT-Connect);
* point cloud — how far the fused points of a known object (SlideBlock's block, found by
  segmentation) lie outside the object's true box;
* keyframe step — wall time of one TorchRL ``env.step`` (plan + execute + settle + render +
  point map) with 1 and with 4 cameras, and their ratio; render-only time per call.

Run: ``.venv/bin/python benchmarks/bench_env.py [--task DNAct-SlideBlock-v0] [--episodes 3]``.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dnact_rl import keys  # noqa: E402
from dnact_rl.config import EnvConfig  # noqa: E402


def bench_physics(task: str, steps: int) -> dict[str, float]:
    from envs.simulator import KeyframeSimulator

    sim = KeyframeSimulator(task, EnvConfig(camera_names=("front",), image_size=32), render=False)
    sim.reset(seed=0)
    env = sim.unwrapped
    q = sim.robot_state()["qpos"][:7]
    rng = np.random.default_rng(0)
    actions = [np.concatenate([q + rng.normal(0, 0.05, 7), [1.0]]).astype(np.float32) for _ in range(steps)]
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    dt = time.perf_counter() - t
    sim.reset(seed=0)
    t = time.perf_counter()
    rec: list = []
    for a in actions:
        sim._step(a[:7], True, rec)
    dt_rec = time.perf_counter() - t
    # planner
    planner = sim.planner
    planner.sync()
    planner._activate(set(planner._obstacles))
    qs = rng.uniform(planner.lower, planner.upper, size=(2000, 7))
    t = time.perf_counter()
    for qq in qs:
        planner.is_valid(qq)
    check = (time.perf_counter() - t) / len(qs)
    plans: dict[str, list[float]] = {"linear": [], "joint_interpolation": [], "rrt_connect": []}
    ik: list[float] = []
    for seed in range(3):
        sim.reset(seed=seed)
        for a in env.expert_keyframes():
            r = sim.execute_keyframe(a)
            if not r.planner_failed:
                plans[r.method].append(r.timings["plan"])
                ik.append(r.timings["ik"])
    # forced RRT-Connect queries (the straight line disabled) between reachable poses
    rrt_forced: list[float] = []
    sim.reset(seed=0)
    original = planner._linear_path
    planner._linear_path = lambda *a, **k: None
    planner._motion_valid = lambda *a, **k: False  # no direct joint segment either
    try:
        for k in range(6):
            p = rng.uniform([-0.2, -0.25, 0.1], [0.15, 0.25, 0.4])
            r = sim.execute_keyframe(np.array([*p, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0]))
            if not r.planner_failed:
                rrt_forced.append(r.timings["plan"])
    finally:
        planner._linear_path = original
        del planner._motion_valid
    # reach accuracy: random top-down-ish poses above the table
    from dnact_rl.geometry import top_down_quat
    from dnact_rl.geometry import quat_multiply

    sim.reset(seed=1)
    errs_p, errs_r, failed = [], [], 0
    for _ in range(20):
        pos = rng.uniform([-0.2, -0.3, 0.1], [0.2, 0.3, 0.4])
        tilt = rng.uniform(-0.4, 0.4)
        quat = quat_multiply(top_down_quat(rng.uniform(-1.5, 1.5)), [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0])
        r = sim.execute_keyframe(np.array([*pos, *quat, 1.0, 0.0]))
        if r.planner_failed:
            failed += 1
        else:
            errs_p.append(r.position_error)
            errs_r.append(np.degrees(r.rotation_error))
    sim.close()
    return {
        "reach_failed": float(failed),
        "reach_pos_mm_max": 1e3 * max(errs_p) if errs_p else float("nan"),
        "reach_pos_mm_median": 1e3 * statistics.median(errs_p) if errs_p else float("nan"),
        "reach_rot_deg_max": max(errs_r) if errs_r else float("nan"),
        "control_steps_per_s": steps / dt,
        "sim_steps_per_s": steps * env.sim_freq / env.control_freq / dt,
        "recorded_control_steps_per_s": steps / dt_rec,
        "collision_check_ms": check * 1e3,
        "ik_ms_median": 1e3 * statistics.median(ik) if ik else float("nan"),
        "linear_plan_ms_median": 1e3 * statistics.median(plans["linear"]) if plans["linear"] else float("nan"),
        "expert_rrt_plans": float(len(plans["rrt_connect"])),
        "rrt_plan_ms_median": 1e3 * statistics.median(rrt_forced) if rrt_forced else float("nan"),
        "rrt_plan_ms_max": 1e3 * max(rrt_forced) if rrt_forced else float("nan"),
    }


def bench_keyframe_step(task: str, cameras: tuple[str, ...], image_size: int, episodes: int) -> dict[str, float]:
    from envs import make_env

    cfg = EnvConfig(camera_names=cameras, image_size=image_size)
    from dnact_rl.config import FeatureConfig
    from dnact_rl.features.language import make_language_encoder

    env = make_env(task, seed=0, config=cfg, language_encoder=make_language_encoder(FeatureConfig()))  # MiniLM, offline
    env.reset()  # warm-up: first render compiles the shaders
    sim = env.simulator(task)
    step_times, render_times, exec_times = [], [], []
    for ep in range(episodes):
        td = env.reset()
        for a in sim.unwrapped.expert_keyframes():
            td[keys.ACTION] = torch.as_tensor(a)
            t = time.perf_counter()
            td = env.step(td)
            step_times.append(time.perf_counter() - t)
            td = td["next"]
            if td[keys.DONE].item():
                break
    for _ in range(5):
        t = time.perf_counter()
        sim.observe()
        render_times.append(time.perf_counter() - t)
    sim.reset(seed=0)
    for a in sim.unwrapped.expert_keyframes():
        r = sim.execute_keyframe(a)
        exec_times.append(r.timings.get("total", float("nan")))
    env.close()
    return {
        "keyframe_step_s_mean": statistics.mean(step_times),
        "keyframe_steps": float(len(step_times)),
        "observe_s_mean": statistics.mean(render_times),
        "execute_only_s_mean": statistics.mean(exec_times),
    }


def bench_point_cloud(image_size: int) -> dict[str, float]:
    """SlideBlock's block seen by the 4 cameras: how far its points lie outside its true box."""
    from dnact_rl.geometry import quat_to_matrix
    from envs.simulator import KeyframeSimulator

    sim = KeyframeSimulator("DNAct-SlideBlock-v0", EnvConfig(image_size=image_size))
    outside, counts = [], []
    for seed in range(3):
        sim.reset(seed=seed)
        obs = sim.observe(segmentation=True)
        block = sim.unwrapped.block
        p, q = sim.unwrapped.actor_pose(block)
        rot = quat_to_matrix(q)
        sel = (obs["segmentation"] == int(block.per_scene_id[0])) & obs[keys.POINT_MASK]
        pts = obs[keys.POINT_MAP][sel].astype(np.float64)
        local = (pts - p) @ rot
        outside.append(np.clip(np.max(np.abs(local) - sim.unwrapped.block_half, axis=-1), 0, None))
        counts.append(len(pts))
    sim.close()
    d = np.concatenate(outside)
    return {"points": float(np.mean(counts)), "outside_max_mm": 1e3 * float(d.max()),
            "outside_p99_mm": 1e3 * float(np.percentile(d, 99)), "outside_mean_mm": 1e3 * float(d.mean())}


def save_point_cloud_png(path: str, image_size: int, seed: int = 0) -> None:
    """The four camera views and the fused, cropped point cloud (top and side view) of one scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs.simulator import KeyframeSimulator

    sim = KeyframeSimulator("DNAct-SlideBlock-v0", EnvConfig(image_size=image_size))
    obs = sim.reset(seed=seed)
    sim.close()
    names = sim.camera_names
    fig, axes = plt.subplots(2, len(names), figsize=(3.2 * len(names), 6.4))
    for c, name in enumerate(names):
        axes[0, c].imshow(obs[keys.RGB][c])
        axes[0, c].set_title(name)
        axes[0, c].axis("off")
    pts = obs[keys.POINT_MAP][obs[keys.POINT_MASK]]
    rgb = obs[keys.RGB][obs[keys.POINT_MASK]] / 255.0
    order = np.argsort(pts[:, 2])  # draw low points first so the top view shows the top
    views = [(0, 1, "top view (x, y)"), (0, 2, "side view (x, z)"), (1, 2, "front view (y, z)")]
    for k, (i, j, title) in enumerate(views[: max(1, len(names) - 1)]):
        ax = axes[1, k]
        o = order if j != 2 else np.argsort(pts[:, 1 - i if i < 2 else 0])
        ax.scatter(pts[o, i], pts[o, j], c=rgb[o], s=1, marker="s", linewidths=0)
        ax.set_title(title)
        ax.set_aspect("equal")
    for k in range(len(views), len(names)):
        axes[1, k].axis("off")
    if len(names) > len(views):
        axes[1, -1].axis("off")
    fig.suptitle(f"{sim.instruction!r}: {len(pts)} fused points inside the workspace bounds")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="DNAct-SlideBlock-v0")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--physics-steps", type=int, default=500)
    p.add_argument("--png", default=None, help="also write the camera views and the fused point cloud to this PNG")
    args = p.parse_args(argv)
    if args.png:
        save_point_cloud_png(args.png, args.image_size)
        print(f"wrote {args.png}")

    phys = bench_physics(args.task, args.physics_steps)
    print(f"task {args.task}")
    print(f"physics: {phys['control_steps_per_s']:.0f} control steps/s ({phys['sim_steps_per_s']:.0f} PhysX steps/s), "
          f"{phys['recorded_control_steps_per_s']:.0f} control steps/s with per-step recording")
    print(f"planner: collision check {phys['collision_check_ms']:.3f} ms, IK {phys['ik_ms_median']:.1f} ms, "
          f"linear plan {phys['linear_plan_ms_median']:.1f} ms (median over the expert's keyframes; "
          f"{phys['expert_rrt_plans']:.0f} of them needed RRT-Connect), "
          f"RRT-Connect {phys['rrt_plan_ms_median']:.1f} ms median / {phys['rrt_plan_ms_max']:.1f} ms max (forced, 6 queries)")
    print(f"reach: 20 random poses above the table, {phys['reach_failed']:.0f} unplannable; final TCP error median "
          f"{phys['reach_pos_mm_median']:.2f} mm, max {phys['reach_pos_mm_max']:.2f} mm / {phys['reach_rot_deg_max']:.2f} deg")
    pc = bench_point_cloud(args.image_size)
    print(f"point cloud: {pc['points']:.0f} block points per scene (4 cameras, {args.image_size}px); distance outside the "
          f"block's true box: mean {pc['outside_mean_mm']:.2f} mm, 99th percentile {pc['outside_p99_mm']:.2f} mm, "
          f"max {pc['outside_max_mm']:.2f} mm (voxel: 10 mm)")
    one = bench_keyframe_step(args.task, ("front",), args.image_size, args.episodes)
    four = bench_keyframe_step(args.task, ("front", "left_shoulder", "right_shoulder", "wrist"), args.image_size, args.episodes)
    for name, r in (("1 camera ", one), ("4 cameras", four)):
        print(f"keyframe step, {name} @ {args.image_size}px: {r['keyframe_step_s_mean'] * 1e3:.0f} ms "
              f"(observe {r['observe_s_mean'] * 1e3:.0f} ms, plan+execute {r['execute_only_s_mean'] * 1e3:.0f} ms; "
              f"{r['keyframe_steps']:.0f} steps)")
    print(f"ratio 4 cameras / 1 camera: keyframe step {four['keyframe_step_s_mean'] / one['keyframe_step_s_mean']:.2f}x, "
          f"observe {four['observe_s_mean'] / one['observe_s_mean']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
