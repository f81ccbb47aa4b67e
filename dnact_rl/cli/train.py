"""``dnact train``: policy training from a demo store (resumable)."""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from dnact_rl.cli.common import (
    add_ablation_flags,
    add_config_flags,
    add_json_flag,
    add_progress_flag,
    emit_json,
    make_command_config,
    require_dir,
    writing,
)
from dnact_rl.cli.params import format_counts
from dnact_rl.errors import UsageError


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
    add_config_flags(p)
    p.add_argument("--iterations", type=int, default=None, help="override train.iterations")
    p.add_argument("--batch-size", type=int, default=None, help="override train.batch_size")
    add_ablation_flags(p)
    p.add_argument("--no-resume", action="store_true", help="start from scratch even if OUT has checkpoints")
    add_progress_flag(p)
    add_json_flag(p)
    p.set_defaults(func=_train)


def _store_dir(path: Path) -> Path:
    from storage.demo_store import DemoStore

    require_dir(path, "demo store")
    if not DemoStore(path).episode_ids() and (path / "store").is_dir():
        return path / "store"  # a pipeline stage folder holding the store
    return path


def _train(args: argparse.Namespace) -> int:
    from dnact_rl.features.language import make_language_encoder
    from dnact_rl.train import train_policy, training_dataset

    cfg = make_command_config(args, {"train.iterations": args.iterations, "train.batch_size": args.batch_size})
    encoder = None
    if cfg.variant.use_pretrained_encoder:
        if args.encoder is None:
            raise UsageError("--encoder CKPT is required (or --lfs to learn from scratch)")
        from dnact_rl.pretrain import load_encoder

        encoder = load_encoder(args.encoder)
    elif args.encoder is not None:
        raise UsageError("--encoder is not used with --lfs")
    store = _store_dir(args.demos)
    # under torchrun every rank runs this command on the same --out: rank 0 holds the lock for all of them
    with writing(args.out) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext():
        dataset = training_dataset(store, cfg, make_language_encoder(cfg.features), include_images=True,
                                   progress=not args.no_progress)
        result = train_policy(cfg, dataset, args.out, encoder=encoder, resume=not args.no_resume, progress=not args.no_progress)
    if args.json:
        emit_json(args, {"checkpoint": str(result.checkpoint), "checkpoints": [str(p) for p in result.checkpoints],
                         "metrics": result.metrics, "parameter_counts": result.parameter_counts,
                         "resumed_from": str(result.resumed_from) if result.resumed_from else None})
    else:
        losses = ", ".join(f"{k}={v:.4g}" for k, v in result.metrics.items() if k.startswith("loss"))
        sys.stdout.write(f"trained {result.steps} steps on {dataset.shape[0]} keyframe samples"
                         f"{' (resumed from ' + str(result.resumed_from) + ')' if result.resumed_from else ''}\n"
                         f"final losses: {losses}\ncheckpoint: {result.checkpoint}\n{format_counts(result.parameter_counts)}\n")
    return 0
