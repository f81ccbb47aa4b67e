"""Evaluation throughput: episodes per minute through the collector path.

Measures, on this machine:

1. the collector path's own overhead (a trivial in-process env, no simulator);
2. the suite env with the scripted oracle and with random keyframes;
3. the suite env with a freshly initialised DNAct actor (LfS variant: no pretrained encoder
   needed) at the chosen preset — the per-keyframe network cost inside an episode.

Env start-up (the first ManiSkill env builds the renderer, ~10 s on lavapipe) is timed
separately from the episodes. Usage::

    .venv/bin/python benchmarks/bench_eval.py [--preset smoke|tiny] [--episodes 4] [--task DNAct-SlideBlock-v0]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictModuleBase  # noqa: E402
from torchrl.data import Binary, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from dnact_rl import keys  # noqa: E402
from dnact_rl.config import make_config  # noqa: E402
from dnact_rl.evaluation import OraclePolicy, RandomKeyframePolicy, evaluate_policy, make_env_factory  # noqa: E402


class _CountingEnv(EnvBase):
    """Ends each episode after 4 steps; reads the reset seed/variation like the suite env."""

    def __init__(self) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite({keys.KEYFRAME_INDEX: Unbounded((), dtype=torch.int64),
                                           keys.VARIATION: Unbounded((), dtype=torch.int64)})
        self.action_spec = Unbounded((9,))
        self.reward_spec = Unbounded((1,))
        self.full_done_spec = Composite({k: Binary(1, shape=(1,), dtype=torch.bool)
                                         for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.SUCCESS)})

    def _reset(self, td=None, **kw):
        self.k, self.v = 0, int(td[keys.VARIATION]) if td is not None and keys.VARIATION in td.keys() else 0
        f = torch.zeros(1, dtype=torch.bool)
        return TensorDict({keys.KEYFRAME_INDEX: torch.tensor(0), keys.VARIATION: torch.tensor(self.v), keys.DONE: f,
                           keys.TERMINATED: f.clone(), keys.TRUNCATED: f.clone(), keys.SUCCESS: f.clone()})

    def _step(self, td):
        self.k += 1
        d = torch.tensor([self.k >= 4])
        return TensorDict({keys.KEYFRAME_INDEX: torch.tensor(self.k), keys.VARIATION: torch.tensor(self.v),
                           keys.REWARD: d.float(), keys.DONE: d, keys.TERMINATED: d.clone(),
                           keys.TRUNCATED: torch.zeros(1, dtype=torch.bool), keys.SUCCESS: d.clone()})

    def _set_seed(self, seed):
        return seed


class _Zero(TensorDictModuleBase):
    in_keys = [keys.KEYFRAME_INDEX]
    out_keys = [keys.ACTION]

    def forward(self, td):
        td.set(keys.ACTION, torch.zeros(*td.batch_size, 9))
        return td


def _line(name: str, res, extra: str = "") -> None:
    eps = len(res.episodes)
    kf = sum(e.keyframes for e in res.episodes)
    wall = sum(e.wall_s for e in res.episodes)
    print(f"{name:<28} {eps:>4} episodes {kf:>4} keyframes  success {100 * res.overall().mean:5.1f}%  "
          f"{60 * eps / max(wall, 1e-9):8.1f} episodes/min  {1000 * wall / max(kf, 1):8.1f} ms/keyframe {extra}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smoke", choices=("smoke", "tiny"))
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--task", default="DNAct-SlideBlock-v0")
    args = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))

    cfg = make_config(args.preset, **{"eval.episodes_per_task": args.episodes, "eval.seeds": (0,)})
    print(f"preset {args.preset}, task {args.task}, {args.episodes} episodes, budget {cfg.env.max_keyframes} keyframes, "
          f"{torch.get_num_threads()} torch threads")

    toy = evaluate_policy(_Zero(), cfg.replace(**{"eval.episodes_per_task": 50}), ["toy"], env_factory=lambda t: _CountingEnv(),
                          num_variations={"toy": 1})
    _line("collector path (no sim)", toy)

    factory = make_env_factory(cfg)
    t0 = time.perf_counter()
    env = factory(args.task)
    env.reset()
    env.close()
    print(f"{'suite env start-up':<28} {time.perf_counter() - t0:.1f} s (first env: renderer + language encoder)")

    _line("suite env, oracle", evaluate_policy(OraclePolicy(), cfg, [args.task], env_factory=factory))
    _line("suite env, random keyframes", evaluate_policy(RandomKeyframePolicy(cfg.env.bounds), cfg, [args.task],
                                                         env_factory=factory), "(planner failures end episodes)")

    from dnact_rl.agent import make_actor

    lfs = cfg.replace(**{"variant.use_pretrained_encoder": False})
    torch.manual_seed(0)
    actor = make_actor(lfs)
    params = sum(p.numel() for p in actor.parameters())
    _line("suite env, DNAct actor (LfS)", evaluate_policy(actor, lfs, [args.task], env_factory=factory),
          f"(untrained, {params / 1e6:.2f}M parameters)")


if __name__ == "__main__":
    main()
