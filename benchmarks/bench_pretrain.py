"""Speed of 3D-encoder pretraining pieces at the tiny and paper presets (CPU unless --device).

Prints, per preset: encoder parameters, encoder forward time (eval, no grad) at the preset
resolution, rendering throughput (rays/s through the feature field, forward only and
forward+backward of a full training step with the preset's samples per ray) and voxelisation
time of a 4-camera keyframe. Every number is measured here; nothing is asserted.

    .venv/bin/python benchmarks/bench_pretrain.py [--presets tiny paper] [--repeats 3] [--threads 2]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch


#: (wall s, process CPU s) of every timed call, for the contention note printed at the end
_CPU: list[tuple[float, float]] = []


def _time(fn, repeats: int) -> float:
    """Median wall-clock seconds of ``fn`` over ``repeats`` calls after one warm-up."""
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        _CPU.append((ts[-1], time.process_time() - c0))
    return statistics.median(ts)


def bench(preset: str, repeats: int, device: str, image_size: int | None) -> dict[str, float]:
    from dnact_rl.config import make_config
    from dnact_rl.data.voxelize import voxelize_observation
    from dnact_rl.modules.voxel_unet3d import count_parameters
    from dnact_rl.pretrain import build_models, ray_batch, synthetic_box_scenes

    cfg = make_config(preset)
    R = cfg.voxel.resolution
    scene = synthetic_box_scenes(1, cfg, seed=0, num_cameras=4, image_size=image_size or cfg.env.image_size)[0]
    loss_fn = build_models(cfg, cfg.features.feature_dim).to(device)
    enc = loss_fn.encoder
    vox = voxelize_observation(scene.point_map, scene.point_mask, scene.rgb, cfg.env.bounds, R).unsqueeze(0).to(device)
    out: dict[str, float] = {"encoder_parameters": float(count_parameters(enc)), "resolution": float(R)}

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    out["voxelize_s"] = _time(lambda: voxelize_observation(scene.point_map, scene.point_mask, scene.rgb, cfg.env.bounds, R), repeats)
    enc.eval()
    with torch.no_grad():
        out["encoder_forward_s"] = _time(lambda: (enc(vox), sync()), repeats)
        volume = enc(vox)
        td = ray_batch(scene, cfg, cfg.render.ray_batch, torch.Generator().manual_seed(0)).to(device)
        loss_fn.eval()
        t = _time(lambda: (loss_fn.render_volume(volume, td["ray_origin"], td["ray_direction"], perturb=False), sync()), repeats)
        out["render_rays_per_s"] = cfg.render.ray_batch / t
    loss_fn.train()
    opt = torch.optim.Adam(loss_fn.parameters(), lr=cfg.pretrain.lr)

    def step() -> None:
        o = loss_fn(td)
        opt.zero_grad()
        (o["loss_rgb"] + o["loss_feature"]).backward()
        opt.step()
        sync()

    t = _time(step, repeats)
    out["train_step_s"] = t
    out["train_rays_per_s"] = cfg.render.ray_batch / t
    out["samples_per_ray"] = float(cfg.render.num_samples + (cfg.render.num_samples + cfg.render.num_importance if cfg.render.num_importance else 0))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--image-size", type=int, default=None, help="synthetic view size (default: the preset's env.image_size)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    import os

    print(f"device={args.device} threads={args.threads} torch={torch.__version__} load average={os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} CPUs")
    for preset in args.presets:
        r = bench(preset, args.repeats, args.device, args.image_size)
        print(f"[{preset}] encoder {int(r['encoder_parameters']):,} params, {int(r['resolution'])}^3 voxels: "
              f"forward {r['encoder_forward_s'] * 1e3:.1f} ms | voxelise 4 cams {r['voxelize_s'] * 1e3:.1f} ms | "
              f"render {r['render_rays_per_s']:.0f} rays/s (forward, {int(r['samples_per_ray'])} field evaluations/ray) | "
              f"train step {r['train_step_s'] * 1e3:.0f} ms = {r['train_rays_per_s']:.0f} rays/s (encoder+field fwd+bwd+Adam)")
    wall = sum(w for w, _ in _CPU)
    cpu = sum(c for _, c in _CPU)
    print(f"CPU time / wall time over all timed calls: {cpu / max(wall, 1e-9):.2f} (≈ threads when the machine is idle; "
          f"much lower means other processes shared the cores and the wall times above are inflated)")


if __name__ == "__main__":
    main()
