"""Rollouts through the TorchRL collector: seeds reach the env, outcomes are tallied, episodes are
deterministic functions of their seeds. On the toy env (``toy_suite``) in milliseconds; the last test
runs the same path in the ManiSkill suite."""
from __future__ import annotations

import pytest
import torch

from dnact_rl.config import make_config
from dnact_rl.evaluation import OraclePolicy, RandomKeyframePolicy, evaluate_policy
from dnact_rl.tracking import MemoryLogger
from toy_suite import TOY_TASKS, FailingPlanner, RecordingFactory, evaluate_toy, small_cfg


def test_oracle_succeeds_and_random_fails_through_the_collector():
    oracle = evaluate_toy(OraclePolicy())
    rand = evaluate_toy(RandomKeyframePolicy(make_config("smoke").env.bounds))
    assert oracle.overall().mean == 1.0 and len(oracle.episodes) == 2 * 2 * 4
    assert all(ep.keyframes == 3 for ep in oracle.episodes)  # one keyframe per waypoint, then done
    assert rand.overall().mean == 0.0
    assert all(ep.keyframes == 6 and ep.truncated for ep in rand.episodes)  # the keyframe budget ends them


def test_evaluation_is_deterministic_for_a_fixed_seed():
    bounds = make_config("smoke").env.bounds
    a = evaluate_toy(RandomKeyframePolicy(bounds), frames_dir=None)
    torch.manual_seed(123)  # the global RNG state must not matter
    b = evaluate_toy(RandomKeyframePolicy(bounds))
    strip = lambda r: [(e.task, e.seed, e.episode, e.env_seed, e.success, e.keyframes, e.planner_failures) for e in r.episodes]  # noqa: E731
    assert strip(a) == strip(b)
    assert a.planner_failures() > 0  # random actions sometimes land above z = 0.8
    c = evaluate_toy(RandomKeyframePolicy(bounds), cfg=small_cfg(**{"eval.seeds": (2, 3)}))
    assert [e.planner_failures for e in c.episodes] != [e.planner_failures for e in a.episodes]


def test_evaluations_in_concurrent_threads_match_sequential_ones():
    """The pipeline fans evaluation units out over a thread pool: the outcomes must not depend on it."""
    from concurrent.futures import ThreadPoolExecutor

    bounds = make_config("smoke").env.bounds
    strip = lambda r: [(e.task, e.env_seed, e.success, e.keyframes, e.planner_failures) for e in r.episodes]  # noqa: E731
    seed_sets = [(0, 1), (2, 3)]
    alone = [strip(evaluate_toy(RandomKeyframePolicy(bounds), cfg=small_cfg(**{"eval.seeds": s}))) for s in seed_sets]
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(evaluate_toy, RandomKeyframePolicy(bounds), cfg=small_cfg(**{"eval.seeds": s})) for s in seed_sets]
        together = [strip(f.result()) for f in futures]
    assert together == alone


def test_env_receives_the_scheduled_seed_and_variation():
    factory = RecordingFactory()
    res = evaluate_toy(OraclePolicy(), env_factory=factory, split="validation")
    cfg = small_cfg()
    for env in factory.envs:  # one env per task, reset once per scheduled episode (+ the collector's final auto-reset)
        played = [s for s, _ in env.resets]
        expected = [e.env_seed for e in res.episodes if e.task == env.task]
        assert played[:len(expected)] == expected and set(played[len(expected):]) <= {expected[-1]}
    assert min(c[2] for c in factory.calls) >= cfg.eval.validation_seed_base
    assert {(e.task, e.variation) for e in res.episodes} == {("Toy-ReachA-v0", 0), ("Toy-ReachA-v0", 1),
                                                             ("Toy-ReachB-v0", 0), ("Toy-ReachB-v0", 1)}


def test_planner_failures_count_as_failures_and_are_tallied():
    res = evaluate_toy(FailingPlanner())
    assert res.overall().mean == 0.0
    assert res.planner_failures() == len(res.episodes) * 6
    assert res.metrics()["planner_failures/total"] == len(res.episodes) * 6


def test_metric_names_cover_tasks_and_variations():
    m = evaluate_toy(OraclePolicy()).metrics()
    assert m["success/mean"] == 1.0 and m["success/Toy-ReachA-v0"] == 1.0
    assert {"success/Toy-ReachA-v0/v0", "success/Toy-ReachA-v0/v1", "success/Toy-ReachB-v0/v2"} <= set(m)
    assert "success/Toy-ReachA-v0/v2" not in m
    assert m["success/mean/std"] == 0.0 and m["episodes"] == 16.0


def test_rollout_frames_are_written_and_logged(tmp_path):
    logger = MemoryLogger()
    res = evaluate_toy(OraclePolicy(), logger=logger, frames_dir=tmp_path)
    for t in TOY_TASKS:
        assert (tmp_path / f"{t}.png").stat().st_size > 0 and (tmp_path / f"{t}.gif").stat().st_size > 0
    assert len(logger.artifacts) == 4 and logger.series("success/mean") == [(None, 1.0)]
    assert res.info["episodes_per_minute"] > 0


# ============================================================================ the suite env
@pytest.mark.slow
@pytest.mark.sim
def test_oracle_and_random_on_suite_tasks(tmp_path):
    """The same collector path in ManiSkill: the scripted expert succeeds, random keyframes do not."""
    import envs

    tasks = [t for t in ("DNAct-SlideBlock-v0", "DNAct-LiftCylinder-v0") if t in envs.list_tasks()]
    assert tasks, f"expected SlideBlock/LiftCylinder in the suite {envs.list_tasks()}"
    cfg = make_config("smoke", **{"eval.episodes_per_task": 2, "env.max_keyframes": 12})
    oracle = evaluate_policy(OraclePolicy(), cfg, tasks, frames_dir=tmp_path)
    rand = evaluate_policy(RandomKeyframePolicy(cfg.env.bounds), cfg, tasks)
    assert oracle.overall().mean == 1.0, [(e.task, e.env_seed, e.keyframes, e.planner_failures) for e in oracle.episodes]
    assert rand.overall().mean == 0.0
    assert {e.variation for e in oracle.episodes} == {0, 1}
    assert (tmp_path / f"{tasks[0]}.png").exists()
    again = evaluate_policy(OraclePolicy(), cfg, tasks[:1])
    assert [e.keyframes for e in again.episodes] == [e.keyframes for e in oracle.episodes if e.task == tasks[0]]
