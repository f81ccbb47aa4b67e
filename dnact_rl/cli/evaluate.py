"""``dnact evaluate``: a policy checkpoint (or the oracle/random reference) through the one evaluation protocol.

Examples::

    dnact evaluate --checkpoint runs/tiny/train/x/run/checkpoints/step_001500 --episodes 25 --seeds 0,1,2
    dnact evaluate --checkpoint CK1 --checkpoint CK2 --workdir runs/tiny      # + best checkpoint on validation
    dnact evaluate --oracle --preset smoke --tasks DNAct-SlideBlock-v0        # the protocol's sanity check
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

from dnact_rl.cli.common import add_config_flags, make_command_config, writing
from dnact_rl.config import DNActConfig
from dnact_rl.errors import UsageError


def _seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--seeds must be comma-separated integers, got {text!r}") from e
    if not seeds:
        raise argparse.ArgumentTypeError("--seeds needs at least one seed")
    return seeds


def add_protocol_flags(p: argparse.ArgumentParser) -> None:
    """The flags ``evaluate`` and ``compare`` share: config, tasks, episodes, seeds, keyframe budget, run folder."""
    add_config_flags(p)
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="tasks (default: demos.tasks or the whole suite)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per task and seed (eval.episodes_per_task)")
    p.add_argument("--seeds", type=_seeds, default=None, help="evaluation seeds, e.g. 0,1,2 (eval.seeds)")
    p.add_argument("--max-keyframes", type=int, default=None, help="keyframe budget per episode (env.max_keyframes)")
    p.add_argument("--workdir", type=Path, default=Path("runs/eval"), help="run folder (results in WORKDIR/eval/NAME)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: sqlite:///WORKDIR/mlflow.db)")


def protocol_config(args: argparse.Namespace, base: DNActConfig | None = None) -> DNActConfig:
    """The config of an evaluation: ``base`` (a checkpoint's) or the preset / ``--config``, with the protocol flags."""
    return make_command_config(args, {"eval.episodes_per_task": args.episodes, "eval.seeds": args.seeds,
                                      "env.max_keyframes": args.max_keyframes, "tracking.tracking_uri": args.tracking_uri,
                                      "demos.tasks": tuple(args.tasks) if args.tasks is not None else None}, base=base)


def register(subparsers: argparse._SubParsersAction) -> None:
    e = subparsers.add_parser(
        "evaluate", help="evaluate a policy checkpoint (or the oracle/random reference) by the one protocol",
        description="Roll a policy out keyframe by keyframe in the task-suite env through a TorchRL collector; "
                    "success per task and variation, mean ± std over seeds, 95%% Wilson and t intervals. "
                    "With several --checkpoint the best is chosen on the validation seeds and reported "
                    "next to the final (last) one; the same protocol as the pipeline's evaluate stage. Writes "
                    "WORKDIR/eval/NAME/{final,best,generalization}/results.{md,csv,json} and success_*.png.")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, action="append", help="policy checkpoint folder (repeat: last = final)")
    src.add_argument("--model", default=None, metavar="URI",
                     help="a logged policy model, e.g. models:/dnact-policy@champion (from --tracking-uri)")
    src.add_argument("--oracle", action="store_true", help="the scripted expert (expects ~100%%)")
    src.add_argument("--random", action="store_true", help="uniformly random keyframes (expects ~0%%)")
    add_protocol_flags(e)
    e.add_argument("--split", choices=("test", "validation"), default="test")
    e.add_argument("--generalization", action="store_true",
                   help="also evaluate the generalization variants of the evaluated tasks")
    e.add_argument("--name", default=None, help="results folder name (default: checkpoint folder / oracle / random)")
    e.add_argument("--track", action="store_true", help="log to MLflow (a parent run with an evaluate stage run)")
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(func=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    from dnact_rl.evaluation import PolicyRun, eval_unit, eval_workers, run
    from dnact_rl.runtime import run_units_in_processes
    from dnact_rl.tracking import MLflowTracker

    workdir = Path(args.workdir).expanduser().resolve()
    if args.model:
        registry = MLflowTracker.from_config(protocol_config(args), workdir)
        try:
            args.checkpoint = [registry.model_checkpoint(args.model, workdir / "models")]
        except Exception as e:  # noqa: BLE001 - an unknown name/alias/URI is a usage error, not a traceback
            raise UsageError(f"cannot load the model {args.model!r} from {registry.tracking_uri}: {e}") from e
    if args.checkpoint:
        missing = [c for c in args.checkpoint if not c.is_dir()]
        if missing:
            raise UsageError(f"checkpoint folder(s) {[str(m) for m in missing]} do not exist")
        from dnact_rl.train import load_policy

        _, ck_cfg = load_policy(args.checkpoint[-1])
        cfg = protocol_config(args, ck_cfg)
        name = args.name or args.checkpoint[-1].name
        sources = tuple(str(c.resolve()) for c in args.checkpoint)
    else:
        cfg = protocol_config(args)
        name = args.name or ("oracle" if args.oracle else "random")
        sources = ("oracle" if args.oracle else "random",)
    out = workdir / "eval" / name
    tracker = MLflowTracker.from_config(cfg, workdir) if args.track else None
    progress = not args.no_progress
    policy = PolicyRun(sources[-1], sources, tuple(int(s) for s in cfg.eval.seeds))
    parent = tracker.parent_run(f"evaluate-{name}") if tracker else contextlib.nullcontext()
    with writing(out), parent:
        if tracker is not None:
            tracker.log_config(cfg)
        stage = tracker.stage_run("evaluate") if tracker else contextlib.nullcontext()
        with stage:
            ev = run(cfg, [policy], out, name=name, split=args.split, generalization=args.generalization, logger=tracker,
                     run_units=run_units_in_processes(eval_unit, eval_workers(cfg), progress=progress, desc="evaluate units"))
    reports = {"final": ev.final, "best": ev.best, **({"generalization": ev.generalization} if ev.generalization else {})}
    sys.stdout.write("\n".join(ev.files[k]["md"].read_text() for k in reports))
    sys.stdout.write(json.dumps({k: {"success_mean": r.overall().mean, "episodes": len(r.episodes),
                                     "planner_failures": r.planner_failures(),
                                     "episodes_per_minute": round(_episodes_per_minute(r), 2)}
                                 for k, r in reports.items()}, indent=1) + "\n")
    sys.stdout.write(f"results: {out}\n")
    return 0


def _episodes_per_minute(result) -> float:
    """Episodes per minute of rollout wall time, over the merged units of an evaluation."""
    parts = result.info.get("merged", [result.info])
    wall = sum(float(p.get("wall_s", 0.0)) for p in parts)
    return 60.0 * len(result.episodes) / wall if wall > 0 else 0.0
