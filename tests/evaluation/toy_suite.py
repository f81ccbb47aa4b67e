"""A tiny TorchRL env with the suite env's keys, for testing the evaluation path in milliseconds.

``ToyReachEnv``: visit the scene's waypoints in order, one keyframe each; a keyframe above
z = 0.8 is a planner failure. Each reset reads the episode's ``"seed"`` and ``VARIATION`` from
the reset TensorDict, as ``envs.torchrl_env`` does. Any task name works (its scene is drawn
from the name, variation and seed), so the protocol's choice of suite tasks can be played here.
"""
from __future__ import annotations

import zlib

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import EnvBase

from dnact_rl import keys
from dnact_rl.config import make_config
from dnact_rl.evaluation import EpisodeOutcome, EvalResult, OraclePolicy, evaluate_policy

TOY_TASKS = ("Toy-ReachA-v0", "Toy-ReachB-v0")
TOY_VARIATIONS = {"Toy-ReachA-v0": 2, "Toy-ReachB-v0": 3}


class ToyTask:
    """The 'simulator': waypoints of a scene, the gripper position, and the scripted expert."""

    def __init__(self, task: str, variation: int, seed: int, num_waypoints: int = 3) -> None:
        g = np.random.default_rng([zlib.crc32(task.encode()), variation, seed])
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
                keys.TASK_ID: torch.tensor(TOY_TASKS.index(self.task) if self.task in TOY_TASKS else -1), keys.PROPRIO: proprio, keys.RGB: rgb,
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


def small_cfg(**over):
    base = {"eval.episodes_per_task": 4, "eval.seeds": (0, 1), "eval.validation_episodes": 2, "env.max_keyframes": 6}
    base.update(over)
    return make_config("smoke", **base)


def evaluate_toy(policy, cfg=None, **kw):
    cfg = cfg or small_cfg()
    kw.setdefault("env_factory", RecordingFactory())
    return evaluate_policy(policy, cfg, list(TOY_TASKS), num_variations=TOY_VARIATIONS, **kw)


def outcomes(result: EvalResult) -> list[tuple]:
    """Everything an episode's outcome says except its wall time."""
    return [(e.task, e.variation, e.seed, e.episode, e.env_seed, e.success, e.keyframes, e.planner_failures, e.truncated)
            for e in result.episodes]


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


def synthetic(method_rates: dict[int, list[bool]], task="T-A") -> EvalResult:
    eps = [EpisodeOutcome(task, e % 2, s, e, 10_000 + 1000 * s + e, ok, 3, 0, not ok)
           for s, outcomes in method_rates.items() for e, ok in enumerate(outcomes)]
    return EvalResult("test", (task,), tuple(method_rates), eps)
