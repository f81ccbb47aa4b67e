"""The whole diagnostic: the trained policy's predictions on stored observations and
:func:`diagnose_checkpoint` over the splits."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDict

from dnact_rl import keys as K
from dnact_rl.diagnose.data import DiagnoseError, diagnostic_set, language_keys, select_episodes, swap_variations
from dnact_rl.diagnose.metrics import keyframe_metrics, summarise, swap_metrics
from dnact_rl.diagnose.report import log_diagnosis, plot_diagnosis, write_csv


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
