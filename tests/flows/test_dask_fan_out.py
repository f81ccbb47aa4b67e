"""Collection and evaluation fan out through Prefect's Dask task runner (the ``dask`` extra,
``DNACT_TASK_RUNNER=dask`` / ``DNACT_DASK_ADDRESS``) on a LocalCluster of two worker processes, and give
the same demos and the same episodes as the sequential run."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dnact_rl.config import make_config

pytest.importorskip("prefect_dask", reason="the dask extra (scripts/test.sh installs requirements-dask.lock)")
pytest.importorskip("distributed", reason="the dask extra (scripts/test.sh installs requirements-dask.lock)")

pytestmark = pytest.mark.slow

TASK = "DNAct-LiftCylinder-v0"


def _cfg():
    """Smoke sizes (32 px images), one task: 1 demo + 1 held-out demo = two collect units; a policy trained
    from scratch for 2 iterations with 2 checkpoints = two validation units, then 2 test episodes."""
    return make_config("smoke", **{"demos.tasks": (TASK,), "variant.use_pretrained_encoder": False,
                                  "train.iterations": 2, "train.checkpoint_every": 1, "train.log_every": 1,
                                  "eval.episodes_per_task": 2, "eval.validation_episodes": 1,
                                  "eval.workers": 2})  # > 1: the thread runner would send units to local processes


@pytest.fixture(scope="module")
def harness():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def _episodes(store_dir: Path) -> dict[str, tuple]:
    """Each stored demo's seed, variation and keyframe actions, by episode id."""
    from dnact_rl import keys
    from storage.demo_store import DemoStore

    store = DemoStore(store_dir)
    out = {}
    for eid in store.episode_ids(TASK):
        ep = store.load_episode(eid)
        out[eid] = (ep.meta["seed"], ep.meta["variation"], ep.keyframes[keys.ACTION].numpy())
    return out


def _same_demos(a: Path, b: Path) -> None:
    ea, eb = _episodes(a), _episodes(b)
    assert ea and sorted(ea) == sorted(eb)
    for eid in ea:
        assert ea[eid][:2] == eb[eid][:2], eid
        assert np.allclose(ea[eid][2], eb[eid][2], atol=1e-5), eid


def _unit_episodes(results_dir: Path) -> dict[str, list[tuple]]:
    """Every evaluation unit's episodes (without wall-clock times), by unit file name."""
    out = {}
    for f in sorted((results_dir / "units").glob("*.json")):
        eps = json.loads(f.read_text())["episodes"]
        out[f.name] = [(e["task"], e["variation"], e["seed"], e["episode"], e["env_seed"], e["success"], e["keyframes"],
                        e["planner_failures"], e["truncated"]) for e in eps]
    return out


def test_collect_and_evaluate_fan_out_on_a_dask_cluster_match_the_sequential_run(harness, cluster, tmp_path, monkeypatch,
                                                                                  one_thread):
    from distributed import Client, get_task_stream

    from dnact_rl import pipeline
    from flows._runner import task_runner_for
    from flows.collect_demos import collect_demos_flow
    from flows.evaluate import evaluate_flow

    cfg = _cfg()
    monkeypatch.setenv("DNACT_DASK_ADDRESS", cluster.scheduler_address)
    runner = task_runner_for("dask")
    assert type(runner).__name__ == "DaskTaskRunner" and runner.address == cluster.scheduler_address

    # the sequential run: every unit in this process
    seq = tmp_path / "sequential"
    in_process = pipeline.LocalExecutor(workers=1)
    seq_demos = pipeline.run_stages(cfg, seq, targets=("collect",), executor=in_process).folders["collect"]
    train_dir = pipeline.run_stages(cfg, tmp_path / "train", targets=("train",), given={"collect": seq_demos},
                                    executor=in_process).folders["train"][0]
    assert len(pipeline.train_checkpoints(train_dir)) == 2
    seq_eval = pipeline.run_stages(cfg, seq, given={"train": {0: train_dir}}, executor=in_process).folders["evaluate"]

    # the same stages as Prefect flows whose mapped units run on the two Dask workers
    fanned = tmp_path / "dask"
    with Client(cluster) as client, get_task_stream(client=client) as collect_stream:
        dask_demos = collect_demos_flow.with_options(task_runner=task_runner_for("dask"))(
            config_json=cfg.to_json(), workdir=str(fanned))
    with Client(cluster) as client, get_task_stream(client=client) as eval_stream:
        res = evaluate_flow.with_options(task_runner=task_runner_for("dask"))(
            train_dirs={0: str(train_dir)}, config_json=cfg.to_json(), workdir=str(fanned))

    workers = set(cluster.scheduler_info["workers"])
    collect_tasks = [t for t in collect_stream.data if t["worker"] in workers]
    assert len(collect_tasks) >= len(pipeline.collect_units(cfg, seq_demos)) == 2, collect_stream.data
    _same_demos(seq_demos / "store", Path(dask_demos) / "store")
    _same_demos(seq_demos / pipeline.HOLDOUT, Path(dask_demos) / pipeline.HOLDOUT)

    seq_units, dask_units = _unit_episodes(seq_eval), _unit_episodes(Path(res["results_dir"]))
    eval_tasks = [t for t in eval_stream.data if t["worker"] in workers]
    assert len(eval_tasks) >= len(dask_units) >= 3, (eval_stream.data, sorted(dask_units))  # 2 validation + final (+ best)
    assert dask_units == seq_units
    assert sum(len(e) for n, e in dask_units.items() if n.startswith("test-")) >= 2
    # and the same final table
    final = [json.loads((d / "final" / "results.json").read_text())["results"] for d in (seq_eval, Path(res["results_dir"]))]
    assert [{m: r["summary"] for m, r in f.items()} for f in final][0] == {m: r["summary"] for m, r in final[1].items()}
