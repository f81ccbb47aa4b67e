"""``evaluation.run``, the one protocol: best checkpoint chosen on validation and reported on test,
generalization only on variants of the evaluated tasks, finished units reused, stale ones not.

The units run here in this process on the toy env (``toy_suite``), through the same ``eval_unit``
the processes run, with the toy env and named toy policies passed in.
"""
from __future__ import annotations

import functools
import json

import pytest

from dnact_rl.config import ConfigError, make_config
from dnact_rl.evaluation import Evaluation, OraclePolicy, PolicyRun, RandomKeyframePolicy, eval_unit, run
from dnact_rl.runtime import run_units_locally
from dnact_rl.tracking import MemoryLogger
from toy_suite import TOY_TASKS, TOY_VARIATIONS, RecordingFactory, outcomes, small_cfg


def _toy_units(policies, factory, num_variations=TOY_VARIATIONS):
    return run_units_locally(functools.partial(eval_unit, load_fn=policies.__getitem__, env_factory=factory,
                                               num_variations=num_variations))


def test_best_checkpoint_is_chosen_on_validation_and_reported_on_test(tmp_path):
    bounds = make_config("smoke").env.bounds
    ckpts = [str(tmp_path / f"run/checkpoints/step_00000{i}") for i in (2, 4, 6)]
    policies = dict(zip(ckpts, (RandomKeyframePolicy(bounds), OraclePolicy(), RandomKeyframePolicy(bounds))))
    factory = RecordingFactory()
    cfg = small_cfg(**{"eval.generalization": False})
    logger = MemoryLogger()
    ev = run(cfg, [PolicyRun("run", tuple(ckpts), (0, 1))], tmp_path / "out", tasks=TOY_TASKS, logger=logger,
             run_units=_toy_units(policies, factory))
    assert ev.best_checkpoints == {"run": ckpts[1]} and ev.final_checkpoints == {"run": ckpts[2]}
    assert ev.best.overall().mean == 1.0 and ev.final.overall().mean == 0.0 and ev.generalization is None
    assert [s for s, _ in logger.series("val/success/mean")] == [2, 4, 6]
    assert logger.series("best/success/mean") == [(None, 1.0)] and logger.series("success/mean") == [(None, 0.0)]
    test_seeds = {e.env_seed for e in ev.final.episodes} | {e.env_seed for e in ev.best.episodes}
    val_seeds = {c[2] for c in factory.calls} - test_seeds
    assert val_seeds and min(val_seeds) >= cfg.eval.validation_seed_base and min(test_seeds) < cfg.eval.validation_seed_base
    # the reports and the record of the selection, as the evaluate stage and the CLI read them back
    back = Evaluation.load(tmp_path / "out")
    assert outcomes(back.final) == outcomes(ev.final) and back.best_checkpoints == ev.best_checkpoints
    assert back.validation_curves == {"run": [(2, 0.0), (4, 1.0), (6, 0.0)]}
    for kind in ("final", "best"):
        assert json.loads((tmp_path / "out" / kind / "results.json").read_text())["best_checkpoints"] == {"run": ckpts[1]}
    assert (tmp_path / "out" / "frames" / f"{TOY_TASKS[0]}.gif").is_file()


def test_one_checkpoint_is_final_and_best_without_validation(tmp_path):
    factory = RecordingFactory()
    cfg = small_cfg(**{"eval.generalization": False})
    ev = run(cfg, [PolicyRun("only", ("ck",), (0, 1))], tmp_path, tasks=TOY_TASKS,
             run_units=_toy_units({"ck": OraclePolicy()}, factory))
    assert outcomes(ev.best) == outcomes(ev.final) and ev.validation_curves == {}
    assert max(c[2] for c in factory.calls) < cfg.eval.validation_seed_base  # no validation episode played


def test_generalization_plays_only_variants_of_the_evaluated_tasks(tmp_path):
    import envs

    trained = "DNAct-SlideBlock-v0"
    factory = RecordingFactory()
    cfg = small_cfg(**{"eval.generalization": True, "eval.episodes_per_task": 1, "eval.seeds": (0,)})
    ev = run(cfg, [PolicyRun("only", ("ck",), (0,))], tmp_path, tasks=[trained],
             run_units=_toy_units({"ck": OraclePolicy()}, factory, num_variations=lambda t: 2))
    played = {e.task for e in factory.envs}
    variants = played - {trained}
    assert variants and ev.generalization is not None and set(ev.generalization.tasks) == variants
    assert all(envs.task_spec(v).generalization_of == trained for v in variants)
    assert variants == {v for v in envs.list_generalization_tasks() if envs.task_spec(v).generalization_of == trained}


def test_finished_units_are_reused_until_the_config_changes(tmp_path):
    policies = {"ck": RandomKeyframePolicy(make_config("smoke").env.bounds)}
    cfg = small_cfg(**{"eval.generalization": False})
    first_factory, again_factory, changed_factory = RecordingFactory(), RecordingFactory(), RecordingFactory()
    first = run(cfg, [PolicyRun("p", ("ck",), (0, 1))], tmp_path, tasks=TOY_TASKS, run_units=_toy_units(policies, first_factory))
    again = run(cfg, [PolicyRun("p", ("ck",), (0, 1))], tmp_path, tasks=TOY_TASKS, run_units=_toy_units(policies, again_factory))
    assert first_factory.envs and not again_factory.envs  # nothing played again
    assert outcomes(again.final) == outcomes(first.final)
    changed = small_cfg(**{"eval.generalization": False, "eval.episodes_per_task": 2})
    res = run(changed, [PolicyRun("p", ("ck",), (0, 1))], tmp_path, tasks=TOY_TASKS,
              run_units=_toy_units(policies, changed_factory))
    assert changed_factory.envs and len(res.final.episodes) == 2 * 2 * 2


def test_eval_workers_must_be_a_non_negative_int():
    from dnact_rl.evaluation import eval_workers

    assert eval_workers(make_config("tiny", **{"eval.workers": 3})) == 3
    assert 1 <= eval_workers(make_config("tiny")) <= 4
    with pytest.raises(ConfigError, match="eval.workers"):
        make_config("tiny", **{"eval.workers": -1})


def test_units_of_a_few_episodes_play_the_same_episodes_as_whole_tasks(tmp_path):
    """``eval.unit_episodes`` only cuts the work: same episodes, same outcomes, one frame strip per task."""
    policies = {"ck": RandomKeyframePolicy(make_config("smoke").env.bounds)}
    whole_cfg = small_cfg(**{"eval.generalization": False, "eval.episodes_per_task": 5})
    cut_cfg = small_cfg(**{"eval.generalization": False, "eval.episodes_per_task": 5, "eval.unit_episodes": 2})
    whole = run(whole_cfg, [PolicyRun("p", ("ck",), (0, 1))], tmp_path / "whole", tasks=TOY_TASKS,
                run_units=_toy_units(policies, RecordingFactory()))
    cut = run(cut_cfg, [PolicyRun("p", ("ck",), (0, 1))], tmp_path / "cut", tasks=TOY_TASKS,
              run_units=_toy_units(policies, RecordingFactory()))
    units = sorted(p.name for p in (tmp_path / "cut" / "units").glob("*.json"))
    assert len(units) == len(TOY_TASKS) * 3 and any(n.endswith("-ep4-5.json") for n in units)  # 2 + 2 + 1 episodes
    assert sorted(outcomes(cut.final)) == sorted(outcomes(whole.final)) and len(cut.final.episodes) == len(TOY_TASKS) * 2 * 5
    assert cut.final.checkpoint == "ck"
    assert sorted(p.name for p in (tmp_path / "cut" / "frames").iterdir()) == \
        sorted(p.name for p in (tmp_path / "whole" / "frames").iterdir())
    with pytest.raises(ConfigError, match="eval.unit_episodes"):
        make_config("tiny", **{"eval.unit_episodes": -1})


def _eval_unit_killing_its_worker_once(unit, marker_dir, victim, **kwargs):
    """``eval_unit``, except that the first attempt at the ``victim`` task's test unit SIGKILLs its own worker."""
    import os
    import signal
    from pathlib import Path

    marker = Path(marker_dir) / "killed"
    if unit["task"] == victim and unit["split"] == "test" and not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return eval_unit(unit, **kwargs)


@pytest.mark.slow  # ~35 s on 2 loaded cores: three spawned workers import torch, torchrl and the toy suite
def test_an_evaluation_whose_worker_is_killed_once_finishes_with_every_episode_counted(tmp_path, caplog):
    from dnact_rl.runtime import run_units_in_processes

    cfg = small_cfg(**{"eval.generalization": False})
    units = run_units_in_processes(functools.partial(_eval_unit_killing_its_worker_once, marker_dir=str(tmp_path),
                                                     victim=TOY_TASKS[1], load_fn={"ck": OraclePolicy()}.__getitem__,
                                                     env_factory=RecordingFactory(), num_variations=TOY_VARIATIONS),
                                   workers=2, desc="evaluate units")
    with caplog.at_level("WARNING", logger="dnact_rl.runtime"):
        ev = run(cfg, [PolicyRun("p", ("ck",), (0, 1))], tmp_path / "eval", tasks=TOY_TASKS, run_units=units)
    assert (tmp_path / "killed").exists()
    assert len(ev.final.episodes) == len(TOY_TASKS) * 2 * cfg.eval.episodes_per_task  # every episode, once
    assert sorted({(e.task, e.seed, e.episode) for e in ev.final.episodes}) == sorted(
        (t, s, e) for t in TOY_TASKS for s in (0, 1) for e in range(cfg.eval.episodes_per_task))
    assert ev.final.overall().mean == 1.0
    retried = [r.getMessage() for r in caplog.records if "retrying the unit" in r.getMessage()]
    assert len(retried) == 1 and f"unit {TOY_TASKS[1]} test seeds 0,1 checkpoint ck died: SIGKILL" in retried[0]
