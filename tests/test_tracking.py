"""MLflowTracker: SQLite store + artifact folder, nested stage runs, flattened params, metrics with
steps, PNG artifacts, and a registered pyfunc policy model that loads back and acts.

One module-scoped MLflow store keeps the (seconds-long) SQLite schema creation to once.
"""
from __future__ import annotations

import json

import sys
import textwrap

import numpy as np
import pytest
import torch

from dnact_rl.config import make_config
from dnact_rl.tracking import MemoryLogger, MetricLogger, MLflowTracker, flatten_params

POLICY_MODULE = textwrap.dedent('''
    """A tiny TorchRL policy saved with storage.checkpoints: the model-logging code path without training."""
    import torch
    from tensordict.nn import TensorDictModule
    from storage.checkpoints import load_checkpoint, save_checkpoint

    def make():
        torch.manual_seed(0)
        return TensorDictModule(torch.nn.Linear(18, 9), in_keys=["proprio"], out_keys=["action"])

    def save(path):
        m = make()
        save_checkpoint(path, {"model": m.state_dict()})
        return m

    def load(path):
        state, _ = load_checkpoint(path)
        m = make()
        m.load_state_dict(state["model"])
        return m, None
''')


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow")
    (root / "tiny_policy_for_tracking.py").write_text(POLICY_MODULE)
    sys.path.insert(0, str(root))
    try:
        yield root
    finally:
        sys.path.remove(str(root))


def test_flatten_params_uses_dotted_keys():
    flat = flatten_params({"train": {"lr": 5e-4, "seeds": (0, 1)}, "preset": "tiny", "x": {"y": None, "z": True}})
    assert flat == {"train.lr": "0.0005", "train.seeds": "[0, 1]", "preset": "tiny", "x.y": "null", "x.z": "true"}
    assert len(flatten_params(make_config("paper").to_dict())) > 100


def test_trackers_follow_the_metric_logger_protocol(tmp_path):
    assert isinstance(MemoryLogger(), MetricLogger)
    assert isinstance(MLflowTracker(workdir=tmp_path), MetricLogger)
    with pytest.raises(ValueError, match="workdir"):
        MLflowTracker()
    with pytest.raises(RuntimeError, match="parent run"):
        MLflowTracker(workdir=tmp_path).stage_run("train").__enter__()


def test_runs_params_metrics_artifacts_and_registered_model(store, tmp_path, caplog, recwarn):
    import mlflow

    import tiny_policy_for_tracking as tiny

    cfg = make_config("smoke")
    uri_before = mlflow.get_tracking_uri()
    tracker = MLflowTracker.from_config(cfg, store)
    assert tracker.tracking_uri == f"sqlite:///{store.resolve() / 'mlflow.db'}"
    model = tiny.save(tmp_path / "ckpt")
    png = tmp_path / "views.png"
    from PIL import Image

    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(png)
    with tracker.parent_run("pipeline") as parent_id:
        tracker.log_config(cfg)
        with tracker.stage_run("train") as train_id:
            for step in (10, 20):
                tracker.log_metrics({"loss": 1.0 / step, "psnr": float(step), "skipped": float("nan")}, step=step)
            tracker.log_artifact(png, "pictures")
            info = tracker.log_policy_model(tmp_path / "ckpt", registered_model_name=cfg.tracking.model_name,
                                            loader="tiny_policy_for_tracking:load",
                                            input_example={"proprio": np.zeros((2, 18), np.float32)})
        with tracker.stage_run("evaluate") as eval_id:
            tracker.log_metrics({"success/mean": 0.5, "success/DNAct-SlideBlock-v0": 0.5,
                                 "success/DNAct-SlideBlock-v0/v1": 1.0})
    assert mlflow.get_tracking_uri() == uri_before  # the global tracking URI is left as it was

    c = tracker.client
    parent, train, ev = (c.get_run(i) for i in (parent_id, train_id, eval_id))
    assert parent.data.params["train.batch_size"] == str(cfg.train.batch_size)
    assert parent.data.params["env.camera_names"] == '["front", "wrist"]'
    assert {r.info.status for r in (parent, train, ev)} == {"FINISHED"}
    assert train.data.tags["mlflow.parentRunId"] == parent_id and ev.data.tags["mlflow.parentRunId"] == parent_id
    assert train.data.tags["dnact.stage"] == "train"
    assert [(m.step, m.value) for m in c.get_metric_history(train_id, "psnr")] == [(10, 10.0), (20, 20.0)]
    assert "skipped" not in train.data.metrics
    assert ev.data.metrics["success/DNAct-SlideBlock-v0/v1"] == 1.0
    assert [a.path for a in c.list_artifacts(parent_id)] == ["config.json"]
    assert [a.path for a in c.list_artifacts(train_id, "pictures")] == ["pictures/views.png"]
    assert train.info.artifact_uri.startswith((store.resolve() / "mlartifacts").as_uri())

    # the registered model loads back and acts like the module it was saved from
    assert info.registered_model_version == "1" or str(info.registered_model_version) == "1"
    version = tracker.latest_model_version(cfg.tracking.model_name)
    loaded = tracker.load_model(f"models:/{cfg.tracking.model_name}/{version}")
    # logged from code with a real input example: no pickled object, and none of MLflow's warnings about either
    assert loaded.metadata.saved_input_example_info is not None and loaded.metadata.signature is not None
    assert "python_model.pkl" not in json.dumps(loaded.metadata.to_dict())
    assert "CloudPickle" not in caplog.text and not [w for w in recwarn if "type hints" in str(w.message)]
    x = np.random.default_rng(0).random((5, 18), dtype=np.float32)
    out = loaded.predict({"proprio": x})
    from tensordict import TensorDict

    with torch.no_grad():
        expected = model(TensorDict(proprio=torch.from_numpy(x), batch_size=[5]))["action"].numpy()
    assert out.shape == (5, 9) and np.allclose(out, expected, atol=1e-6)
    assert loaded.predict({"proprio": x[:1]}).shape == (1, 9)  # the batch size is not frozen
    # an alias names the version to use without knowing its number
    tracker.set_model_alias(cfg.tracking.model_name, "champion", version)
    assert tracker.model_version_by_alias(cfg.tracking.model_name, "champion") == version
    champion = tracker.load_model(f"models:/{cfg.tracking.model_name}@champion")
    ck = tracker.model_checkpoint(f"models:/{cfg.tracking.model_name}@champion", tmp_path / "download")
    assert sorted(p.name for p in ck.iterdir()) == sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert np.allclose(champion.predict({"proprio": x}), expected, atol=1e-6)
    with pytest.raises(Exception, match="shape"):  # the signature checks the observation shape
        loaded.predict({"proprio": np.zeros((2, 17), np.float32)})


def test_experiments_are_model_training_experiments(store):
    """MLflow 3's UI opens an experiment of unknown kind on its GenAI onboarding page, not on its runs."""
    from dnact_rl.tracking import EXPERIMENT_KIND, EXPERIMENT_KIND_TAG

    tracker = MLflowTracker(workdir=store, experiment="kind")
    assert tracker.client.get_experiment(tracker.experiment_id).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    old = tracker.client.create_experiment("made-before-the-tag")  # an older run folder's experiment gets the tag
    assert MLflowTracker(workdir=store, experiment="made-before-the-tag").experiment_id == old
    assert tracker.client.get_experiment(old).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    mine = tracker.client.create_experiment("users-own-kind", tags={EXPERIMENT_KIND_TAG: "genai_development"})
    MLflowTracker(workdir=store, experiment="users-own-kind").experiment_id
    assert tracker.client.get_experiment(mine).tags[EXPERIMENT_KIND_TAG] == "genai_development"


def test_failed_stage_marks_the_run_failed(store):
    tracker = MLflowTracker(workdir=store, experiment="failures")
    with pytest.raises(ZeroDivisionError):
        with tracker.parent_run("pipeline") as pid:
            with tracker.stage_run("train") as sid:
                1 / 0
    assert tracker.client.get_run(sid).info.status == "FAILED"
    assert tracker.client.get_run(pid).info.status == "FAILED"
    assert not tracker.active


def test_runs_of_a_killed_process_are_ended_as_killed(store):
    """A SIGKILLed job cannot end its runs; the next top-level run ends those of gone processes on this host."""
    import os
    import socket
    import subprocess

    from dnact_rl.tracking import HOST_TAG, PID_TAG

    tracker = MLflowTracker(workdir=store, experiment="orphans")
    gone = subprocess.Popen(["true"])
    gone.wait()
    host = socket.gethostname()

    def running(tags):
        return tracker.client.create_run(tracker.experiment_id, tags=tags).info.run_id

    dead = running({HOST_TAG: host, PID_TAG: str(gone.pid)})
    dead_child = running({HOST_TAG: host, PID_TAG: str(gone.pid), "mlflow.parentRunId": dead})
    alive = running({HOST_TAG: host, PID_TAG: str(os.getpid())})
    elsewhere = running({HOST_TAG: host + "-other", PID_TAG: str(gone.pid)})
    untagged = running({})
    with tracker.parent_run("pipeline") as pid:
        with tracker.stage_run("train") as sid:
            assert tracker.client.get_run(sid).info.status == "RUNNING"  # a nested run ends nothing
    status = {r: tracker.client.get_run(r).info.status for r in (dead, dead_child, alive, elsewhere, untagged, pid)}
    assert status == {dead: "KILLED", dead_child: "KILLED", alive: "RUNNING", elsewhere: "RUNNING", untagged: "RUNNING",
                      pid: "FINISHED"}
    assert "was gone" in tracker.client.get_run(dead).data.tags["dnact.ended"]
    run = tracker.client.get_run(pid)
    assert run.data.tags[HOST_TAG] == host and run.data.tags[PID_TAG] == str(os.getpid())


def test_attach_nests_a_stage_under_a_run_opened_elsewhere(store):
    owner = MLflowTracker(workdir=store, experiment="attach")
    with owner.parent_run("pipeline") as pid:
        worker = MLflowTracker(workdir=store, experiment="attach")  # e.g. in a Prefect worker process
        with worker.attach(pid), worker.stage_run("pretrain") as sid:
            worker.log_metrics({"psnr": 20.0}, step=5)
        assert worker.client.get_run(pid).info.status == "RUNNING"  # attaching does not end the parent
    run = owner.client.get_run(sid)
    assert run.data.tags["mlflow.parentRunId"] == pid and run.data.metrics["psnr"] == 20.0
    with pytest.raises(LookupError, match="no MLflow run"):
        with worker.attach("0" * 32):
            pass


def test_headline_sits_where_the_run_page_shows_it(store, tmp_path):
    """Short metric names, the run's description (``mlflow.note.content``), the pictures at the top of its artifacts."""
    from dnact_rl.tracking import MAX_TAG_LENGTH, NOTE_TAG

    png = tmp_path / "success_final.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n")
    tracker = MLflowTracker(workdir=store, experiment="headline")
    with tracker.parent_run("pipeline-dnact") as pid:
        tracker.log_headline({"success_final": 0.8, "wall_minutes": 16.5}, "**pipeline-dnact**: success 80.0 %", [png])
    run = tracker.client.get_run(pid)
    assert run.data.metrics == {"success_final": 0.8, "wall_minutes": 16.5}
    assert run.data.tags[NOTE_TAG] == "**pipeline-dnact**: success 80.0 %"
    assert [a.path for a in tracker.client.list_artifacts(pid)] == ["success_final.png"]
    with tracker.parent_run("long") as pid:
        tracker.set_note("x" * (2 * MAX_TAG_LENGTH))
        with pytest.raises(FileNotFoundError, match="does not exist"):
            tracker.log_headline({}, None, [tmp_path / "missing.png"])
    note = tracker.client.get_run(pid).data.tags[NOTE_TAG]
    assert len(note) == MAX_TAG_LENGTH and note.endswith("…")


def test_ui_links_open_the_model_training_workflow():
    """MLflow 3.18 shows an experiment as GenAI (trace onboarding) unless the link asks for model training."""
    from dnact_rl.tracking import ui_url

    assert ui_url("http://127.0.0.1:5000/", "3") == "http://127.0.0.1:5000/#/experiments/3/runs?workflowType=machine_learning"
    assert ui_url("http://h", "3", "abc").endswith("/#/experiments/3/runs/abc?workflowType=machine_learning")
    assert ui_url("http://h", "3", compare=["a", "b"]) == \
        "http://h/#/compare-runs?runs=%5B%22a%22%2C%20%22b%22%5D&experiments=%5B%223%22%5D&workflowType=machine_learning"
