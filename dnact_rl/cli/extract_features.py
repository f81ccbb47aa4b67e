"""``dnact extract-features``: fill the 2D feature cache of a demo store (and draw a few PCA PNGs)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnact_rl.cli.common import add_config_flags, add_progress_flag, make_command_config, require_dir, writing
from dnact_rl.config import FEATURE_EXTRACTORS


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "extract-features", help="compute the 2D foundation-model features of every demo keyframe (cached)",
        description="Compute (or reuse) the dense 2D features of every keyframe image of a demo store into a feature "
                    "cache folder. Features already cached for the same extractor configuration and demo content are reused.")
    p.add_argument("--demos", required=True, type=Path, help="demo store folder (dnact collect output)")
    p.add_argument("--out", required=True, type=Path, help="feature cache folder")
    add_config_flags(p)
    p.add_argument("--extractor", choices=FEATURE_EXTRACTORS, default=None, help="override features.extractor")
    p.add_argument("--model-path", default=None, help="override features.model_path (local snapshot directory or hub id)")
    p.add_argument("--feature-dim", type=int, default=None, help="override features.feature_dim")
    p.add_argument("--batch-size", type=int, default=None, help="override features.batch_size")
    p.add_argument("--rebuild", action="store_true", help="replace a cache of another extractor configuration in --out")
    p.add_argument("--png", type=int, default=2, metavar="N",
                   help="write PCA pictures of the first keyframe of N episodes to OUT/pca/ (default 2; 0 = none)")
    add_progress_flag(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from dnact_rl.features.pca import feature_pca_png
    from dnact_rl.features.cache import build_feature_cache, open_feature_cache

    cfg = make_command_config(args, {"features.extractor": args.extractor, "features.model_path": args.model_path,
                                     "features.feature_dim": args.feature_dim, "features.batch_size": args.batch_size})
    require_dir(args.demos, "demo")
    with writing(args.out):
        root = build_feature_cache(args.demos, args.out, cfg, progress=not args.no_progress, rebuild=args.rebuild)
    cache = open_feature_cache(root, cfg)
    info = cache.manifest.get("last_build", {})
    pngs = []
    if args.png > 0:
        from dnact_rl import keys
        from storage.demo_store import DemoStore

        store = DemoStore(args.demos)
        for eid in cache.episode_ids()[: args.png]:
            rgb = store.load_episode(eid).keyframes[keys.RGB]
            for cam in range(rgb.shape[1]):
                name = cache.entry(eid).get("camera_names") or [str(c) for c in range(rgb.shape[1])]
                path = root / "pca" / f"{Path(cache.entry(eid)['file']).stem}_k0_{name[cam]}.png"
                pngs.append(feature_pca_png(rgb[0, cam], cache.load_native(eid, 0, cam), path, scale=max(1, 256 // rgb.shape[2])))
    sys.stdout.write(
        f"feature cache {root}: extractor {cache.extractor_name} (config hash {cache.config_hash}), "
        f"{len(cache.episode_ids())} episodes; this run computed {info.get('computed', 0)} episodes "
        f"({info.get('images', 0)} images, {info.get('seconds', 0.0):.1f}s), reused {info.get('reused', 0)}, "
        f"removed {info.get('removed', 0)}\n")
    if pngs:
        sys.stdout.write(f"PCA pictures: {root / 'pca'} ({len(pngs)} files)\n")
    return 0
