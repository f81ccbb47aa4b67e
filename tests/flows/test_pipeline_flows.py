"""The Prefect flows end to end on the smoke preset: outputs, MLflow layout, caching, re-runs."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from dnact_rl.config import make_config
from dnact_rl.pipeline import STAGES, manifest_valid, read_manifest, stage_dir, stage_key

TASK = "DNAct-LiftCylinder-v0"


def _smoke(**overrides):
    return make_config("smoke", **{"demos.tasks": (TASK,), **overrides})


@pytest.fixture(scope="module")
def harness():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield


@pytest.fixture(scope="module")
def first_run(harness, tmp_path_factory):
    from flows.dnact_pipeline import run_pipeline

    workdir = tmp_path_factory.mktemp("pipeline")
    cfg = _smoke()
    out = run_pipeline(cfg, workdir)
    return cfg, workdir, out


def _created(cfg, workdir):
    return {s.name: read_manifest(stage_dir(workdir, cfg, s.name)).created for s in STAGES if s.applies(cfg)}


def _copy(workdir, to):
    """The run folder copied elsewhere (file times not kept), without its MLflow store."""
    import shutil

    shutil.copytree(workdir, to, copy_function=shutil.copy, ignore=shutil.ignore_patterns("mlflow.db*", "mlartifacts"))
    return to


def _train_dir(out):
    return out["train"][min(out["train"])]


def test_pipeline_produces_checkpoint_table_and_mlflow_runs(first_run):
    cfg, workdir, out = first_run
    ck = read_manifest(_train_dir(out)).path("checkpoint")
    assert (ck / "tensors.safetensors").is_file()
    assert "| DNAct-LiftCylinder-v0 |" in out["table"] and "Average" in out["table"]
    results = Path(out["results_dir"])
    for f in ("results.md", "results.csv", "results.json"):
        assert (results / "final" / f).is_file()

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=out["tracking_uri"])
    parent = client.get_run(out["parent_run_id"])
    assert parent.data.params["train.iterations"] == str(cfg.train.iterations)
    assert "success/mean" in parent.data.metrics
    # the headline (README "MLflow"): short metrics, the description, the pictures at the top of the artifacts
    assert parent.data.metrics["success_final"] == parent.data.metrics["success/mean"]
    assert {"success_best", "wall_minutes"} <= set(parent.data.metrics) and parent.data.metrics["wall_minutes"] > 0
    assert parent.data.tags["mlflow.note.content"].startswith(f"**{parent.info.run_name}**: success ")
    top = {a.path for a in client.list_artifacts(out["parent_run_id"])}
    assert {"success_final.png", "success_best.png", "views.png"} <= top, top
    exp = parent.info.experiment_id
    children = client.search_runs([exp], filter_string=f"tags.mlflow.parentRunId = '{out['parent_run_id']}'")
    assert {r.data.tags["mlflow.runName"] for r in children} >= {"pretrain", "train/seed0", "evaluate"}
    train_run = next(r for r in children if r.data.tags["mlflow.runName"] == "train/seed0")
    assert any(k.startswith("loss") for k in train_run.data.metrics)
    eval_run = next(r for r in children if r.data.tags["mlflow.runName"] == "evaluate")
    assert f"success/{TASK}" in eval_run.data.metrics
    arts = [a.path for a in client.list_artifacts(eval_run.info.run_id, "plots")]
    assert any(p.endswith(".png") for p in arts)
    assert "train/loss_curves.png" in [a.path for a in client.list_artifacts(train_run.info.run_id, "train")]
    # the best validated policy is registered with a signature from a real observation, as "champion"
    import numpy as np

    from dnact_rl.pipeline import policy_input_example
    from dnact_rl.tracking import MLflowTracker

    version = client.get_model_version_by_alias(cfg.tracking.model_name, "champion")
    tracker = MLflowTracker(workdir=workdir, tracking_uri=out["tracking_uri"], experiment=cfg.tracking.experiment)
    model = tracker.load_model(f"models:/{cfg.tracking.model_name}@champion")
    assert model.metadata.signature is not None and "point_map" in model.metadata.signature.inputs.input_names()
    obs = policy_input_example(next(iter(read_manifest(_train_dir(out)).upstream)), cfg)
    act = model.predict(obs)
    assert act.shape == (1, 9) and np.isfinite(act).all() and version.version
    # and `dnact evaluate --model` rolls it out by the one protocol
    from dnact_rl.cli import main

    rc = main(["evaluate", "--model", f"models:/{cfg.tracking.model_name}@champion", "--tracking-uri", out["tracking_uri"],
               "--preset", "smoke", "--tasks", TASK, "--episodes", "1", "--workdir", str(workdir / "by-alias"), "--no-progress"])
    assert rc == 0 and list((workdir / "by-alias" / "eval").glob("*/final/results.json"))


def test_second_run_skips_every_cached_stage(first_run):
    from flows.dnact_pipeline import run_pipeline

    cfg, workdir, _ = first_run
    before = _created(cfg, workdir)
    run_pipeline(cfg, workdir)
    assert _created(cfg, workdir) == before


def test_a_moved_workdir_is_reused_without_rerunning_a_stage(first_run, tmp_path):
    """Manifests record paths relative to their stage folder: a copy of the workdir elsewhere (file times not
    kept) is recognised by a rerun there, and its evaluation record points into the copy."""
    from dnact_rl.evaluation import Evaluation
    from flows.dnact_pipeline import run_pipeline

    cfg, workdir, _ = first_run
    moved = _copy(workdir, tmp_path / "elsewhere" / "run")
    before = _created(cfg, moved)
    out = run_pipeline(cfg, moved)
    assert _created(cfg, moved) == before
    assert str(moved) in str(read_manifest(_train_dir(out)).path("checkpoint"))
    ev = Evaluation.load(out["results_dir"])
    assert all(str(moved) in p for p in [*ev.final_checkpoints.values(), *ev.best_checkpoints.values()])
    assert not any(str(workdir) in p for p in ev.final_checkpoints)


def test_a_moved_main_job_workdir_is_reused_by_compare_without_rerunning_a_stage(first_run, tmp_path):
    """`dnact compare` walks the same stages with the same runner: DNAct in a copy of the main job's folder is done."""
    from dnact_rl.compare import compare_methods

    cfg, workdir, out = first_run
    moved = _copy(workdir, tmp_path / "moved")
    before = _created(cfg, moved)
    res = compare_methods(cfg, "dnact", moved, tasks=[TASK], logger_factory=lambda c, w: None)
    assert res.stages_ran == [] and res.methods["dnact"].reused
    assert _created(cfg, moved) == before
    assert res.methods["dnact"].evaluate_dirs == [moved / Path(out["results_dir"]).relative_to(workdir)]
    assert res.methods["dnact"].final.overall().mean == json.loads(
        (Path(out["results_dir"]) / "final" / "results.json").read_text())["results"]["dnact"]["summary"]["overall"]["mean"]


def test_compare_and_the_flows_register_the_same_checkpoint_of_a_method(first_run, tmp_path):
    """The evaluate stage registers the best policy on validation as ``<model>@champion``, whichever executor runs it:
    compare, re-running only the evaluate stage of a copy of the main job's folder, registers what the flow did."""
    from dnact_rl.compare import compare_methods
    from dnact_rl.evaluation import Evaluation
    from dnact_rl.pipeline import MANIFEST
    from dnact_rl.tracking import MLflowTracker
    from storage.atomic import sha256_file

    cfg, workdir, out = first_run
    moved = _copy(workdir, tmp_path / "moved")
    evaluate_dir = moved / Path(out["results_dir"]).relative_to(workdir)
    (evaluate_dir / MANIFEST).unlink()
    res = compare_methods(cfg, "dnact", moved, tasks=[TASK])
    assert [s for s, _ in res.stages_ran] == ["evaluate"]

    def champion(tracker, dst):
        ck = tracker.model_checkpoint(f"models:/{cfg.tracking.model_name}@{'champion'}", dst)
        return sha256_file(ck / "tensors.safetensors")

    by_flow = champion(MLflowTracker(workdir=workdir, tracking_uri=out["tracking_uri"], experiment=cfg.tracking.experiment),
                       tmp_path / "flow-model")
    by_compare = champion(MLflowTracker.from_config(cfg, moved), tmp_path / "compare-model")
    ev = Evaluation.load(evaluate_dir)
    best = Path(ev.best_checkpoints[str(moved / Path(_train_dir(out)).relative_to(workdir))])
    assert by_flow == by_compare == sha256_file(best / "tensors.safetensors")


def test_changed_training_config_reruns_train_and_evaluate_only(first_run):
    from flows.dnact_pipeline import run_pipeline

    cfg, workdir, _ = first_run
    before = _created(cfg, workdir)
    changed = cfg.replace(**{"train.lr": cfg.train.lr * 2})
    run_pipeline(changed, workdir)
    after = _created(changed, workdir)
    for s in ("collect", "features", "pretrain"):
        assert after[s] == before[s], s
    assert stage_key(changed, "train") != stage_key(cfg, "train")
    assert manifest_valid(stage_dir(workdir, changed, "train"), stage_key(changed, "train"))
    assert manifest_valid(stage_dir(workdir, changed, "evaluate"), stage_key(changed, "evaluate"))
    # the earlier run's outputs are kept, not overwritten
    assert manifest_valid(stage_dir(workdir, cfg, "train"), stage_key(cfg, "train"))


def _feature_files(cache: Path) -> dict[str, int]:
    """``{relative path: bytes}`` of a feature cache's files other than its manifest."""
    return {str(p.relative_to(cache)): p.stat().st_size for p in Path(cache).rglob("*") if p.is_file() and p.name != "manifest.json"}


def test_stage_tasks_run_through_fn(first_run, tmp_path):
    from dnact_rl.pipeline import plan_stages
    from flows.stages import collect_task_demos, evaluate_unit, stage_task

    cfg, workdir, out = first_run
    store = Path(out["demos"]) / "store"
    report = collect_task_demos.fn({"config_json": cfg.to_json(), "store": str(store), "task": TASK, "progress": False})
    assert json.dumps(report)  # JSON-able report; the store already had the demos (resume, no duplicates)
    from storage.demo_store import DemoStore

    assert len(DemoStore(store).episode_ids(TASK)) == cfg.demos.demos_per_task
    # one stage call, as the flows hand it to Prefect: the features of the main job's demos, in another folder
    (call,) = plan_stages(cfg, tmp_path, targets=("features",), given={"collect": out["demos"]}).pending
    path = stage_task.fn(call.run_name, call.to_dict())
    assert path == str(call.folder) and manifest_valid(path, stage_key(cfg, "features"))
    assert read_manifest(path).upstream == {out["demos"]: read_manifest(out["features"]).upstream[out["demos"]]}
    # the same cached features (the cache's manifest.json also records the build's wall time, so not its bytes)
    made = _feature_files(read_manifest(path).path("cache"))
    assert made and made == _feature_files(read_manifest(out["features"]).path("cache"))
    unit_json = next((Path(out["results_dir"]) / "units").glob("test-*.json"))
    unit = {"config_json": cfg.to_json(), "checkpoint": str(read_manifest(_train_dir(out)).path("checkpoint")), "task": TASK,
            "split": "test", "seeds": [0], "out": str(unit_json)}
    assert evaluate_unit.fn(unit) == str(unit_json)


def _full_disk_unit(x: int) -> int:
    import errno

    raise OSError(errno.ENOSPC, "No space left on device", f"/runs/x/unit{x}.json")


def test_a_full_disk_in_a_task_fails_the_flow_without_a_traceback_or_a_retry(harness):
    """The unit task is not retried (a retry cannot free space) and Prefect logs no traceback: the main job ends
    on its one line."""
    import errno

    from prefect import flow, task

    from flows._runner import one_line_known_faults, retry_unless_known_fault

    calls = []

    @task(retries=2, retry_delay_seconds=0, retry_condition_fn=retry_unless_known_fault)
    def unit(x: int) -> int:
        calls.append(x)
        return _full_disk_unit(x)

    @flow
    def job() -> int:
        one_line_known_faults()
        return unit(1)

    import logging

    class Keep(logging.Handler):  # on Prefect's run loggers themselves: they may not propagate to the root
        def __init__(self):
            super().__init__(logging.INFO)
            self.records: list[logging.LogRecord] = []

        def emit(self, record):
            self.records.append(record)

    keep = Keep()
    loggers = [logging.getLogger(n) for n in ("prefect.flow_runs", "prefect.task_runs")]
    for lg in loggers:
        lg.addHandler(keep)
    try:
        with pytest.raises(OSError) as e:
            job()
    finally:
        for lg in loggers:
            lg.removeHandler(keep)
    assert e.value.errno == errno.ENOSPC and calls == [1]
    # Prefect's run logs (what its console and its UI show): the failure's line, with no traceback and no retry
    records = keep.records
    text = "\n".join(r.getMessage() for r in records)
    assert "No space left on device" in text and "Finished in state Failed" in text, text
    assert not any(r.exc_info or r.exc_text for r in records), [r.getMessage() for r in records if r.exc_info or r.exc_text]
    assert "Traceback" not in text and "Retries are exhausted" not in text, text


def test_simulator_units_run_in_replaceable_local_processes_on_a_one_machine_runner(harness):
    """Prefect's process pool cannot replace a dead worker; the units go to run_units_in_processes there, as on threads."""
    from prefect import flow, task
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    from flows._runner import units_runner

    @task
    def unit(u: dict) -> dict:
        return u

    for runner in (ThreadPoolTaskRunner(max_workers=2), ProcessPoolTaskRunner(max_workers=2)):
        @flow(task_runner=runner)
        def which() -> str:
            return units_runner(unit, dict, workers=2).__qualname__

        assert which() == "run_units_in_processes.<locals>.run", runner


def test_every_stage_flow_defaults_to_the_presets_run_folder(tmp_path, monkeypatch):
    """One default run folder, ``runs/<preset>``, for the main job and every stage flow (not ``runs/tiny`` for all)."""
    import inspect

    import flows.collect_demos
    import flows.evaluate
    import flows.extract_features
    import flows.pretrain
    import flows.train
    from flows._runner import default_workdir

    for fn in (flows.collect_demos.collect_demos_flow, flows.extract_features.extract_features_flow, flows.pretrain.pretrain_flow,
               flows.train.train_flow, flows.evaluate.evaluate_flow):
        assert inspect.signature(fn.fn).parameters["workdir"].default is None, fn.name
    monkeypatch.chdir(tmp_path)
    assert default_workdir(make_config("paper-tasks")) == str(tmp_path / "runs" / "paper-tasks")
    assert default_workdir(make_config("paper-tasks"), "elsewhere") == str(tmp_path / "elsewhere")
