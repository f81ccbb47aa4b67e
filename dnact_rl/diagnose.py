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
"""
from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from dnact_rl import keys as K
from dnact_rl.errors import DNActError

log = logging.getLogger(__name__)

__all__ = [
    "CANDIDATE_TRANS",
    "DiagnoseError",
    "DiagnosticSet",
    "SELECTION_RADIUS",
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
    "simulate_candidates",
    "selection_hits",
    "summarise",
    "swap_variations",
    "write_csv",
]

#: metres: a prediction this close to a candidate (and nearer to it than to the others) selects it.
SELECTION_RADIUS = 0.03
#: (V, 3) float32 per keyframe sample: the expert's translation for each variation (NaN = none).
CANDIDATE_TRANS = "candidate_trans"
#: prefix of the instruction-swap metrics
SWAP_PREFIX = "swap_"
#: summary columns with their meaning (CSV header order after split, task, keyframe, n)
METRICS: dict[str, str] = {
    "trans_err_cm": "mean translation error (cm)",
    "trans_err_median_cm": "median translation error (cm)",
    "selection": "lands at the instructed target (≤ 3 cm and nearest)",
    "wrong_target": "lands at another variation's target",
    "rot_exact": "all 3 rotation bins exact",
    "rot_within1": "all 3 rotation bins within ±1",
    "yaw_exact": "yaw bin exact",
    "yaw_within1": "yaw bin within ±1",
    "open_acc": "gripper open/close correct",
    "collision_acc": "collision flag correct",
    "swap_selection": "swapped instruction: lands at the swapped target",
    "swap_stayed": "swapped instruction: stays at the original target",
}
_COLUMNS = ("split", "task", "keyframe", "n", "swap_n", *METRICS)


class DiagnoseError(DNActError, ValueError):
    """Bad input to the diagnostic (unknown task, empty store, ...); the message names the value."""


# ----------------------------------------------------------------------------- metrics (pure)
def selection_hits(pred: torch.Tensor, candidates: torch.Tensor, index: torch.Tensor,
                   radius: float = SELECTION_RADIUS) -> torch.Tensor:
    """Whether each prediction selects candidate ``index`` (the rule in the module docstring).

    Args:
        pred: ``(..., 3)`` predicted translations.
        candidates: ``(..., V, 3)`` candidate translations, NaN where a variation has none.
        index: ``(...,)`` int64 candidate to test; a negative index or a NaN candidate gives False.
        radius: metres.

    Returns:
        ``(...,)`` bool.
    """
    if pred.shape[-1] != 3 or candidates.shape[-1] != 3 or candidates.shape[:-2] != pred.shape[:-1]:
        raise ValueError(f"expected pred (..., 3) and candidates (..., V, 3) with the same leading shape, got "
                         f"{tuple(pred.shape)} and {tuple(candidates.shape)}")
    if index.shape != pred.shape[:-1]:
        raise ValueError(f"expected index of shape {tuple(pred.shape[:-1])}, got {tuple(index.shape)}")
    V = candidates.shape[-2]
    valid_index = (index >= 0) & (index < V)
    idx = index.clamp(0, V - 1).to(torch.int64)
    own = torch.take_along_dim(candidates, idx[..., None, None].expand(*idx.shape, 1, 3), dim=-2).squeeze(-2)  # (..., 3)
    d_own = (pred - own).norm(dim=-1)  # NaN when the candidate is missing
    d_all = (pred.unsqueeze(-2) - candidates).norm(dim=-1)  # (..., V)
    sep = (candidates - own.unsqueeze(-2)).norm(dim=-1)  # (..., V) distance of each candidate from the tested one
    others = torch.isfinite(d_all) & (sep > radius)
    others &= torch.arange(V, device=pred.device) != idx.unsqueeze(-1)
    nearer = torch.where(others, d_all > d_own.unsqueeze(-1), torch.ones_like(others)).all(dim=-1)
    return valid_index & torch.isfinite(d_own) & (d_own <= radius) & nearer


def bin_distance(a: torch.Tensor, b: torch.Tensor, num_bins: int) -> torch.Tensor:
    """Circular distance between integer bins ``a, b (...)`` on a ring of ``num_bins`` → ``(...)`` int64."""
    d = torch.remainder(a.to(torch.int64) - b.to(torch.int64), num_bins)
    return torch.minimum(d, num_bins - d)


def keyframe_metrics(pred: torch.Tensor, data: TensorDict, num_bins: int, radius: float = SELECTION_RADIUS) -> dict[str, torch.Tensor]:
    """Per-sample scores of predicted keyframe actions.

    Args:
        pred: ``(N, 9)`` predicted actions (x, y, z, qw, qx, qy, qz, open, ignore_collisions).
        data: TensorDict[N] with ``TARGET_TRANS, TARGET_ROT, TARGET_OPEN, TARGET_COLLISION, VARIATION``
            and :data:`CANDIDATE_TRANS` ``(N, V, 3)`` (the own variation's row is the target).
        num_bins: rotation bins per axis (``policy.rotation_bins``).

    Returns:
        ``{name: (N,) float}``: ``trans_err_cm`` and the 0/1 scores of :data:`METRICS`.
    """
    from dnact_rl.data.rotation import quaternion_to_bins

    if pred.ndim != 2 or pred.shape[-1] != 9 or pred.shape[0] != data.shape[0]:
        raise ValueError(f"expected predicted actions of shape ({data.shape[0]}, 9), got {tuple(pred.shape)}")
    pred = pred.float()
    target = data[K.TARGET_TRANS].float()
    cand = data[CANDIDATE_TRANS].float()
    variation = data[K.VARIATION].to(torch.int64)
    selected = selection_hits(pred[:, :3], cand, variation, radius)
    V = cand.shape[-2]
    wrong = torch.zeros_like(selected)
    for v in range(V):
        wrong |= (variation != v) & selection_hits(pred[:, :3], cand, torch.full_like(variation, v), radius)
    bins = quaternion_to_bins(pred[:, 3:7].double(), num_bins)
    dist = bin_distance(bins, data[K.TARGET_ROT].reshape(-1, 3), num_bins)  # (N, 3)
    return {
        "trans_err_cm": 100.0 * (pred[:, :3] - target).norm(dim=-1),
        "selection": selected.float(),
        "wrong_target": wrong.float(),
        "rot_exact": (dist == 0).all(-1).float(),
        "rot_within1": (dist <= 1).all(-1).float(),
        "yaw_exact": (dist[:, 2] == 0).float(),
        "yaw_within1": (dist[:, 2] <= 1).float(),
        "open_acc": ((pred[:, 7] > 0.5).long() == data[K.TARGET_OPEN].reshape(-1).long()).float(),
        "collision_acc": ((pred[:, 8] > 0.5).long() == data[K.TARGET_COLLISION].reshape(-1).long()).float(),
    }


def swap_metrics(pred: torch.Tensor, data: TensorDict, swapped: torch.Tensor, radius: float = SELECTION_RADIUS) -> dict[str, torch.Tensor]:
    """Scores of predictions made with another variation's instruction.

    Args:
        pred: ``(N, 9)`` actions predicted with the instruction of variation ``swapped``.
        data: as for :func:`keyframe_metrics`.
        swapped: ``(N,)`` int64 the variation whose instruction was used (-1: not swapped, NaN scores).

    Returns:
        ``{"swap_selection", "swap_stayed"}``: ``(N,)`` float 0/1, NaN where ``swapped < 0``.
    """
    cand = data[CANDIDATE_TRANS].float()
    p = pred[:, :3].float()
    moved = selection_hits(p, cand, swapped, radius).float()
    stayed = selection_hits(p, cand, data[K.VARIATION].to(torch.int64), radius).float()
    none = swapped < 0
    nan = torch.full_like(moved, float("nan"))
    return {"swap_selection": torch.where(none, nan, moved), "swap_stayed": torch.where(none, nan, stayed)}


def summarise(split: str, tasks: Sequence[str], keyframe: torch.Tensor, scores: Mapping[str, torch.Tensor]) -> list[dict[str, Any]]:
    """Summary rows per (task, keyframe index), per task over all keyframes (``keyframe = "all"``),
    and over everything (``task = "all"``).

    Args:
        tasks: ``N`` env ids, one per sample.
        keyframe: ``(N,)`` keyframe index of each sample.
        scores: ``{name: (N,) float}`` (:func:`keyframe_metrics` and :func:`swap_metrics`; NaN = not scored).
    """
    n = len(tasks)
    kf = keyframe.reshape(-1).tolist()
    if len(kf) != n or any(v.shape[0] != n for v in scores.values()):
        raise ValueError(f"summarise: {n} task names, {len(kf)} keyframe indices and scores of lengths "
                         f"{ {k: v.shape[0] for k, v in scores.items()} } must agree")
    groups: dict[tuple[str, str], list[int]] = {}
    for i, (t, k) in enumerate(zip(tasks, kf)):
        for key in ((t, str(k)), (t, "all"), ("all", "all")):
            groups.setdefault(key, []).append(i)

    def order(key: tuple[str, str]) -> tuple:
        t, k = key
        return (t == "all", t, k == "all", int(k) if k != "all" else 0)

    rows = []
    for (t, k) in sorted(groups, key=order):
        idx = torch.tensor(groups[(t, k)])
        row: dict[str, Any] = {"split": split, "task": t, "keyframe": k, "n": len(idx)}
        for name in METRICS:
            if name == "trans_err_median_cm":
                v = scores["trans_err_cm"][idx]
                row[name] = float(v.median()) if len(v) else float("nan")
                continue
            if name not in scores:
                row[name] = float("nan")
                continue
            v = scores[name][idx]
            v = v[torch.isfinite(v)]
            row[name] = float(v.mean()) if len(v) else float("nan")
        swap = scores.get("swap_selection")
        row["swap_n"] = int(torch.isfinite(swap[idx]).sum()) if swap is not None else 0
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- presentation
def _short(task: str) -> str:
    from dnact_rl.evaluation.report import short_task_name

    return short_task_name(task)


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A plain-text table of the summary rows (percentages for the accuracies)."""
    heads = ["split", "task", "k", "n", "err cm", "med cm", "select", "wrong", "rot", "rot±1", "yaw", "yaw±1",
             "open", "coll", "swap→", "swap="]
    names = ["trans_err_cm", "trans_err_median_cm", "selection", "wrong_target", "rot_exact", "rot_within1", "yaw_exact",
             "yaw_within1", "open_acc", "collision_acc", "swap_selection", "swap_stayed"]

    def fmt(name: str, v: float) -> str:
        if not isinstance(v, float) or math.isnan(v):
            return "–"
        return f"{v:.1f}" if name.endswith("_cm") else f"{100 * v:.0f}%"

    body = [[r["split"], _short(r["task"]), str(r["keyframe"]), str(r["n"])] + [fmt(n, r[n]) for n in names] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(heads)]
    line = lambda cells: "  ".join(c.rjust(w) if i >= 2 else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    out = [line(heads), line(["-" * w for w in widths])]
    prev = None
    for b, r in zip(body, rows):
        if prev is not None and (r["split"], r["task"]) != prev:
            out.append("")
        prev = (r["split"], r["task"])
        out.append(line(b))
    legend = ("select: within 3 cm of the instructed target and nearer to it than to other variations' targets; "
              "swap→ / swap=: with another variation's instruction, lands at its target / stays")
    return "\n".join(out) + "\n" + legend


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """The summary rows as CSV (columns :data:`_COLUMNS`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in _COLUMNS})
    return path


def read_csv(path: str | Path) -> list[dict[str, Any]]:
    """Summary rows back from :func:`write_csv` (numbers as floats / ints)."""
    rows = []
    with Path(path).open(newline="") as f:
        for r in csv.DictReader(f):
            row: dict[str, Any] = {"split": r["split"], "task": r["task"], "keyframe": r["keyframe"],
                                   "n": int(r["n"]), "swap_n": int(r["swap_n"] or 0)}
            row.update({name: float(r[name]) if r.get(name) not in (None, "") else float("nan") for name in METRICS})
            rows.append(row)
    return rows


def plot_diagnosis(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Bars per task × keyframe, one colour per split: selection accuracy (top), instruction-swap
    selection (middle) and mean translation error (bottom)."""
    from dnact_rl.evaluation.report import pyplot, save_figure

    plt = pyplot()
    cells = [r for r in rows if r["task"] != "all" and r["keyframe"] != "all"]
    labels = list(dict.fromkeys(f"{_short(r['task'])}\nk{r['keyframe']}" for r in cells))
    splits = list(dict.fromkeys(r["split"] for r in cells))
    x = np.arange(len(labels))
    width = 0.8 / max(len(splits), 1)
    fig, axes = plt.subplots(3, 1, figsize=(max(6.0, 0.7 * len(labels) + 2), 8), sharex=True)
    panels = (("selection", "selection", 100.0), ("swap_selection", "swap → other target", 100.0), ("trans_err_cm", "error (cm)", 1.0))
    for ax, (name, ylabel, scale) in zip(axes, panels):
        for s_i, split in enumerate(splits):
            vals = {f"{_short(r['task'])}\nk{r['keyframe']}": r[name] for r in cells if r["split"] == split}
            y = [scale * vals.get(lab, float("nan")) for lab in labels]
            ax.bar(x + (s_i - (len(splits) - 1) / 2) * width, np.nan_to_num(y), width, label=split)
        ax.set_ylabel(ylabel)
        if scale == 100.0:
            ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    axes[-1].axhline(100 * SELECTION_RADIUS, color="k", lw=0.8, ls="--")
    axes[0].legend(fontsize=8)
    axes[-1].set_xticks(x)
    axes[-1].set_xticklabels(labels, fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path, dpi=100)


def metric_dict(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """``{"diag/<split>/<metric>/<task>/k<k>": value}`` (``all`` for the task / keyframe aggregates); NaN left out."""
    out = {}
    for r in rows:
        k = "all" if r["keyframe"] == "all" else f"k{r['keyframe']}"
        for name in METRICS:
            v = r.get(name)
            if isinstance(v, float) and math.isfinite(v):
                out[f"diag/{r['split']}/{name}/{_short(r['task'])}/{k}"] = v
    return out


def log_diagnosis(logger: Any, rows: Sequence[Mapping[str, Any]], files: Sequence[str | Path] = (), step: int | None = None) -> None:
    """Log :func:`metric_dict` and the files (CSV, PNG) as artifacts under ``diagnose/`` to a
    :class:`dnact_rl.tracking.MetricLogger` (e.g. the train stage's MLflow run)."""
    logger.log_metrics(metric_dict(rows), step=step)
    for f in files:
        logger.log_artifact(f, "diagnose")


# ----------------------------------------------------------------------------- data
@dataclass
class DiagnosticSet:
    """Keyframe samples of one split with their candidates.

    ``data``: TensorDict[N] of :func:`dnact_rl.data.replay.build_keyframe_dataset` plus
    :data:`CANDIDATE_TRANS` ``(N, V_max, 3)``; ``tasks``: the env id of each sample;
    ``simulated``: episodes whose candidates were recomputed through the simulator.
    """

    data: TensorDict
    tasks: list[str]
    simulated: list[str] = field(default_factory=list)


def _store_envs(store: Any) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for eid in store.episode_ids():
        out.setdefault(eid.split("/")[0], []).append(eid)
    return out


def select_episodes(store_dir: str | Path, cfg: Any, tasks: Sequence[str] | None = None,
                    max_episodes: int | None = None) -> list[str]:
    """The episodes of a demo store the diagnostic reads, checked readable (sorted ids).

    ``tasks`` default to ``cfg.demos.tasks`` found in the store, else every env in it; a task the
    store lacks is a :class:`DiagnoseError`, a corrupt episode the store's ``DemoStoreError``.
    ``max_episodes``: at most this many per task, the first by seed (None = all).
    """
    from storage.demo_store import DemoStore, DemoStoreError

    store_dir = Path(store_dir)
    if not store_dir.is_dir():
        raise DiagnoseError(f"demo store folder {store_dir} does not exist")
    store = DemoStore(store_dir)
    by_env = _store_envs(store)
    if not by_env:
        raise DiagnoseError(f"the demo store {store_dir} has no episodes")
    if tasks:
        missing = [t for t in tasks if t not in by_env]
        if missing:
            raise DiagnoseError(f"task(s) {missing} have no episodes in the demo store {store_dir} (it has {sorted(by_env)})")
        wanted = list(tasks)
    else:
        wanted = [t for t in cfg.demos.tasks if t in by_env] or sorted(by_env)
    if max_episodes is not None and max_episodes < 1:
        raise DiagnoseError(f"max_episodes must be >= 1 (or None for all), got {max_episodes}")
    ids = sorted(e for t in wanted for e in (by_env[t] if max_episodes is None else by_env[t][:max_episodes]))
    bad = store.verify(ids)
    if bad:
        raise DemoStoreError(next(iter(bad.values())) + (f" (and {len(bad) - 1} more corrupt episode(s))" if len(bad) > 1 else ""))
    return ids


def diagnostic_set(store_dir: str | Path, cfg: Any, language_encoder: Callable[[list[str]], torch.Tensor],
                   tasks: Sequence[str] | None = None, max_episodes: int | None = None, simulate: bool = True,
                   episode_ids: Sequence[str] | None = None) -> DiagnosticSet:
    """The keyframe samples of a demo store with their candidate targets.

    Args:
        store_dir: a demo store folder.
        cfg: the checkpoint's ``DNActConfig`` (points, bounds, bins, ``env`` for the simulator).
        tasks, max_episodes: which episodes (:func:`select_episodes`), unless ``episode_ids`` names them.
        simulate: recompute missing candidates through the simulator (suite tasks only); without
            it (or outside the suite) a sample's only candidate is its own target.
    """
    from dnact_rl.data.collect import CANDIDATES_EXTRA
    from dnact_rl.data.replay import build_keyframe_dataset
    from storage.demo_store import DemoStore

    store_dir = Path(store_dir)
    ids = sorted(episode_ids) if episode_ids is not None else select_episodes(store_dir, cfg, tasks, max_episodes)
    store = DemoStore(store_dir)
    data = build_keyframe_dataset(store_dir, cfg, language_encoder, episode_ids=ids, include_images=True)

    per_episode: list[np.ndarray] = []
    need_sim: dict[str, list[int]] = {}
    metas: list[dict[str, Any]] = []
    raws: list[dict[str, torch.Tensor]] = []
    for i, eid in enumerate(ids):
        header, tensors = store.load_raw(eid, verify=False)  # verified by build_keyframe_dataset
        metas.append(header["meta"])
        raws.append(tensors)
        c = tensors.get(f"extra.{CANDIDATES_EXTRA}")
        per_episode.append(c.numpy().astype(np.float32) if c is not None else None)
        if c is None:
            need_sim.setdefault(eid.split("/")[0], []).append(i)
    simulated = []
    for env_id, idx in need_sim.items():
        got = simulate_candidates(env_id, [metas[i] for i in idx], [raws[i] for i in idx], cfg) if simulate else None
        for n, i in enumerate(idx):
            if got is not None:
                per_episode[i] = got[n]
                simulated.append(ids[i])
            else:
                K_i = int(raws[i][f"keyframes.{K.ACTION}"].shape[0])
                per_episode[i] = np.full((K_i, int(metas[i]["variation"]) + 1, 3), np.nan, np.float32)
    V = max(c.shape[1] for c in per_episode)
    cand = np.full((data.shape[0], V, 3), np.nan, np.float32)
    row = 0
    for c in per_episode:
        cand[row: row + c.shape[0], : c.shape[1]] = c
        row += c.shape[0]
    if row != data.shape[0]:
        raise DiagnoseError(f"candidates cover {row} keyframe samples, the dataset has {data.shape[0]} (store {store_dir} changed?)")
    cand_t = torch.from_numpy(cand)
    own = data[K.VARIATION].to(torch.int64)
    if int(own.max()) >= V:
        cand_t = torch.cat([cand_t, torch.full((cand_t.shape[0], int(own.max()) + 1 - V, 3), float("nan"))], dim=1)
    cand_t[torch.arange(cand_t.shape[0]), own] = data[K.TARGET_TRANS].float()  # the own candidate is the stored target
    data.set(CANDIDATE_TRANS, cand_t)
    env_of = [eid.split("/")[0] for eid, c in zip(ids, per_episode) for _ in range(c.shape[0])]
    return DiagnosticSet(data, env_of, simulated)


def simulate_candidates(env_id: str, metas: list[dict[str, Any]], raws: list[dict[str, torch.Tensor]], cfg: Any) -> list[np.ndarray] | None:
    """:func:`expert_candidates` of stored episodes of a suite task, replayed from their sim states (None outside the suite)."""
    import envs
    from dnact_rl.data.collect import expert_candidates

    try:
        spec = envs.task_spec(env_id)
    except KeyError:
        return None
    from envs.simulator import KeyframeSimulator

    sim = KeyframeSimulator(env_id, cfg.env, render=False)
    try:
        out = []
        for meta, t in zip(metas, raws):
            sim.reset(seed=int(meta["seed"]), variation=int(meta["variation"]))
            frames = t["keyframes.frame"].numpy().astype(np.int64)
            out.append(expert_candidates(sim, t["steps.state"].numpy()[frames], spec.num_variations))
        return out
    finally:
        sim.close()


def language_keys(data: TensorDict) -> list[str]:
    """Instruction-derived keys of a dataset: every :mod:`dnact_rl.keys` constant named ``LANG_*`` that it holds."""
    names = [v for n, v in vars(K).items() if n.startswith("LANG") and isinstance(v, str)]
    return [k for k in names if k in data.keys()]


def swap_variations(data: TensorDict, tasks: Sequence[str], donors: TensorDict | None = None,
                    donor_tasks: Sequence[str] | None = None) -> tuple[torch.Tensor, TensorDict]:
    """The instruction swap: variation ``(v + 1) mod V`` of each sample, and its instruction-derived keys.

    ``V`` counts the variations with a candidate (:data:`CANDIDATE_TRANS`); the keys come from a
    sample of the same task with that variation, in ``data`` or else in ``donors``. Returns
    ``(swapped (N,) int64, -1 where no swap; TensorDict[N] of the language keys to use)``.
    """
    lk = language_keys(data)
    if not lk:
        raise DiagnoseError(f"the dataset has no instruction keys (LANG_*); it has {sorted(data.keys())}")
    pools = [(data, list(tasks))] + ([(donors, list(donor_tasks or []))] if donors is not None else [])
    table: dict[tuple[str, int], TensorDict] = {}
    for pool, names in pools:
        var = pool[K.VARIATION].reshape(-1).tolist()
        for i, (t, v) in enumerate(zip(names, var)):
            table.setdefault((t, int(v)), pool[i].select(*lk))
    n = data.shape[0]
    cand = data[CANDIDATE_TRANS]
    has = torch.isfinite(cand).all(-1)  # (N, V)
    swapped = torch.full((n,), -1, dtype=torch.int64)
    lang = data.select(*lk).clone()
    var = data[K.VARIATION].reshape(-1).tolist()
    for i in range(n):
        avail = [v for v in range(cand.shape[1]) if bool(has[i, v])]
        if len(avail) < 2 or var[i] not in avail:
            continue
        j = avail[(avail.index(var[i]) + 1) % len(avail)]
        donor = table.get((tasks[i], j))
        if donor is None:
            continue
        swapped[i] = j
        lang[i] = donor
    return swapped, lang


# ----------------------------------------------------------------------------- predictions
def predict_actions(model: torch.nn.Module, encoder: torch.nn.Module | None, cfg: Any, data: TensorDict,
                    batch_size: int = 16, seed: int = 0) -> torch.Tensor:
    """The trained policy's keyframe actions for stored observations, as in a rollout.

    Builds :func:`dnact_rl.agent.make_actor` (seeded point sampler, so two calls on the same
    observations see the same points) and feeds it every key of ``data`` (``POINT_MAP,
    POINT_MASK, RGB, PROPRIO, LANG_EMB`` and whatever else the model reads).

    Returns:
        ``(N, 9)`` float32 actions (x, y, z, qw, qx, qy, qz, open, ignore_collisions).
    """
    from dnact_rl.agent import make_actor

    actor = make_actor(cfg, encoder=encoder, model=model, seed=seed)
    actor.eval()
    out = []
    with torch.no_grad():
        for s in range(0, data.shape[0], batch_size):
            out.append(actor(data[s: s + batch_size].clone(False))[K.ACTION].float().cpu())
    return torch.cat(out) if out else torch.zeros(0, 9)


# ----------------------------------------------------------------------------- the whole diagnostic
@dataclass
class DiagnoseResult:
    """``rows`` (:func:`summarise` of every split), ``files`` written (``csv``, ``png``), samples per split,
    episodes whose candidates came from the simulator."""

    rows: list[dict[str, Any]]
    files: dict[str, Path] = field(default_factory=dict)
    samples: dict[str, int] = field(default_factory=dict)
    simulated: list[str] = field(default_factory=list)


def diagnose_checkpoint(checkpoint: str | Path, splits: Mapping[str, str | Path], language_encoder: Callable | None = None,
                        tasks: Sequence[str] | None = None, max_episodes: int | None = 10, out_dir: str | Path | None = None,
                        logger: Any = None, simulate: bool = True, batch_size: int = 16) -> DiagnoseResult:
    """Score a policy checkpoint on the keyframes of each split's demo store.

    Args:
        checkpoint: a policy checkpoint folder (:func:`dnact_rl.train.load_model`).
        splits: ``{split name: demo store folder}``, e.g. ``{"fit": train store, "heldout": held-out store}``.
        language_encoder: ``Callable[[list[str]], Tensor (B, L)]`` (default: the checkpoint config's).
        tasks: env ids (default: the checkpoint's ``demos.tasks`` present in each store).
        max_episodes: episodes per task and split (None = all).
        out_dir: write ``diagnosis.csv`` and ``diagnosis.png`` there.
        logger: a :class:`dnact_rl.tracking.MetricLogger` to log the metrics and files to.
    """
    from dnact_rl.train import load_model

    if not splits:
        raise DiagnoseError("diagnose_checkpoint needs at least one split (name → demo store)")
    model, encoder, cfg = load_model(checkpoint)
    ids = {name: select_episodes(path, cfg, tasks, max_episodes) for name, path in splits.items()}  # bad input fails fast
    if language_encoder is None:
        from dnact_rl.features.language import make_language_encoder

        language_encoder = make_language_encoder(cfg.features)
    sets = {name: diagnostic_set(path, cfg, language_encoder, simulate=simulate, episode_ids=ids[name])
            for name, path in splits.items()}
    rows: list[dict[str, Any]] = []
    result = DiagnoseResult(rows)
    bins = int(cfg.policy.rotation_bins)
    for name, ds in sets.items():
        others = [o for o in sets.values() if o is not ds]
        donors = torch.cat([o.data.select(*language_keys(o.data), K.VARIATION) for o in others]) if others else None
        donor_tasks = [t for o in others for t in o.tasks]
        pred = predict_actions(model, encoder, cfg, ds.data, batch_size=batch_size)
        scores = keyframe_metrics(pred, ds.data, bins)
        swapped, lang = swap_variations(ds.data, ds.tasks, donors, donor_tasks)
        rows_swap = ds.data.clone(False)
        for k in lang.keys():
            rows_swap.set(k, lang[k])
        pred_swap = predict_actions(model, encoder, cfg, rows_swap, batch_size=batch_size)
        scores |= swap_metrics(pred_swap, ds.data, swapped)
        rows += summarise(name, ds.tasks, ds.data[K.KEYFRAME_INDEX], scores)
        result.samples[name] = int(ds.data.shape[0])
        result.simulated += ds.simulated
    if out_dir is not None:
        out = Path(out_dir)
        result.files["csv"] = write_csv(rows, out / "diagnosis.csv")
        result.files["png"] = plot_diagnosis(rows, out / "diagnosis.png", title=f"{Path(checkpoint).name}: offline diagnostic")
    if logger is not None:
        log_diagnosis(logger, rows, list(result.files.values()))
    return result
