"""Stage keys and manifests: what makes the pipeline's caching correct."""
from __future__ import annotations

import time

import pytest

from dnact_rl.config import make_config
from dnact_rl.pipeline import STAGES, StageError, manifest_valid, read_manifest, stage_key, write_manifest


def _keys(cfg):
    return {s: stage_key(cfg, s) for s in STAGES}


@pytest.mark.parametrize("override, first_changed", [
    ({"train.lr": 3e-3}, "train"),
    ({"eval.episodes_per_task": 7}, "evaluate"),
    ({"features.extractor": "clip"}, "features"),
    ({"render.ray_batch": 128}, "pretrain"),
    ({"demos.demos_per_task": 3}, "collect"),
    ({"pretrain.tasks": ("DNAct-TurnTap-v0",)}, "collect"),
])
def test_changed_config_changes_exactly_the_downstream_stage_keys(override, first_changed):
    base = make_config("tiny")
    a, b = _keys(base), _keys(base.replace(**override))
    i = STAGES.index(first_changed)
    assert all(a[s] == b[s] for s in STAGES[:i]), (a, b)
    assert all(a[s] != b[s] for s in STAGES[i:]), (a, b)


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
        assert all((after[s] != before[s]) == changes for s in STAGES), (module, before, after)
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


def test_run_stage_reuses_a_done_stage_without_opening_its_tracking(tmp_path):
    import contextlib

    from dnact_rl.pipeline import run_stage, stage_dir

    cfg = make_config("smoke", **{"demos.tasks": ("DNAct-SlideBlock-v0",)})
    folder = stage_dir(tmp_path, cfg, "collect")
    (folder / "store").mkdir(parents=True)
    write_manifest(folder, "collect", stage_key(cfg, "collect"), {"store": folder / "store"})
    opened = []

    @contextlib.contextmanager
    def tracking():
        opened.append(True)
        yield None

    res = run_stage("collect", cfg, tmp_path, tracking=tracking)
    assert (res.folder, res.key, res.ran) == (folder, stage_key(cfg, "collect"), False) and not opened
    with pytest.raises(StageError, match="unknown stage 'deploy'"):
        run_stage("deploy", cfg, tmp_path)
