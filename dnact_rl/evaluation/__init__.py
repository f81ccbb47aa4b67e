"""Evaluation: one protocol, one code path, for every method and every entry point.

:func:`run` is the entry point: the pipeline's evaluate stage, ``dnact evaluate`` and
``dnact compare`` all call it, so the generalization set, the seeds, the checkpoint selection
and the reports are decided once. The package, by concern:

* :mod:`~dnact_rl.evaluation.stats` — success statistics (Wilson and Student-t intervals);
* :mod:`~dnact_rl.evaluation.results` — episode specs and outcomes, :class:`EvalResult`, JSON;
* :mod:`~dnact_rl.evaluation.protocol` — tasks, generalization variants of the trained tasks,
  seeds and their separation, the episode schedule, the keyframe budget, training seeds;
* :mod:`~dnact_rl.evaluation.policies` — oracle and random reference policies, per-episode seeding,
  loading a checkpoint as an actor;
* :mod:`~dnact_rl.evaluation.rollout` — the env factory and the TorchRL ``Collector`` rollouts
  (:func:`evaluate_policy`: one policy on one split);
* :mod:`~dnact_rl.evaluation.selection` — the best checkpoint, chosen on validation episodes;
* :mod:`~dnact_rl.evaluation.report` — tables, :func:`write_report` and every plot;
* :mod:`~dnact_rl.evaluation.runner` — :func:`run`, its work units and :class:`Evaluation`.

Protocol (paper: 25 episodes per task × 3 seeds, final and best checkpoints reported
separately): see :mod:`~dnact_rl.evaluation.protocol` for seeds and episodes and
:mod:`~dnact_rl.evaluation.stats` for the statistics. Tables show ``mean ± std`` over seeds and
the 95% Wilson interval over all episodes.
"""
from __future__ import annotations

from dnact_rl.evaluation.policies import REFERENCE_POLICIES, OraclePolicy, RandomKeyframePolicy, SeededPolicy, load_actor
from dnact_rl.evaluation.protocol import (
    SPLITS,
    assign_seeds,
    check_seed_separation,
    default_tasks,
    episode_schedule,
    generalization_tasks,
    keyframe_budget,
    seed_config,
    train_seeds,
)
from dnact_rl.evaluation.report import format_results_markdown, success_bar_chart, write_report, write_results
from dnact_rl.evaluation.results import EpisodeOutcome, EpisodeSpec, EvalResult, EvaluationError
from dnact_rl.evaluation.rollout import evaluate_policy, make_env_factory, run_episodes
from dnact_rl.evaluation.runner import Evaluation, PolicyRun, eval_unit, eval_workers, run
from dnact_rl.evaluation.selection import best_checkpoint, checkpoint_step
from dnact_rl.evaluation.stats import SuccessStats, success_stats, t_interval, wilson_interval

__all__ = [
    "REFERENCE_POLICIES", "SPLITS", "EpisodeOutcome", "EpisodeSpec", "EvalResult", "Evaluation", "EvaluationError",
    "OraclePolicy", "PolicyRun", "RandomKeyframePolicy", "SeededPolicy", "SuccessStats", "assign_seeds",
    "best_checkpoint", "check_seed_separation", "checkpoint_step", "default_tasks", "episode_schedule", "eval_unit",
    "eval_workers", "evaluate_policy", "format_results_markdown", "generalization_tasks", "keyframe_budget",
    "load_actor", "make_env_factory", "run", "run_episodes", "seed_config", "success_bar_chart", "success_stats",
    "t_interval", "train_seeds", "wilson_interval", "write_report", "write_results",
]
