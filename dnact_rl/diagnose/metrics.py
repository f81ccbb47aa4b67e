"""The diagnostic's scores, pure tensor maths: the selection rule (:func:`selection_hits`, see
:mod:`dnact_rl.diagnose`), per-sample keyframe and instruction-swap scores, the summary rows."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from tensordict import TensorDict

from dnact_rl import keys as K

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
    "rot_err_deg": "mean geodesic angle to the target's rotation (degrees)",
    "yaw_exact": "yaw bin exact",
    "yaw_within1": "yaw bin within ±1",
    "open_acc": "gripper open/close correct",
    "collision_acc": "collision flag correct",
    "swap_selection": "swapped instruction: lands at the swapped target",
    "swap_stayed": "swapped instruction: stays at the original target",
}


# ----------------------------------------------------------------------------- metrics (pure)
def selection_hits(pred: torch.Tensor, candidates: torch.Tensor, index: torch.Tensor,
                   radius: float = SELECTION_RADIUS) -> torch.Tensor:
    """Whether each prediction selects candidate ``index`` (the rule in :mod:`dnact_rl.diagnose`).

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
    from dnact_rl.rotation import bins_to_quaternion, quaternion_to_bins
    from dnact_rl.geometry import quaternion_angle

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
        # convention-free: the bins above compare Euler triples, this the rotations themselves
        "rot_err_deg": quaternion_angle(pred[:, 3:7].double(), bins_to_quaternion(data[K.TARGET_ROT].reshape(-1, 3), num_bins).double()).float(),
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
