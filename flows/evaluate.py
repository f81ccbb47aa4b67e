"""Flow ``evaluate``: the one protocol (validation → best, final and best on test, generalization),
fanned out over checkpoints × tasks × seeds."""
from __future__ import annotations

from pathlib import Path

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from dnact_rl.evaluation.runner import PAPER_TABLES_MD
from dnact_rl.pipeline import method_name, run_stages
from flows._runner import default_workdir, resolve_config, task_runner_for
from flows.stages import PrefectExecutor


def results_table(results_dir: str | Path, name: str, tracking: dict | None = None) -> str:
    """An evaluate stage's tables (final, best, generalization, the paper's) as Markdown, also a Prefect artifact."""
    out = Path(results_dir)
    table = "\n".join((out / sub).read_text() for sub in ("final/results.md", "best/results.md", "generalization/results.md",
                                                           PAPER_TABLES_MD) if (out / sub).is_file())
    create_markdown_artifact(markdown=table + _links(tracking), key=f"success-{name}".replace("_", "-").lower()[:60],
                             description=f"success rates of {name}")
    return table


def _links(tracking: dict | None) -> str:
    if not tracking:
        return ""
    return (f"\n\nMLflow: parent run `{tracking['parent_run_id']}` in `{tracking['tracking_uri']}` "
            f"(open with `mlflow ui --backend-store-uri {tracking['tracking_uri']}`).\n")


@flow(name="evaluate", task_runner=task_runner_for())
def evaluate_flow(train_dirs: dict[int, str], config_json: str | None = None, preset: str = "tiny",
                  workdir: str | None = None) -> dict:
    """Evaluate the checkpoints of ``train_dirs`` (training seed → train stage folder) by the one protocol."""
    cfg = resolve_config(config_json, preset)
    plan = run_stages(cfg, default_workdir(cfg, workdir), given={"train": train_dirs}, executor=PrefectExecutor())
    out = plan.folders["evaluate"]
    return {"results_dir": str(out), "table": results_table(out, method_name(cfg))}
