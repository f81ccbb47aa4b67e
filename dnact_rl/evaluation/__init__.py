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
* :mod:`~dnact_rl.evaluation.report` — tables, :func:`write_report` and the evaluation's pictures;
* :mod:`~dnact_rl.evaluation.runner` — :func:`run`, its work units and :class:`Evaluation`.

Protocol (paper: 25 episodes per task × 3 seeds, final and best checkpoints reported
separately): see :mod:`~dnact_rl.evaluation.protocol` for seeds and episodes and
:mod:`~dnact_rl.evaluation.stats` for the statistics. Tables show ``mean ± std`` over seeds and
the 95% Wilson interval over all episodes.
"""
from __future__ import annotations

import importlib
from typing import Any

#: Every public name, by the module that defines it; loaded on first use, so that importing one
#: module of the package (``evaluation.report`` from ``compare``) does not load the others.
_EXPORTS = {
    **dict.fromkeys(["OraclePolicy", "REFERENCE_POLICIES", "RandomKeyframePolicy", "SeededPolicy", "load_actor"], "policies"),
    **dict.fromkeys(["SPLITS", "assign_seeds", "check_seed_separation", "default_tasks", "episode_chunks", "episode_schedule", "generalization_tasks", "keyframe_budget", "seed_config", "train_seeds"], "protocol"),
    **dict.fromkeys(["HEADLINE", "format_results_markdown", "headline_line", "headline_metrics", "log_evaluation_headline",
                     "success_bar_chart", "write_report", "write_results"], "report"),
    **dict.fromkeys(["EpisodeOutcome", "EpisodeSpec", "EvalResult", "EvaluationError"], "results"),
    **dict.fromkeys(["evaluate_policy", "make_env_factory", "run_episodes"], "rollout"),
    **dict.fromkeys(["Evaluation", "PolicyRun", "eval_unit", "eval_workers", "run"], "runner"),
    **dict.fromkeys(["best_checkpoint", "checkpoint_step"], "selection"),
    **dict.fromkeys(["SuccessStats", "success_stats", "t_interval", "wilson_interval"], "stats"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
