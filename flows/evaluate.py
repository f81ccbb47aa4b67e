"""Flow ``evaluate``: the one protocol (validation → best, final and best on test, generalization),
fanned out over checkpoints × tasks × seeds."""
from __future__ import annotations

from pathlib import Path

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact

from dnact_rl import pipeline
from dnact_rl.config import DNActConfig
from dnact_rl.evaluation import eval_unit, eval_workers
from dnact_rl.evaluation.runner import PAPER_TABLES_MD
from dnact_rl.pipeline import cache_key_from_params, read_manifest
from flows._runner import (call_stage, default_workdir, resolve_config, retry_unless_known_fault, stage_tracking, task_runner_for, tracking_ids,
                           units_runner)


@task(name="evaluate-unit", retry_condition_fn=retry_unless_known_fault, retries=1, retry_delay_seconds=2)
def evaluate_unit(unit: dict) -> str:
    """One checkpoint × task × seed; returns the EvalResult JSON path."""
    return eval_unit(unit)


@task(name="evaluate-policy", cache_key_fn=cache_key_from_params, persist_result=True)
def evaluate_stage_task(config_json: str, workdir: str, stage: str, key: str, train_dirs: dict[int, str], name: str = "dnact",
                        tracking: dict | None = None) -> str:
    cfg = DNActConfig.from_json(config_json)

    def register(out: Path, logger) -> None:
        if logger is not None:
            _register_champion(logger, cfg, out, train_dirs)

    return str(pipeline.run_stage("evaluate", cfg, workdir, name=name, tracking=stage_tracking(tracking, "evaluate", cfg),
                                  after=register, train_dirs=train_dirs, run_units=_unit_runner(cfg)).folder)


#: registered-model alias of the newest best-on-validation policy: ``models:/dnact-policy@champion``
CHAMPION = "champion"


def _unit_runner(cfg):
    """Evaluation units on the flow's task runner, or ``eval.workers`` local processes on a thread runner."""
    return units_runner(evaluate_unit, eval_unit, eval_workers(cfg), desc="evaluate units")


def _register_champion(tracker, cfg, out: Path, train_dirs: dict[int, str]) -> None:
    """Register the best-on-validation policy of the first training seed, with alias ``champion``
    (the evaluate stage itself logged the tables, charts and rollout frames)."""
    if not cfg.tracking.register_model:
        return
    import json

    first = str(train_dirs[min(train_dirs)])
    trained = read_manifest(first)
    best = json.loads((Path(out) / "evaluation.json").read_text()).get("best_checkpoints", {}).get(first)
    checkpoint = Path(best) if best else trained.path("checkpoint")
    demos_dir = next(iter(trained.upstream), None)  # the collect stage the policy trained on
    example = pipeline.policy_input_example(demos_dir, cfg) if demos_dir else None
    info = tracker.log_policy_model(checkpoint, registered_model_name=cfg.tracking.model_name, input_example=example)
    version = getattr(info, "registered_model_version", None)
    if version is not None:
        tracker.set_model_alias(cfg.tracking.model_name, CHAMPION, version)


def evaluate(cfg, workdir, train_dirs: dict[int, str], name: str = "dnact", tracking: dict | None = None) -> dict:
    """Run (or reuse) the evaluate stage; returns the results folder and the Markdown table."""
    out = call_stage(evaluate_stage_task, cfg, workdir, "evaluate", name=name, train_dirs=train_dirs,
                     tracking=tracking_ids(tracking))
    table = "\n".join((Path(out) / sub).read_text() for sub in ("final/results.md", "best/results.md", "generalization/results.md",
                                                                 PAPER_TABLES_MD) if (Path(out) / sub).is_file())
    create_markdown_artifact(markdown=table + _links(tracking), key=f"success-{name}".replace("_", "-").lower()[:60],
                             description=f"success rates of {name}")
    return {"results_dir": out, "table": table}


def _links(tracking: dict | None) -> str:
    if not tracking:
        return ""
    return (f"\n\nMLflow: parent run `{tracking['parent_run_id']}` in `{tracking['tracking_uri']}` "
            f"(open with `mlflow ui --backend-store-uri {tracking['tracking_uri']}`).\n")


@flow(name="evaluate", task_runner=task_runner_for())
def evaluate_flow(train_dirs: dict[int, str], config_json: str | None = None, preset: str = "tiny", workdir: str | None = None,
                  name: str = "dnact") -> dict:
    """Evaluate the checkpoints of ``train_dirs`` (training seed → train stage folder) by the one protocol."""
    cfg = resolve_config(config_json, preset)
    res = evaluate(cfg, default_workdir(cfg, workdir), train_dirs, name=name)
    return {"results_dir": str(res["results_dir"]), "table": res["table"]}
