"""Offline diagnostic of a trained policy on stored keyframes — no rollouts, seconds per checkpoint.

For every keyframe sample of a demo store the policy predicts the next keyframe action from the
stored observation (the actor of :func:`dnact_rl.agent.make_actor`, as in a rollout: it samples
its own points and recomputes v_s through the frozen encoder). Per task and keyframe index:

* **translation error** ``‖â_trans − a_trans‖`` in cm (mean and median);
* **selection** — the prediction lands at the object / target the instruction names. The
  *candidates* of a sample are the translations the task's scripted expert would command at
  that keyframe, in the same scene, for each of the task's variations
  (:func:`dnact_rl.data.collect.expert_candidates`, cached in the episode as
  ``extra.candidate_trans`` at collection, else recomputed through the simulator from the
  stored sim states); the sample's own variation's candidate is its stored target. The rule
  (:func:`selection_hits`): a prediction selects candidate ``v`` when it lies within
  :data:`SELECTION_RADIUS` (3 cm) of it **and** strictly nearer to it than to every other
  candidate. Candidates closer than the radius to ``v`` are not competitors (at this
  resolution they are the same place, e.g. keyframes that coincide for all variations); a
  sample without other candidates (envs outside the suite) thus counts as selected when within
  3 cm. ``wrong_target`` is the fraction that selects another variation's candidate;
* **rotation** — bins of the predicted quaternion vs the target bins: all three axes exact, all
  within ±1 bin (circular distance, 72 bins wrap), and the yaw axis (extrinsic z) alone;
* **gripper open / collision** accuracy;
* **instruction swap** (:data:`SWAP_PREFIX`) — the same observations with the instruction of
  another variation of the same task (variation ``(v + 1) mod V``, its instruction-derived keys
  taken from a sample of that variation, :func:`language_keys`): ``swap_selection`` is how often
  the prediction moves to the swapped variation's candidate, ``swap_stayed`` how often it stays
  at the original one. Language selects when ``swap_selection`` ≈ ``selection``.

Splits: ``fit`` (training keyframes) and ``heldout`` (demos from their own seed range,
``demos.holdout_*``). :func:`diagnose_checkpoint` returns the summary rows; :func:`format_table`,
:func:`write_csv`, :func:`plot_diagnosis` and :func:`log_diagnosis` (MLflow metrics
``diag/<split>/<metric>/<task>/k<k>`` and the PNG) present them.

The package, by concern:

* :mod:`~dnact_rl.diagnose.metrics` — the selection rule and the per-sample scores (pure tensor
  maths), the summary rows;
* :mod:`~dnact_rl.diagnose.data` — which episodes, the keyframe samples with their candidates,
  the instruction swap;
* :mod:`~dnact_rl.diagnose.report` — the table, CSV, PNG and MLflow metrics of the summary rows;
* :mod:`~dnact_rl.diagnose.runner` — the policy's predictions and :func:`diagnose_checkpoint`.
"""
from __future__ import annotations

from dnact_rl.diagnose.data import (
    DiagnoseError,
    DiagnosticSet,
    diagnostic_set,
    language_keys,
    select_episodes,
    simulate_candidates,
    swap_variations,
)
from dnact_rl.diagnose.metrics import (
    CANDIDATE_TRANS,
    METRICS,
    SELECTION_RADIUS,
    SWAP_PREFIX,
    bin_distance,
    keyframe_metrics,
    selection_hits,
    summarise,
    swap_metrics,
)
from dnact_rl.diagnose.report import format_table, log_diagnosis, metric_dict, plot_diagnosis, read_csv, write_csv
from dnact_rl.diagnose.runner import DiagnoseResult, diagnose_checkpoint, predict_actions

__all__ = [
    "CANDIDATE_TRANS",
    "DiagnoseError",
    "DiagnoseResult",
    "DiagnosticSet",
    "METRICS",
    "SELECTION_RADIUS",
    "SWAP_PREFIX",
    "bin_distance",
    "diagnose_checkpoint",
    "diagnostic_set",
    "format_table",
    "keyframe_metrics",
    "language_keys",
    "log_diagnosis",
    "metric_dict",
    "plot_diagnosis",
    "predict_actions",
    "read_csv",
    "select_episodes",
    "selection_hits",
    "simulate_candidates",
    "summarise",
    "swap_metrics",
    "swap_variations",
    "write_csv",
]
