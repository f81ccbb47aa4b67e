"""Policy speed: cached v_s vs recomputing the frozen encoder per training step; policy head vs DDPM sampling.

Prints, in one run (all numbers measured here, medians over ``--repeats``):

0. **the throughput levers** (issue 22): the cached training step and the full actor of the preset as it was
   before them (:data:`LEVERS_OFF`, and the balls max-pooled and the feature propagations interpolated by torch's
   ops instead of the compiled ``point_kernels.max_middle`` and ``interpolate``) against the preset as it is now, built from the same seed and alternated in
   this process. Goal: the new step ≥ 2× faster (CPU time), the new actor ≤ 15 ms (the old actor runs the frozen
   encoder as its module in float32, the new one its folded inference form, ``voxel_unet3d.FoldedUNet3D``, in the
   arithmetic of ``train.encoder_precision``). Beside them, the frozen encoder's batch-1 forward with its large
   transposed convs through PyTorch's native kernel and through oneDNN (both as modules), and in its folded form from
   channels-last voxels, in float32 and in bfloat16.
1. **train step** (sample-free: forward + backward + Adam on one batch of ``train.batch_size``)
   reading cached ``SEMANTIC_FEATURES`` vs recomputing them every step through the frozen
   3D encoder (voxelise the full observation, 3D UNet, trilinear sampling) — the
   baselines' way. Goal ≥ 10×.
2. **action latency** for one observation: the policy MLP head (+ argmax decoding) vs
   ``diffusion.num_inference_steps``-step DDPM sampling, both from the same v_f; and the
   full actors (point sampling + encoder + PointNeXt + fusion + head / sampler). Goal ≥ 50×
   for head vs sampling.
3. **train_policy throughput**: steps/s of a real :func:`dnact_rl.train.train_policy` run
   (``--train-steps`` steps) on a small synthetic keyframe dataset with cached v_s and the
   preset's point pool, so the data path — replay-buffer sampling, point-pool draws,
   collation — is in the number. Where the preset augments (paper: v_s recomputed through the frozen
   encoder on every moved batch), the run turns augmentation off (``train.augment=False``) and keeps the
   cached v_s; line [1] gives the recompute cost. Beside it, the data path alone (replay-buffer sample + point-pool
   draw of one batch) on the clock of [1] and [2].

4. with ``--workdir`` (a main job's run folder): **the train stage on its real keyframes** — ``train_policy`` of the
   preset with the levers off (:data:`LEVERS_OFF`, and the threads of the preset before them) and as shipped,
   ``--train-steps`` steps each, alternated three times in this process: the main job's steps/s, old and new, in one run.

[1] also prints the cached step with the compiled point kernels against the torch / NumPy index ops they
replaced (``dnact_rl.modules.point_kernels``; alternated in this process) and the minor page faults of a cached step (``dnact_rl.runtime.retain_freed_memory``
keeps them near zero on glibc; ``DNACT_RETAIN_FREED_MEMORY=0`` shows glibc's default).

Inputs are synthetic observations of the preset's camera / image sizes (speed does not
depend on the content). Wall-clock medians (``--cpu-time``: CPU-time medians of [1] and [2],
which with ``--threads 1`` leave out the time other jobs hold the core; [3] stays wall-clock):
on a CPU shared with other jobs compare the ratios of one run, not absolute times across runs. Usage::

    python benchmarks/bench_policy.py --preset tiny
    python benchmarks/bench_policy.py --preset paper --batch-size 2 --repeats 2
    python benchmarks/bench_policy.py --preset tiny --set policy.hidden_dim=64 --only-levers   # try a lever
"""
from __future__ import annotations

import argparse
import logging
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from dnact_rl import keys as K  # noqa: E402
from dnact_rl.agent import (ActionDecoder, DiffusionActionSampler, DNActModel, SemanticFeatures, head_in_keys, make_actor,  # noqa: E402
                            encoder_arithmetic, make_network, semantic_features)
from dnact_rl.config import PRESETS, make_config  # noqa: E402
from dnact_rl.data.points import sample_points  # noqa: E402
from dnact_rl.modules import point_kernels  # noqa: E402
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D  # noqa: E402
from dnact_rl.objectives.dnact_loss import DNActLoss  # noqa: E402
from dnact_rl.runtime import autocast_dtype, retain_freed_memory  # noqa: E402
from dnact_rl.train import make_optimizer, parameter_counts, train_policy, train_step  # noqa: E402


#: the training-speed levers of issue 22 at the values that give the model and arithmetic from before them
#: (``[0]`` compares the preset against itself with these)
LEVERS_OFF = {"train.precision": "fp32", "train.point_views": 0, "train.encoder_precision": "fp32",
              "pointnext.pool_norm": "before", "fusion.pool_norm": "before"}
#: ``train.threads`` of the tiny preset before issue 22 (torch's default: one per core), for [4]
THREADS_BEFORE = {"tiny": 0}


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


_clock = time.perf_counter  # --cpu-time: time.process_time (this process's CPU seconds)


def _median_time(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync()
        t0 = _clock()
        fn()
        _sync()
        times.append(_clock() - t0)
    return statistics.median(times)


def synthetic_batch(cfg, batch: int, seed: int = 0) -> TensorDict:
    """Observation + targets of ``batch`` keyframe samples with the preset's cameras and image size."""
    g = torch.Generator().manual_seed(seed)
    C, S = len(cfg.env.camera_names), cfg.env.image_size
    lo, hi = torch.tensor(cfg.env.bounds)
    n, T = cfg.pointnext.num_points, cfg.demos.action_seq_len
    pm = lo + (hi - lo) * torch.rand(batch, C, S, S, 3, generator=g)
    mask = torch.rand(batch, C, S, S, generator=g) > 0.3
    rgb = torch.randint(0, 256, (batch, C, S, S, 3), generator=g, dtype=torch.uint8)
    pts, cols = zip(*(sample_points(pm[i], mask[i], rgb[i], n, g) for i in range(batch)))
    return TensorDict({
        K.POINT_MAP: pm, K.POINT_MASK: mask, K.RGB: rgb, K.POINTS: torch.stack(pts), K.POINT_RGB: torch.stack(cols),
        K.PROPRIO: torch.randn(batch, 18, generator=g), K.LANG_EMB: torch.randn(batch, cfg.features.language_embed_dim, generator=g),
        K.TARGET_TRANS: lo + (hi - lo) * torch.rand(batch, 3, generator=g), K.TARGET_ROT: torch.randint(0, 72, (batch, 3), generator=g),
        K.TARGET_OPEN: torch.randint(0, 2, (batch,), generator=g), K.TARGET_COLLISION: torch.randint(0, 2, (batch,), generator=g),
        K.ACTION_SEQ: torch.rand(batch, T, 9, generator=g) * 2 - 1,
    }, batch_size=[batch])


def synthetic_dataset(cfg, tasks: int = 3, per_task: int = 8, seed: int = 0) -> TensorDict:
    """``tasks × per_task`` keyframe samples as ``train_policy`` reads them: a point pool of
    ``train.point_pool × pointnext.num_points`` points with cached v_s, one instruction per task."""
    g = torch.Generator().manual_seed(seed)
    n, T = tasks * per_task, cfg.demos.action_seq_len
    pool = cfg.pointnext.num_points * cfg.train.point_pool
    lo, hi = torch.tensor(cfg.env.bounds)
    centre = (lo + hi) / 2
    lang = torch.randn(tasks, cfg.features.language_embed_dim, generator=g)
    task = torch.arange(tasks).repeat_interleave(per_task)
    return TensorDict({
        K.POINTS: centre + 0.3 * (torch.rand(n, pool, 3, generator=g) - 0.5), K.POINT_RGB: torch.rand(n, pool, 3, generator=g),
        K.SEMANTIC_FEATURES: torch.randn(n, pool, cfg.encoder.out_channels, generator=g),
        K.PROPRIO: torch.randn(n, 18, generator=g), K.LANG_EMB: lang[task], K.TASK_ID: task,
        K.TARGET_TRANS: centre + 0.1 * (torch.rand(n, 3, generator=g) - 0.5), K.TARGET_ROT: torch.randint(18, 54, (n, 3), generator=g),
        K.TARGET_OPEN: torch.randint(0, 2, (n,), generator=g), K.TARGET_COLLISION: torch.randint(0, 2, (n,), generator=g),
        K.ACTION_SEQ: torch.rand(n, T, 9, generator=g) * 2 - 1,
    }, batch_size=[n])


def page_faults(fn, repeats: int) -> float:
    """Minor page faults of one ``fn()`` call (mean over ``repeats`` after a warm-up call)."""
    fn()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(repeats):
        fn()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / repeats


def kernels_ab(fn, repeats: int, rounds: int = 4) -> tuple[float, float]:
    """Median time of ``fn`` with the compiled point kernels and without (the torch / NumPy ops they replace),
    alternated over ``rounds`` in this process: ``(with, without)``."""
    times: dict[bool, list[float]] = {True: [], False: []}
    try:
        for _ in range(rounds):
            for on in (True, False):
                point_kernels.AVAILABLE = on
                times[on].append(_median_time(fn, repeats))
    finally:
        point_kernels.AVAILABLE = True
    return statistics.median(times[True]), statistics.median(times[False])


def data_path_seconds(cfg, repeats: int) -> float:
    """Median time of the data path of one ``train_policy`` step: replay-buffer sample + point-pool draw."""
    from dnact_rl.data.replay import make_replay_buffer
    from dnact_rl.train import subsample_points

    buffer = make_replay_buffer(synthetic_dataset(cfg), cfg, seed=0)
    return _median_time(lambda: subsample_points(buffer.sample(), cfg.pointnext.num_points), repeats)


def train_policy_steps_per_second(cfg, steps: int) -> tuple[float, dict]:
    """Steps/s of ``train_policy`` over ``steps`` steps (its own mean step time: sampling to Adam) and the overrides used."""
    over = {"train.iterations": steps, "train.log_every": steps, "train.checkpoint_every": steps}
    if cfg.train.augment:
        over["train.augment"] = False  # cached v_s: no frozen encoder in the loop (line [1] prices it)
    run_cfg = cfg.replace(**over)
    with tempfile.TemporaryDirectory() as out:
        result = train_policy(run_cfg, synthetic_dataset(run_cfg), out, progress=False)
    return 1.0 / result.metrics["step_seconds"], {k: v for k, v in over.items() if not k.endswith(("_every", "iterations"))}


def _parts(cfg, device: torch.device, seed: int = 0):
    """Encoder, model, optimizer, cached-v_s loss, one observation batch and its cached-v_s copy of ``cfg`` (same seed →
    same inputs)."""
    torch.manual_seed(seed)
    encoder = VoxelUNet3D(cfg.encoder)
    semantic = semantic_features(cfg, encoder).to(device)
    model = DNActModel(cfg).to(device)
    batch = synthetic_batch(cfg, cfg.train.batch_size).to(device)
    with torch.no_grad():
        cached = batch.exclude(K.POINT_MAP, K.POINT_MASK, K.RGB)
        cached[K.SEMANTIC_FEATURES] = semantic(batch[K.POINT_MAP], batch[K.POINT_MASK], batch[K.RGB], batch[K.POINTS])
        if cfg.train.point_views:  # the neighbours come with the batch (train.point_views computes them with the dataset)
            points = cached[K.POINTS]
            cached[K.POINT_PLAN] = TensorDict(model.point_encoder.pointnext.plan(points) | model.fusion.plan(points),
                                              batch_size=cached.batch_size)
    opt = make_optimizer(cfg, model.parameters())
    autocast, _ = autocast_dtype(cfg.train.precision, device.type)
    loss = DNActLoss(make_network(cfg, model, planned=bool(cfg.train.point_views)), model.noise_predictor, weights=cfg.loss,
                     diffusion=cfg.diffusion, autocast=autocast)
    return encoder, model, opt, loss, batch, cached


def _pool_kernels(on: bool) -> None:
    """The balls' max pool and the propagations' interpolation through the compiled kernels (the preset as it is) or
    through torch's ops (as before issue 22): ``point_kernels.MAX_POOL`` and ``INTERPOLATE``."""
    point_kernels.MAX_POOL = point_kernels.INTERPOLATE = on


def levers_ab(old_cfg, new_cfg, device: torch.device, repeats: int, rounds: int = 10) -> dict[str, tuple[float, float]]:
    """Median cached train step and full actor (policy head) of ``old_cfg`` and ``new_cfg``, alternated over
    ``rounds``: ``{"step": (old, new), "actor": (old, new)}`` in seconds of :data:`_clock`."""
    runs = {}
    for name, cfg in (("old", old_cfg), ("new", new_cfg)):
        encoder, model, opt, loss, batch, cached = _parts(cfg, device)
        actor = make_actor(cfg, encoder, model).eval()
        for sem in actor.modules():  # the old actor's encoder as the module itself, not its folded inference form
            if isinstance(sem, SemanticFeatures):
                sem.fold = name == "new"
        obs = batch[0].select(K.POINT_MAP, K.POINT_MASK, K.RGB, K.PROPRIO, K.LANG_EMB)
        kernel = name == "new"  # the old build pools and interpolates with torch's ops

        def step(lo=loss, o=opt, c=cached, kernel=kernel):
            _pool_kernels(kernel)
            return train_step(lo, o, c)

        @torch.no_grad()
        def act(a=actor, ob=obs, kernel=kernel):
            _pool_kernels(kernel)
            return a(ob.clone())

        runs[name] = (step, act)
    times: dict[str, dict[str, list[float]]] = {"step": {"old": [], "new": []}, "actor": {"old": [], "new": []}}
    for _ in range(rounds):
        for name, (step, act) in runs.items():
            times["step"][name].append(_median_time(step, repeats))
            times["actor"][name].append(_median_time(act, repeats))
    _pool_kernels(True)
    return {k: (statistics.median(v["old"]), statistics.median(v["new"])) for k, v in times.items()}


def encoder_ab(cfg, device: torch.device, repeats: int, rounds: int = 6) -> tuple[float, float, float | None, float | None]:
    """Median batch-1 forward of the frozen 3D encoder of ``cfg`` (eval mode, no autograd: the actor's and the v_s
    cache's) as a module with its large transposed convs through PyTorch's native kernel (as before) and through
    oneDNN (``voxel_unet3d.conv_transpose3d``), and in its folded inference form (``voxel_unet3d.FoldedUNet3D``, from
    channels-last voxels) in float32 and in bfloat16 (``None`` where they cannot run), alternated over ``rounds``:
    ``(native, onednn, folded, folded_bf16)`` in seconds of :data:`_clock`."""
    from dnact_rl.modules import voxel_unet3d

    torch.manual_seed(0)
    encoder = VoxelUNet3D(cfg.encoder).to(device).eval()
    R = cfg.voxel.resolution
    voxels = torch.rand(1, encoder.in_channels, R, R, R, device=device)
    can_fold = voxel_unet3d.ONEDNN_POINTWISE_AVAILABLE and device.type == "cpu"
    folded = voxel_unet3d.FoldedUNet3D(encoder) if can_fold else None
    folded_bf16 = voxel_unet3d.FoldedUNet3D(encoder, torch.bfloat16) if can_fold else None
    voxels_last = voxels.contiguous(memory_format=torch.channels_last_3d)
    times: dict[str, list[float]] = {"native": [], "onednn": [], "folded": [], "folded_bf16": []}
    on = voxel_unet3d.ONEDNN_TRANSPOSED_AVAILABLE
    try:
        with torch.no_grad():
            for _ in range(rounds):
                for onednn in (False, True):
                    voxel_unet3d.ONEDNN_TRANSPOSED_AVAILABLE = onednn and on
                    times["onednn" if onednn else "native"].append(_median_time(lambda: encoder(voxels), repeats))
                if folded is not None:
                    times["folded"].append(_median_time(lambda: folded(voxels_last), repeats))
                    times["folded_bf16"].append(_median_time(lambda: folded_bf16(voxels_last), repeats))
    finally:
        voxel_unet3d.ONEDNN_TRANSPOSED_AVAILABLE = on
    return (statistics.median(times["native"]), statistics.median(times["onednn"]),
            statistics.median(times["folded"]) if folded is not None else None,
            statistics.median(times["folded_bf16"]) if folded is not None else None)


def _overrides(pairs: list[str]) -> dict:
    import ast

    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {pair!r}")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


def real_train_rates(cfg, old_cfg, workdir: str, steps: int, rounds: int = 3) -> tuple[list[float], list[float]]:
    """Steps/s of ``train_policy`` on the keyframes of the main job in ``workdir`` (its collect and pretrain stages
    for ``cfg``), ``old_cfg`` and ``cfg`` alternated ``rounds`` times: ``(old rates, new rates)``."""
    from dnact_rl.features.language import make_language_encoder
    from dnact_rl.pipeline import stage_dir
    from dnact_rl.pretrain import load_encoder
    from dnact_rl.train import training_dataset

    over = {"train.iterations": steps, "train.log_every": steps, "train.checkpoint_every": steps}
    store = stage_dir(workdir, cfg, "collect") / "store"
    encoder_dir = stage_dir(workdir, cfg, "pretrain") / "run" / "encoder"
    if not store.is_dir() or not encoder_dir.is_dir():
        raise SystemExit(f"--workdir {workdir}: no collect / pretrain stage of preset {cfg.preset} there ({store}, {encoder_dir})")
    encoder = load_encoder(encoder_dir)
    dataset = training_dataset(store, cfg, make_language_encoder(cfg.features), progress=False)
    rates: dict[str, list[float]] = {"old": [], "new": []}
    for _ in range(rounds):
        for name, c in (("old", old_cfg), ("new", cfg)):
            _pool_kernels(name == "new")  # the old build: torch's pool and interpolation
            with tempfile.TemporaryDirectory() as out:
                result = train_policy(c.replace(**over), dataset.clone(), out, encoder=encoder, progress=False)
            rates[name].append(1.0 / result.metrics["step_seconds"])
    _pool_kernels(True)
    return rates["old"], rates["new"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny", choices=PRESETS)
    ap.add_argument("--batch-size", type=int, default=None, help="training batch (default: the preset's train.batch_size)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--train-steps", type=int, default=30, help="steps of the train_policy run in [3] (0 = skip)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides of the 'new' build (e.g. policy.hidden_dim=64), on top of the preset")
    ap.add_argument("--only-levers", action="store_true", help="print [0] (and [4]) only")
    ap.add_argument("--workdir", default=None, help="a main job's run folder: [4] trains on its keyframes, old vs new")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time [1] and [2] in this process's CPU seconds (time.process_time), not wall-clock: with "
                         "--threads 1 on a CPU other jobs share, the compute without the time spent preempted")
    args = ap.parse_args(argv)
    global _clock
    _clock = time.process_time if args.cpu_time else time.perf_counter
    logging.basicConfig(level=logging.WARNING)
    if args.threads:
        torch.set_num_threads(args.threads)
    over = {"train.batch_size": args.batch_size} if args.batch_size else {}
    cfg = make_config(args.preset, **over, **_overrides(args.set))
    device = torch.device(args.device)
    retained = retain_freed_memory()  # already set by `import dnact_rl`; idempotent, says whether it holds
    old_cfg = cfg.replace(**LEVERS_OFF)
    changed = {k: v for k, v in LEVERS_OFF.items() if old_cfg.to_dict()[k.split(".")[0]][k.split(".")[1]]
               != cfg.to_dict()[k.split(".")[0]][k.split(".")[1]]}
    ab = levers_ab(old_cfg, cfg, device, args.repeats)
    (s_old, s_new), (a_old, a_new) = ab["step"], ab["actor"]
    print(f"[0] throughput levers at {args.preset} ({torch.get_num_threads()} threads, {'CPU time' if args.cpu_time else 'wall-clock'}): "
          f"old = the preset with {changed or 'no lever changed'}, new = {cfg.train.precision} arithmetic, "
          f"train.point_views={cfg.train.point_views} "
          f"({autocast_dtype(cfg.train.precision, device.type)[1]}), frozen encoder "
          f"{encoder_arithmetic(cfg)[1]}, pool_norm pointnext={cfg.pointnext.pool_norm} fusion={cfg.fusion.pool_norm}; "
          f"old pools the balls and interpolates with torch's ops, new with the compiled kernels")
    print(f"  cached train step   old {s_old * 1e3:8.1f} ms   new {s_new * 1e3:8.1f} ms   {s_old / s_new:5.2f} x   (goal >= 2x)")
    print(f"  full actor          old {a_old * 1e3:8.1f} ms   new {a_new * 1e3:8.1f} ms   {a_old / a_new:5.2f} x   (goal: new <= 15 ms)")
    e_old, e_new, e_fold, e_bf16 = encoder_ab(cfg, device, args.repeats)
    folded_text = (f"; folded (BatchNorm in the weights, fused oneDNN blocks, channels-last) {e_fold * 1e3:.1f} ms, "
                   f"{e_new / e_fold:.2f} x the module, in bf16 {e_bf16 * 1e3:.1f} ms ({e_fold / e_bf16:.2f} x float32 folded)"
                   if e_fold is not None else "; no folded form on this device")
    print(f"  frozen 3D encoder, batch 1: as a module, transposed convs native {e_old * 1e3:.1f} ms, oneDNN "
          f"{e_new * 1e3:.1f} ms, {e_old / e_new:.2f} x{folded_text}")
    if args.workdir:
        old_real = old_cfg.replace(**({"train.threads": THREADS_BEFORE[args.preset]} if args.preset in THREADS_BEFORE else {}))
        old_r, new_r = real_train_rates(cfg, old_real, args.workdir, max(args.train_steps, 50))
        print(f"[4] train stage on {args.workdir}'s keyframes ({max(args.train_steps, 50)} steps each, alternated, wall-clock): "
              f"old (train.threads={old_real.train.threads}, {old_real.train.precision}, point_views={old_real.train.point_views}) "
              f"{' / '.join(f'{r:.2f}' for r in old_r)} steps/s, new (train.threads={cfg.train.threads}, {cfg.train.precision}, point_views={cfg.train.point_views}) "
              f"{' / '.join(f'{r:.2f}' for r in new_r)}: {statistics.median(new_r) / statistics.median(old_r):.2f} x (goal >= 2x)")
    if args.only_levers:
        return 0
    encoder, model, opt, loss_cached, batch, cached = _parts(cfg, device)
    semantic = semantic_features(cfg, encoder).to(device)
    counts = parameter_counts(cfg, model, encoder)
    B = cfg.train.batch_size
    print(f"preset {args.preset}: batch {B}, {cfg.pointnext.num_points} points, {len(cfg.env.camera_names)} cameras "
          f"{cfg.env.image_size}px, voxels {cfg.voxel.resolution}^3, {counts['total'] / 1e6:.2f}M parameters, "
          f"{torch.get_num_threads()} threads, device {device}")

    loss_recompute = DNActLoss(make_network(cfg, model, semantic), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion,
                               autocast=loss_cached.autocast)
    t_cached = _median_time(lambda: train_step(loss_cached, opt, cached), args.repeats)
    t_recompute = _median_time(lambda: train_step(loss_recompute, opt, batch), args.repeats)
    t_encoder = _median_time(lambda: semantic(batch[K.POINT_MAP], batch[K.POINT_MASK], batch[K.RGB], batch[K.POINTS]), args.repeats)
    print("\n[1] training step (forward + backward + Adam)")
    print(f"  cached v_s          {t_cached * 1e3:10.1f} ms   (goal at tiny <= 60 ms)")
    print(f"  recompute encoder   {t_recompute * 1e3:10.1f} ms   (encoder alone {t_encoder * 1e3:.1f} ms)")
    print(f"  speed-up            {t_recompute / t_cached:10.1f} x   (goal >= 10x at paper, >= 5x at tiny)")
    print(f"  page faults, cached step {page_faults(lambda: train_step(loss_cached, opt, cached), 3):7.0f}   "
          f"(glibc keeps freed memory: {retained})")
    if point_kernels.AVAILABLE and device.type == "cpu":
        with_kernels, without = kernels_ab(lambda: train_step(loss_cached, opt, cached), max(3, args.repeats // 2))
        print(f"  cached, torch / NumPy index ops {without * 1e3:6.1f} ms vs compiled kernels {with_kernels * 1e3:.1f} ms: "
              f"{without / with_kernels:.2f} x (same process, alternated)")

    model.eval()
    obs = batch[0].select(K.POINT_MAP, K.POINT_MASK, K.RGB, K.PROPRIO, K.LANG_EMB)
    with torch.no_grad():
        net_out = make_network(cfg, model)(cached[:1])
    fused = net_out[K.FUSED_FEATURE]
    head_inputs = {arg: net_out[k] for k, arg in head_in_keys(cfg).items()}
    decoder = ActionDecoder(cfg.policy.rotation_bins)
    sampler = DiffusionActionSampler(model.noise_predictor, cfg)

    @torch.no_grad()
    def head():
        return decoder(*model.heads(**head_inputs)[:4])

    @torch.no_grad()
    def diffuse():
        return sampler(fused)

    t_head = _median_time(head, max(args.repeats, 20))
    t_diff = _median_time(diffuse, args.repeats)
    actor_head = make_actor(cfg, encoder, model).eval()
    actor_diff = make_actor(cfg.replace(**{"variant.actions_from_diffusion": True}), encoder, model).eval()
    with torch.no_grad():
        t_actor_head = _median_time(lambda: actor_head(obs.clone()), args.repeats)
        t_actor_diff = _median_time(lambda: actor_diff(obs.clone()), args.repeats)
    steps = cfg.diffusion.num_inference_steps
    print(f"\n[2] action latency, one observation")
    print(f"  policy head (from v_f)        {t_head * 1e3:10.3f} ms")
    print(f"  {steps}-step DDPM (from v_f)      {t_diff * 1e3:10.3f} ms")
    print(f"  speed-up                      {t_diff / t_head:10.1f} x   (goal >= 50x)")
    print(f"  full actor, policy head       {t_actor_head * 1e3:10.1f} ms   (goal at tiny <= 15 ms)")
    print(f"  full actor, {steps}-step DDPM     {t_actor_diff * 1e3:10.1f} ms")
    print(f"  speed-up (same encoder)       {t_actor_diff / t_actor_head:10.1f} x")

    if args.train_steps > 0:
        rate, over = train_policy_steps_per_second(cfg, args.train_steps)
        print(f"\n[3] train_policy, {args.train_steps} steps on a synthetic dataset (buffer sampling, point-pool draws, "
              f"collation{', augmentation' if over.get('train.augment', cfg.train.augment) else ''}){' with ' + str(over) if over else ''}")
        clock = "CPU time" if args.cpu_time else "wall-clock"
        print(f"  steps/s                       {rate:10.2f}      ({1e3 / rate:.1f} ms a step, wall-clock; "
              f"{1e3 / rate / (t_cached * 1e3):.2f} x the cached step of [1])")
        print(f"  data path alone               {data_path_seconds(cfg, args.repeats) * 1e3:10.1f} ms   "
              f"(buffer sample + point-pool draw, {clock})")
        cores = os.cpu_count() or 1
        if cores > 1:  # train.threads: the same run on one torch thread and on one per core, alternated
            rates: dict[int, list[float]] = {1: [], cores: []}
            for _ in range(2):
                for n in rates:
                    rates[n].append(train_policy_steps_per_second(cfg.replace(**{"train.threads": n}), args.train_steps)[0])
            one, many = statistics.median(rates[1]), statistics.median(rates[cores])
            print(f"  train.threads=1 vs {cores}           {one:10.2f} vs {many:.2f} steps/s: {one / many:.2f} x "
                  f"(the preset: train.threads={cfg.train.threads}; alternated, wall-clock)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
