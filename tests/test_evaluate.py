"""Evaluation protocol: statistics, seeds, the collector rollout path, tables.

The rollout path is tested on a small TorchRL env of our own (``ToyReachEnv``: visit the
scene's waypoints in order, one keyframe each) with the same keys as the suite env, so the
collector, seeding, planner-failure tally and oracle binding are checked in milliseconds;
``test_oracle_and_random_on_suite_tasks`` runs the same path in the ManiSkill suite.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import EnvBase

from dnact_rl import keys
from dnact_rl.config import make_config
from dnact_rl.evaluate import (
    EpisodeOutcome,
    EvalResult,
    EvaluationError,
    OraclePolicy,
    RandomKeyframePolicy,
    episode_schedule,
    evaluate_policy,
    evaluate_run,
    format_results_markdown,
    select_best_checkpoint,
    success_stats,
    t_interval,
    wilson_interval,
    write_results,
)
from dnact_rl.tracking import MemoryLogger

TOY_TASKS = ("Toy-ReachA-v0", "Toy-ReachB-v0")
TOY_VARIATIONS = {"Toy-ReachA-v0": 2, "Toy-ReachB-v0": 3}


# ============================================================================ a tiny env with the suite's keys
class ToyTask:
    """The 'simulator': waypoints of a scene, the gripper position, and the scripted expert."""

    def __init__(self, task: str, variation: int, seed: int, num_waypoints: int = 3) -> None:
        g = np.random.default_rng([TOY_TASKS.index(task), variation, seed])
        self.waypoints = g.uniform(-0.3, 0.3, size=(num_waypoints, 3)) + np.array([0.0, 0.0, 0.3])
        self.reached = 0
        self.tcp = np.zeros(3)

    def expert_keyframes(self):
        while self.reached < len(self.waypoints):
            yield np.concatenate([self.waypoints[self.reached], [1.0, 0.0, 0.0, 0.0], [1.0, 0.0]]).astype(np.float32)

    def execute(self, action: np.ndarray) -> bool:
        """Move to the action's position; False (planner failure) when it lies above z = 0.8."""
        if action[2] > 0.8:
            return False
        self.tcp = action[:3].copy()
        if self.reached < len(self.waypoints) and np.linalg.norm(self.tcp - self.waypoints[self.reached]) < 0.02:
            self.reached += 1
        return True


class ToyReachEnv(EnvBase):
    """One task; each reset reads the episode's ``"seed"`` and ``VARIATION`` from the reset TensorDict."""

    def __init__(self, task: str) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.task = task
        self.simulator: ToyTask | None = None
        self.resets: list[tuple[int, int]] = []
        self.observation_spec = Composite({
            keys.KEYFRAME_INDEX: Unbounded((), dtype=torch.int64), keys.VARIATION: Unbounded((), dtype=torch.int64),
            keys.TASK_ID: Unbounded((), dtype=torch.int64), keys.PROPRIO: Unbounded((18,)),
            keys.RGB: Unbounded((1, 4, 4, 3), dtype=torch.uint8), keys.PLANNER_FAILED: Binary(1, shape=(1,), dtype=torch.bool)})
        self.action_spec = Unbounded((9,))
        self.reward_spec = Unbounded((1,))
        self.full_done_spec = Composite({k: Binary(1, shape=(1,), dtype=torch.bool)
                                         for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.SUCCESS)})

    def _obs(self, k: int, failed: bool) -> dict:
        s = self.simulator
        proprio = torch.zeros(18)
        proprio[:3] = torch.as_tensor(s.tcp, dtype=torch.float32)
        rgb = torch.full((1, 4, 4, 3), 40 * s.reached, dtype=torch.uint8)
        return {keys.KEYFRAME_INDEX: torch.tensor(k), keys.VARIATION: torch.tensor(self.variation),
                keys.TASK_ID: torch.tensor(TOY_TASKS.index(self.task)), keys.PROPRIO: proprio, keys.RGB: rgb,
                keys.PLANNER_FAILED: torch.tensor([failed])}

    def _reset(self, tensordict=None, **kwargs):
        seed, self.variation = int(tensordict["seed"]), int(tensordict[keys.VARIATION])
        self.resets.append((seed, self.variation))
        self.simulator = ToyTask(self.task, self.variation, seed)
        self.k = 0
        f = torch.zeros(1, dtype=torch.bool)
        return TensorDict({**self._obs(0, False), keys.DONE: f, keys.TERMINATED: f.clone(), keys.TRUNCATED: f.clone(),
                           keys.SUCCESS: f.clone()})

    def _step(self, tensordict):
        ok = self.simulator.execute(tensordict[keys.ACTION].numpy())
        self.k += 1
        success = self.simulator.reached == len(self.simulator.waypoints)
        t = torch.tensor([success])
        return TensorDict({**self._obs(self.k, not ok), keys.REWARD: t.float(), keys.DONE: t.clone(),
                           keys.TERMINATED: t.clone(), keys.TRUNCATED: torch.zeros(1, dtype=torch.bool), keys.SUCCESS: t.clone()})

    def _set_seed(self, seed):
        return seed


class RecordingFactory:
    """Makes one env per task and remembers every (task, seed, variation) reset."""

    def __init__(self) -> None:
        self.envs: list[ToyReachEnv] = []

    def __call__(self, task: str) -> ToyReachEnv:
        self.envs.append(ToyReachEnv(task))
        return self.envs[-1]

    @property
    def calls(self) -> list[tuple[str, int, int]]:
        return [(e.task, v, s) for e in self.envs for s, v in e.resets]


def _cfg(**over):
    base = {"eval.episodes_per_task": 4, "eval.seeds": (0, 1), "eval.validation_episodes": 2, "env.max_keyframes": 6}
    base.update(over)
    return make_config("smoke", **base)


def _evaluate(policy, cfg=None, **kw):
    cfg = cfg or _cfg()
    kw.setdefault("env_factory", RecordingFactory())
    return evaluate_policy(policy, cfg, list(TOY_TASKS), num_variations=TOY_VARIATIONS, **kw)


# ============================================================================ statistics
def test_wilson_interval_matches_reference_values():
    lo, hi = wilson_interval(0, 25)
    assert lo == 0.0 and hi == pytest.approx(0.1332, abs=1e-4)
    lo, hi = wilson_interval(10, 20)
    assert (lo, hi) == (pytest.approx(0.2993, abs=1e-4), pytest.approx(0.7007, abs=1e-4))
    lo, hi = wilson_interval(25, 25)
    assert lo == pytest.approx(0.8668, abs=1e-4) and hi == 1.0
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)


def test_std_over_seeds_reproduces_a_paper_cell():
    # paper, turn tap, DNAct: 73.3 ± 4.6 over 3 seeds of 25 episodes = 19, 19, 17 successes
    st = success_stats({0: (19, 25), 1: (19, 25), 2: (17, 25)})
    assert round(100 * st.mean, 1) == 73.3 and round(100 * st.std, 1) == 4.6
    assert st.successes == 55 and st.episodes == 75 and st.n_seeds == 3
    lo, hi = t_interval([0.76, 0.76, 0.68])
    half = 4.302653 * st.std / math.sqrt(3)  # t_{0.975, 2}
    assert (st.t_low, st.t_high) == (pytest.approx(lo), pytest.approx(hi)) == (pytest.approx(st.mean - half, abs=1e-6),
                                                                              pytest.approx(st.mean + half, abs=1e-6))
    assert st.wilson_low < st.mean < st.wilson_high


def test_single_seed_has_no_t_interval_but_a_wilson_interval():
    st = success_stats({0: (3, 5)})
    assert math.isnan(st.std) and math.isnan(st.t_low)
    assert 0 < st.wilson_low < 0.6 < st.wilson_high < 1


# ============================================================================ seeds and schedule
def test_evaluation_seeds_avoid_demo_seeds_and_validation_seeds():
    cfg = make_config("paper")
    test = episode_schedule(cfg, ["A"], "test", num_variations={"A": 4})
    val = episode_schedule(cfg, ["A"], "validation", num_variations={"A": 4})
    n = cfg.demos.demos_per_task
    demo_seeds = set(range(cfg.demos.seed_offset, cfg.demos.seed_offset + n + n * cfg.demos.max_attempts_factor))
    test_seeds = {e.env_seed for e in test}
    val_seeds = {e.env_seed for e in val}
    assert len(test) == 25 * 3 and len(test_seeds) == 75 and min(test_seeds) >= 10_000
    assert not test_seeds & demo_seeds and not val_seeds & demo_seeds and not test_seeds & val_seeds
    counts = np.bincount([e.variation for e in test if e.seed == 0], minlength=4)
    assert counts.max() - counts.min() <= 1  # every variation equally often


def test_overlapping_demo_seeds_are_rejected():
    cfg = make_config("smoke", **{"demos.seed_offset": 9_999, "demos.holdout_per_task": 0})
    with pytest.raises(EvaluationError, match="overlap"):
        episode_schedule(cfg, ["A"], num_variations={"A": 1})
    with pytest.raises(EvaluationError, match="overlap the validation"):
        episode_schedule(make_config("smoke", **{"demos.seed_offset": 50_500, "demos.holdout_per_task": 0}), ["A"],
                         num_variations={"A": 1})
    with pytest.raises(EvaluationError, match="split"):
        episode_schedule(make_config("smoke"), ["A"], split="train", num_variations={"A": 1})


# ============================================================================ the collector path
def test_oracle_succeeds_and_random_fails_through_the_collector():
    oracle = _evaluate(OraclePolicy())
    rand = _evaluate(RandomKeyframePolicy(make_config("smoke").env.bounds))
    assert oracle.overall().mean == 1.0 and len(oracle.episodes) == 2 * 2 * 4
    assert all(ep.keyframes == 3 for ep in oracle.episodes)  # one keyframe per waypoint, then done
    assert rand.overall().mean == 0.0
    assert all(ep.keyframes == 6 and ep.truncated for ep in rand.episodes)  # the keyframe budget ends them


def test_evaluation_is_deterministic_for_a_fixed_seed():
    bounds = make_config("smoke").env.bounds
    a = _evaluate(RandomKeyframePolicy(bounds), frames_dir=None)
    torch.manual_seed(123)  # the global RNG state must not matter
    b = _evaluate(RandomKeyframePolicy(bounds))
    strip = lambda r: [(e.task, e.seed, e.episode, e.env_seed, e.success, e.keyframes, e.planner_failures) for e in r.episodes]  # noqa: E731
    assert strip(a) == strip(b)
    assert a.planner_failures() > 0  # random actions sometimes land above z = 0.8
    c = _evaluate(RandomKeyframePolicy(bounds), cfg=_cfg(**{"eval.seeds": (2, 3)}))
    assert [e.planner_failures for e in c.episodes] != [e.planner_failures for e in a.episodes]


def test_evaluations_in_concurrent_threads_match_sequential_ones():
    """The pipeline fans evaluation units out over a thread pool: the outcomes must not depend on it."""
    from concurrent.futures import ThreadPoolExecutor

    bounds = make_config("smoke").env.bounds
    strip = lambda r: [(e.task, e.env_seed, e.success, e.keyframes, e.planner_failures) for e in r.episodes]  # noqa: E731
    seed_sets = [(0, 1), (2, 3)]
    alone = [strip(_evaluate(RandomKeyframePolicy(bounds), cfg=_cfg(**{"eval.seeds": s}))) for s in seed_sets]
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(_evaluate, RandomKeyframePolicy(bounds), cfg=_cfg(**{"eval.seeds": s})) for s in seed_sets]
        together = [strip(f.result()) for f in futures]
    assert together == alone


def test_env_receives_the_scheduled_seed_and_variation():
    factory = RecordingFactory()
    res = _evaluate(OraclePolicy(), env_factory=factory, split="validation")
    cfg = _cfg()
    for env in factory.envs:  # one env per task, reset once per scheduled episode (+ the collector's final auto-reset)
        played = [s for s, _ in env.resets]
        expected = [e.env_seed for e in res.episodes if e.task == env.task]
        assert played[:len(expected)] == expected and set(played[len(expected):]) <= {expected[-1]}
    assert min(c[2] for c in factory.calls) >= cfg.eval.validation_seed_base
    assert {(e.task, e.variation) for e in res.episodes} == {("Toy-ReachA-v0", 0), ("Toy-ReachA-v0", 1),
                                                             ("Toy-ReachB-v0", 0), ("Toy-ReachB-v0", 1)}


class FailingPlanner(TensorDictModuleBase):
    """Sends the oracle's keyframes 1 m up (unreachable): every keyframe is a planner failure."""

    in_keys = [keys.KEYFRAME_INDEX]
    out_keys = [keys.ACTION]

    def __init__(self) -> None:
        super().__init__()
        self.oracle = OraclePolicy()

    def bind_env(self, env):
        self.oracle.bind_env(env)

    def forward(self, td):
        td = self.oracle(td)
        a = td[keys.ACTION].clone()
        a[..., 2] += 1.0
        td[keys.ACTION] = a
        return td


def test_planner_failures_count_as_failures_and_are_tallied():
    res = _evaluate(FailingPlanner())
    assert res.overall().mean == 0.0
    assert res.planner_failures() == len(res.episodes) * 6
    assert res.metrics()["planner_failures/total"] == len(res.episodes) * 6


def test_metric_names_cover_tasks_and_variations():
    m = _evaluate(OraclePolicy()).metrics()
    assert m["success/mean"] == 1.0 and m["success/Toy-ReachA-v0"] == 1.0
    assert {"success/Toy-ReachA-v0/v0", "success/Toy-ReachA-v0/v1", "success/Toy-ReachB-v0/v2"} <= set(m)
    assert "success/Toy-ReachA-v0/v2" not in m
    assert m["success/mean/std"] == 0.0 and m["episodes"] == 16.0


def test_rollout_frames_are_written_and_logged(tmp_path):
    logger = MemoryLogger()
    res = _evaluate(OraclePolicy(), logger=logger, frames_dir=tmp_path)
    for t in TOY_TASKS:
        assert (tmp_path / f"{t}.png").stat().st_size > 0 and (tmp_path / f"{t}.gif").stat().st_size > 0
    assert len(logger.artifacts) == 4 and logger.series("success/mean") == [(None, 1.0)]
    assert res.info["episodes_per_minute"] > 0


# ============================================================================ checkpoints
def test_best_checkpoint_is_chosen_on_validation_and_reported_on_test(tmp_path):
    ckpts = [tmp_path / "step_000002", tmp_path / "step_000004", tmp_path / "step_000006"]
    policies = {ckpts[0]: RandomKeyframePolicy(make_config("smoke").env.bounds), ckpts[1]: OraclePolicy(),
                ckpts[2]: RandomKeyframePolicy(make_config("smoke").env.bounds)}
    loaded: list = []

    def load_fn(path):
        loaded.append(path)
        return policies[path], None

    factory = RecordingFactory()
    cfg = _cfg(**{"eval.generalization": False})
    logger = MemoryLogger()
    run = evaluate_run(ckpts, cfg, list(TOY_TASKS), logger=logger, load_fn=load_fn, env_factory=factory,
                       num_variations=TOY_VARIATIONS)
    assert run.best_checkpoint == ckpts[1] and run.final_checkpoint == ckpts[2]
    assert run.best.overall().mean == 1.0 and run.final.overall().mean == 0.0
    assert [s for s, _ in logger.series("val/success/mean")] == [2, 4, 6]
    val_seeds = {e.env_seed for r in run.selection.validation.values() for e in r.episodes}
    test_seeds = {e.env_seed for e in run.final.episodes}
    assert min(val_seeds) >= cfg.eval.validation_seed_base and not val_seeds & test_seeds
    assert {c[2] for c in factory.calls} == val_seeds | test_seeds
    assert logger.series("best/success/mean") == [(None, 1.0)] and logger.series("success/mean") == [(None, 0.0)]
    sel = select_best_checkpoint(ckpts[:1], cfg, list(TOY_TASKS), load_fn=load_fn, env_factory=factory,
                                 num_variations=TOY_VARIATIONS)
    assert sel.best == ckpts[0]
    # a single checkpoint is final and best; generalization variants are evaluated with the final one
    one = evaluate_run(ckpts[1:2], cfg, TOY_TASKS[:1], load_fn=load_fn, env_factory=factory, num_variations=TOY_VARIATIONS,
                       generalization=[TOY_TASKS[1]], logger=logger)
    assert one.selection is None and one.best_checkpoint == one.final_checkpoint == ckpts[1]
    assert one.generalization is not None and one.generalization.tasks == (TOY_TASKS[1],)
    assert one.generalization.overall().mean == 1.0 and logger.series("generalization/success/mean") == [(None, 1.0)]
    # generalization=True rolls out only the suite's variants of the evaluated tasks (none of the toy tasks):
    # every env the factory built is a toy task, none a variant of a task the policy never trained on
    factory.envs.clear()
    none = evaluate_run(ckpts[1:2], cfg, TOY_TASKS[:1], load_fn=load_fn, env_factory=factory, num_variations=TOY_VARIATIONS,
                        generalization=True)
    assert none.generalization is None and {c[0] for c in factory.calls} == {TOY_TASKS[0]}


def test_generalization_tasks_are_the_variants_of_the_trained_tasks():
    import envs

    from dnact_rl.evaluate import generalization_tasks

    variants = generalization_tasks(["DNAct-SlideBlock-v0"])
    assert variants and all(envs.task_spec(v).generalization_of == "DNAct-SlideBlock-v0" for v in variants)
    assert generalization_tasks(["DNAct-TurnTap-v0"]) == [v for v in generalization_tasks()
                                                          if envs.task_spec(v).generalization_of == "DNAct-TurnTap-v0"]


# ============================================================================ results and tables
def _synthetic(method_rates: dict[int, list[bool]], task="T-A") -> EvalResult:
    eps = [EpisodeOutcome(task, e % 2, s, e, 10_000 + 1000 * s + e, ok, 3, 0, not ok)
           for s, outcomes in method_rates.items() for e, ok in enumerate(outcomes)]
    return EvalResult("test", (task,), tuple(method_rates), eps)


def test_results_tables_round_trip(tmp_path):
    a = _evaluate(OraclePolicy())
    b = _evaluate(RandomKeyframePolicy(make_config("smoke").env.bounds))
    paths = write_results({"oracle": a, "random": b}, tmp_path, title="toy")
    md = paths["md"].read_text()
    assert "| Toy-ReachA-v0 | 100.0 ± 0.0 [" in md and "| **Average** |" in md and "random" in md
    rows = paths["csv"].read_text().splitlines()
    assert rows[0].startswith("method,task,variation,mean,std")
    assert sum(1 for r in rows if r.startswith("oracle,Toy-ReachB-v0,")) == 1 + 3  # task row + 3 variations
    doc = json.loads(paths["json"].read_text())
    back = EvalResult.from_dict(doc["results"]["oracle"])
    assert back.metrics() == a.metrics()
    assert format_results_markdown({"oracle": a}).count("\n|") >= 3


def test_merge_combines_seeds_and_rejects_duplicates():
    r0 = _synthetic({0: [True, False, True, True]})
    r1 = _synthetic({1: [False, False, True, False]})
    m = EvalResult.merge([r0, r1])
    st = m.task_stats("T-A")
    assert st.per_seed == {0: 0.75, 1: 0.25} and st.mean == 0.5 and st.episodes == 8
    with pytest.raises(EvaluationError, match="more than one"):
        EvalResult.merge([r0, r0])


def test_corrupt_result_file_is_reported(tmp_path):
    p = tmp_path / "r.json"
    p.write_text("{not json")
    with pytest.raises(EvaluationError, match="not valid JSON"):
        EvalResult.load(p)
    r = _synthetic({0: [True]})
    assert EvalResult.load(r.save(tmp_path / "ok.json")).overall().mean == 1.0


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
