"""``dnact train`` (policy training from a demo store) and ``dnact params`` (parameter counts per module)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dnact_rl.config import PRESETS, make_config

_NAMES = {"encoder_3d": "3D encoder (frozen)", "pointnext": "PointNeXt", "fusion": "fusion decoder",
          "noise_predictor": "noise predictor", "policy_mlp": "policy MLP", "total": "total", "trainable": "trainable"}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train the DNAct policy on a demo store (resumable)",
        description="Build the keyframe dataset of a demo store, cache the frozen 3D encoder's features v_s once per "
                    "keyframe sample, and train PointNeXt + fusion decoder + policy MLP (+ noise predictor) with the "
                    "BC + diffusion objective. Re-running the same command resumes from the latest checkpoint in --out. "
                    "Under torchrun (WORLD_SIZE > 1) it trains with DDP.")
    p.add_argument("--demos", required=True, type=Path, help="demo store folder (as written by `dnact collect --out`)")
    p.add_argument("--encoder", type=Path, default=None, help="pretrained 3D encoder checkpoint (`dnact pretrain`); not with --lfs")
    p.add_argument("--out", required=True, type=Path, help="run folder (checkpoints in OUT/checkpoints)")
    p.add_argument("--preset", default="tiny", choices=PRESETS, help="configuration preset (default: tiny)")
    p.add_argument("--iterations", type=int, default=None, help="override train.iterations")
    p.add_argument("--batch-size", type=int, default=None, help="override train.batch_size")
    p.add_argument("--lfs", action="store_true", help="learning from scratch: no pretrained encoder, PointNeXt only")
    p.add_argument("--no-diffusion", action="store_true", help="ablation without the diffusion objective")
    p.add_argument("--actions-from-diffusion", action="store_true", help="act with DDPM samples instead of the policy MLP")
    p.add_argument("--no-resume", action="store_true", help="start from scratch even if OUT has checkpoints")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_train)

    q = subparsers.add_parser("params", help="parameter count of each policy module and the total",
                              description="Build the policy of a preset and count the parameters of the 3D encoder, "
                                          "PointNeXt, fusion decoder, noise predictor and policy MLP (paper: 11.1M total).")
    q.add_argument("--preset", default="paper", choices=PRESETS, help="configuration preset (default: paper)")
    q.add_argument("--lfs", action="store_true", help="learning-from-scratch variant (no 3D encoder)")
    q.add_argument("--no-diffusion", action="store_true", help="variant without the noise predictor")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=_params)


def _variant_overrides(args: argparse.Namespace) -> dict:
    over = {}
    if args.lfs:
        over["variant.use_pretrained_encoder"] = False
    if args.no_diffusion:
        over["variant.use_diffusion"] = False
    if getattr(args, "actions_from_diffusion", False):
        over["variant.actions_from_diffusion"] = True
    return over


def format_counts(counts: dict[str, int]) -> str:
    """A two-column table of :func:`dnact_rl.train.parameter_counts`."""
    lines = []
    for k, v in counts.items():
        if k == "total":
            lines.append("-" * 34)
        lines.append(f"{_NAMES.get(k, k):<22}{v:>12,}")
    return "\n".join(lines)


def _params(args: argparse.Namespace) -> int:
    from dnact_rl.train import parameter_counts

    cfg = make_config(args.preset, **_variant_overrides(args))
    counts = parameter_counts(cfg)
    if args.json:
        sys.stdout.write(json.dumps(counts, indent=2) + "\n")
    else:
        sys.stdout.write(f"preset {args.preset} ({counts['total'] / 1e6:.2f}M parameters)\n{format_counts(counts)}\n")
    return 0


def _store_dir(path: Path) -> Path:
    from storage.demo_store import DemoStore

    if not path.is_dir():
        raise FileNotFoundError(f"demo store folder {path} does not exist")
    if not DemoStore(path).episode_ids() and (path / "store").is_dir():
        return path / "store"  # a pipeline stage folder holding the store
    return path


def _train(args: argparse.Namespace) -> int:
    from dnact_rl.train import training_dataset
    from dnact_rl.features.language import make_language_encoder
    from dnact_rl.train import train_policy

    over = _variant_overrides(args)
    if args.iterations is not None:
        over["train.iterations"] = args.iterations
    if args.batch_size is not None:
        over["train.batch_size"] = args.batch_size
    cfg = make_config(args.preset, **over)
    encoder = None
    if cfg.variant.use_pretrained_encoder:
        if args.encoder is None:
            sys.stderr.write("dnact train: --encoder CKPT is required (or --lfs to learn from scratch)\n")
            return 2
        from dnact_rl.pretrain import load_encoder

        encoder = load_encoder(args.encoder)
    elif args.encoder is not None:
        sys.stderr.write("dnact train: --encoder is not used with --lfs\n")
        return 2
    store = _store_dir(args.demos)
    dataset = training_dataset(store, cfg, make_language_encoder(cfg.features), include_images=True,
                                     progress=not args.no_progress)
    result = train_policy(cfg, dataset, args.out, encoder=encoder, resume=not args.no_resume, progress=not args.no_progress)
    if args.json:
        sys.stdout.write(json.dumps({"checkpoint": str(result.checkpoint), "checkpoints": [str(p) for p in result.checkpoints],
                                     "metrics": result.metrics, "parameter_counts": result.parameter_counts,
                                     "resumed_from": str(result.resumed_from) if result.resumed_from else None}, indent=2) + "\n")
    else:
        losses = ", ".join(f"{k}={v:.4g}" for k, v in result.metrics.items() if k.startswith("loss"))
        sys.stdout.write(f"trained {result.steps} steps on {dataset.shape[0]} keyframe samples"
                         f"{' (resumed from ' + str(result.resumed_from) + ')' if result.resumed_from else ''}\n"
                         f"final losses: {losses}\ncheckpoint: {result.checkpoint}\n{format_counts(result.parameter_counts)}\n")
    return 0
