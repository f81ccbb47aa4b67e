"""The stage graph, its keys and manifests, and the runner's plan: what makes the pipeline's caching correct."""
from __future__ import annotations

import ast
import time
from pathlib import Path

import pytest

from dnact_rl.config import make_config
from dnact_rl.pipeline import (STAGES, StageError, manifest_valid, plan_stages, read_manifest, stage, stage_calls, stage_key,
                               write_manifest)

NAMES = [s.name for s in STAGES]
ROOT = Path(__file__).resolve().parents[1]


def _keys(cfg):
    return {s.name: stage_key(cfg, s.name) for s in STAGES if s.applies(cfg)}


@pytest.mark.parametrize("override, first_changed", [
    ({"train.lr": 3e-3}, "train"),
    ({"eval.episodes_per_task": 7}, "evaluate"),
    ({"features.extractor": "clip"}, "features"),
    ({"render.ray_batch": 128}, "pretrain"),
    ({"demos.demos_per_task": 3}, "collect"),
    ({"pretrain.tasks": ("DNAct-TurnTap-v0",)}, "pretrain"),  # a training task: pretraining reads the training store
])
def test_changed_config_changes_exactly_the_downstream_stage_keys(override, first_changed):
    base = make_config("tiny")
    a, b = _keys(base), _keys(base.replace(**override))
    assert a.keys() == b.keys()
    i = NAMES.index(first_changed)
    assert all(a[s] == b[s] for s in a if NAMES.index(s) < i), (a, b)
    assert all(a[s] != b[s] for s in a if NAMES.index(s) >= i), (a, b)


def test_pretraining_on_other_tasks_adds_their_own_collect_stage_and_keeps_the_training_tasks_one():
    """Task-agnostic pretraining: the training tasks' demos stay the very stage every other method has; the other
    tasks' demos are a stage of their own, keyed by those tasks only, without held-out demos."""
    from dnact_rl.pipeline import collect_units

    base = make_config("tiny")  # TurnTap, LiftCylinder, MeatOffGrill
    other = base.replace(**{"pretrain.tasks": ("DNAct-SlideBlock-v0", "DNAct-TurnTap-v0")})
    a, b = _keys(base), _keys(other)
    assert "pretrain_collect" not in a and set(b) == set(a) | {"pretrain_collect"}
    assert a["collect"] == b["collect"]
    assert all(a[s] != b[s] for s in ("features", "pretrain", "train", "evaluate"))
    # keyed by the pretraining-only tasks: a training task added to pretrain.tasks does not change it
    assert stage_key(other.replace(**{"pretrain.tasks": ("DNAct-SlideBlock-v0",)}), "pretrain_collect") == b["pretrain_collect"]
    calls = stage_calls(other, "/w")
    units = collect_units(calls["pretrain_collect"][0].cfg, "/w/p")
    assert [u["task"] for u in units] == ["DNAct-SlideBlock-v0"] and all(u["store"] == "/w/p/store" for u in units)
    assert [c.stage for c in calls["features"]] == ["features"]
    assert set(calls["features"][0].inputs) == {"collect", "pretrain_collect"}


def test_pretrain_demos_per_task_sizes_only_the_pretraining_only_tasks_store():
    """``pretrain.demos_per_task`` (task-agnostic pretraining's fifty) is the other tasks' demo count; the training
    tasks' store and the keys of a config without pretraining-only tasks stay as they were."""
    from dnact_rl.pipeline import collect_units, pretrain_demos_config

    base = make_config("tiny").replace(**{"pretrain.tasks": ("DNAct-SlideBlock-v0",)})
    fifty = base.replace(**{"pretrain.demos_per_task": 50})
    assert pretrain_demos_config(base).demos.demos_per_task == base.demos.demos_per_task  # 0: demos.demos_per_task
    assert pretrain_demos_config(fifty).demos.demos_per_task == 50
    a, b = _keys(base), _keys(fifty)
    assert a["collect"] == b["collect"] and all(a[s] != b[s] for s in ("pretrain_collect", "pretrain", "train"))
    call = stage_calls(fifty, "/w")["pretrain_collect"][0]
    assert call.cfg.demos.demos_per_task == 50 and call.cfg.demos.holdout_per_task == 0
    assert [u["task"] for u in collect_units(call.cfg, "/w/p")] == ["DNAct-SlideBlock-v0"]
    # at 0 the field is not hashed: the stages stored before it keep their keys
    assert _keys(make_config("tiny")) == _keys(make_config("tiny").replace(**{"pretrain.demos_per_task": 0}))
    assert "demos_per_task" not in make_config("tiny").pretrain.hashed_dict()


@pytest.mark.parametrize("pretrain_tasks, reads", [
    ((), ["collect"]),  # the default: pretrain on the training tasks
    (("DNAct-SlideBlock-v0",), ["pretrain_collect"]),  # task-agnostic: only the other tasks' store
    (("DNAct-SlideBlock-v0", "DNAct-TurnTap-v0"), ["collect", "pretrain_collect"]),
])
def test_pretraining_reads_the_stores_that_hold_its_tasks(pretrain_tasks, reads):
    from dnact_rl.pipeline import pretrain_stores

    cfg = make_config("tiny", **{"pretrain.tasks": pretrain_tasks})
    calls = stage_calls(cfg, "/w")
    for name in ("features", "pretrain"):
        call = calls[name][0]
        assert pretrain_stores(call) == [Path(call.inputs[r]) / "store" for r in reads], name


def test_the_stage_order_is_declared_once_and_the_runner_walks_it():
    """STAGES lists every stage after its upstream stages; the runner's calls follow it; the flows and compare name no
    stage body and call the runner (the order is written nowhere else)."""
    for i, st in enumerate(STAGES):
        assert all(u in NAMES[:i] for u in st.upstream), st.name
    for cfg in (make_config("tiny"), make_config("tiny", **{"variant.use_pretrained_encoder": False}),
                make_config("paper", **{"pretrain.tasks": ("DNAct-SlideBlock-v0",), "demos.tasks": ("DNAct-TurnTap-v0",)})):
        order = [c.stage for c in plan_stages(cfg, "/nonexistent").calls]
        assert order == [s.name for s in STAGES if s.applies(cfg) for _ in (cfg.eval.seeds if s.per_seed and cfg.eval.train_per_seed else [0])]
    bodies = {st.run.__name__ for st in STAGES}
    for path in [*sorted((ROOT / "flows").glob("*.py")), ROOT / "dnact_rl" / "compare.py"]:
        tree = ast.parse(path.read_text())
        named = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} | {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        named |= {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
        assert not named & bodies, (path.name, named & bodies)
        # no stage run by naming it (``run_stage("train", ...)``), no sequence of stages spelled out
        calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
                 and not (isinstance(n.func, ast.Attribute) and n.func.attr == "get")]  # reading a result is no order
        passed = [a.value for n in calls for a in n.args if isinstance(a, ast.Constant)]
        listed = [[e.value for e in n.elts if isinstance(e, ast.Constant) and e.value in NAMES]
                  for n in ast.walk(tree) if isinstance(n, (ast.List, ast.Tuple))]
        assert not set(passed) & set(NAMES) and all(len(x) < 3 for x in listed), (path.name, set(passed) & set(NAMES), listed)
    for path in ("flows/dnact_pipeline.py", "dnact_rl/compare.py"):
        assert "plan_stages" in (ROOT / path).read_text() or "run_stages" in (ROOT / path).read_text(), path


def test_a_change_to_the_code_that_makes_the_demos_changes_every_stage_key(monkeypatch):
    """Demos recorded by an older expert are not reused: the collect key hashes the collected tasks' modules and the
    demo-making code; a task module outside the collected tasks does not matter."""
    import dnact_rl.pipeline as P

    cfg = make_config("tiny")  # TurnTap, LiftCylinder, MeatOffGrill
    before = _keys(cfg)
    assert _keys(cfg) == before  # stable
    real = P._module_source
    for module, changes in (("envs.tasks.turn_tap", True), ("envs.planner", True), ("envs.tasks.open_door", False)):
        monkeypatch.setattr(P, "_module_source", lambda m, module=module: real(m) + (b"# edited" if m == module else b""))
        after = _keys(cfg)
        assert all((after[s] != before[s]) == changes for s in before), (module, before, after)
    monkeypatch.setattr(P, "_module_source", real)
    with pytest.raises(StageError, match="cannot find the source of module 'envs.no_such_module'"):
        P._module_source("envs.no_such_module")


@pytest.mark.parametrize("task, base_module", [("DNAct-OpenFridge-v0", "envs.tasks.open_door"),
                                               ("DNAct-SlideBlockLarge-v0", "envs.tasks.slide_block")])
def test_the_demo_key_hashes_the_modules_of_a_tasks_base_classes(monkeypatch, task, base_module):
    """OpenFridge's scene and expert live in open_door.py's base class, a variant's in its task's module."""
    import dnact_rl.pipeline as P

    before = P.demo_code_hash([task])
    real = P._module_source
    monkeypatch.setattr(P, "_module_source", lambda m: real(m) + (b"# edited" if m == base_module else b""))
    assert P.demo_code_hash([task]) != before


def test_unknown_stage_is_rejected():
    with pytest.raises(StageError, match="unknown stage 'deploy'"):
        stage_key(make_config("tiny"), "deploy")


def test_manifest_is_invalid_when_an_output_or_an_upstream_changes(tmp_path):
    up, down = tmp_path / "up", tmp_path / "down"
    (up / "data").mkdir(parents=True)
    (up / "data" / "a.bin").write_bytes(b"1234")
    write_manifest(up, "collect", "k1", {"store": up / "data"})
    (down).mkdir()
    (down / "ck.bin").write_bytes(b"weights")
    write_manifest(down, "features", "k2", {"cache": down / "ck.bin"}, upstream=[up])
    assert manifest_valid(up, "k1") and manifest_valid(down, "k2")
    assert not manifest_valid(down, "other-key")
    (down / "ck.bin").write_bytes(b"weightz")  # same size, different content
    assert not manifest_valid(down, "k2")
    (down / "ck.bin").write_bytes(b"weights")
    assert manifest_valid(down, "k2")
    time.sleep(0.01)
    write_manifest(up, "collect", "k1", {"store": up / "data"})  # the upstream stage ran again
    assert not manifest_valid(down, "k2")


def test_missing_or_corrupt_manifest_names_the_path(tmp_path):
    with pytest.raises(StageError, match=str(tmp_path)):
        read_manifest(tmp_path)
    (tmp_path / "stage.json").write_text("{not json")
    with pytest.raises(StageError, match="corrupt"):
        read_manifest(tmp_path)
    assert not manifest_valid(tmp_path, "k")


def _finish(call, workdir):
    """Write what a finished call leaves (an output and its manifest, reading its inputs) without running it."""
    call.folder.mkdir(parents=True, exist_ok=True)
    (call.folder / "out.bin").write_bytes(call.key.encode())
    write_manifest(call.folder, call.stage, call.key, {"out": call.folder / "out.bin"}, upstream=call.upstream_folders())


def _lfs_two_seeds():
    return make_config("smoke", **{"demos.tasks": ("DNAct-SlideBlock-v0",), "variant.use_pretrained_encoder": False,
                                   "eval.seeds": (0, 1), "eval.train_per_seed": True})


def test_a_finished_evaluation_is_reused_even_where_an_input_it_was_made_from_is_gone(tmp_path):
    cfg = _lfs_two_seeds()
    plan = plan_stages(cfg, tmp_path)
    assert [c.run_name for c in plan.pending] == ["collect", "train/seed0", "train/seed1", "evaluate"]
    for c in plan.pending:
        _finish(c, tmp_path)
    assert plan_stages(cfg, tmp_path).pending == []
    (plan.folders["collect"] / "stage.json").unlink()
    assert plan_stages(cfg, tmp_path).pending == []  # the evaluation is done: its inputs are not looked at
    assert [c.run_name for c in plan_stages(cfg, tmp_path, targets=("collect",)).pending] == ["collect"]


def test_a_stage_that_runs_reruns_the_finished_stages_that_read_it(tmp_path):
    """A missing second policy needs the demos; when they must be collected again, the first policy, trained on the
    old ones, is trained again too, so both policies the evaluation plays come from the same demos."""
    cfg = _lfs_two_seeds()
    plan = plan_stages(cfg, tmp_path)
    for c in plan.pending:
        _finish(c, tmp_path)
    seed1 = plan.folders["train"][1]
    (seed1 / "stage.json").unlink()
    assert [c.run_name for c in plan_stages(cfg, tmp_path).pending] == ["train/seed1", "evaluate"]
    (plan.folders["collect"] / "stage.json").unlink()
    assert [c.run_name for c in plan_stages(cfg, tmp_path).pending] == ["collect", "train/seed0", "train/seed1", "evaluate"]


def test_given_folders_are_inputs_not_calls_and_a_stage_the_config_has_not_is_refused(tmp_path):
    cfg = _lfs_two_seeds()
    given = {"train": {0: tmp_path / "a", 1: tmp_path / "b"}}
    plan = plan_stages(cfg, tmp_path, given=given)
    assert [c.stage for c in plan.pending] == ["evaluate"] and plan.pending[0].inputs == {"train": given["train"]}
    with pytest.raises(StageError, match="the config has no pretrain stage"):
        plan_stages(cfg, tmp_path, given={"pretrain": tmp_path})
    with pytest.raises(StageError, match="unknown stage 'deploy'"):
        stage("deploy")


def test_a_stage_call_survives_the_trip_to_a_prefect_task():
    import json

    from dnact_rl.pipeline import StageCall

    for calls in stage_calls(_lfs_two_seeds(), "/w", inference_overrides={"variant.actions_from_diffusion": True}).values():
        for c in calls:
            assert StageCall.from_dict(json.loads(json.dumps(c.to_dict()))) == c
