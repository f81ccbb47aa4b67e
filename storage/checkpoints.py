"""Checkpoints: tensors in safetensors, everything else (config, step, python values) in JSON.

A checkpoint is one folder ``<name>/`` holding ``tensors.safetensors`` and ``meta.json``; it
is written to a temporary folder and renamed into place, so a killed process never leaves
a half-written checkpoint, and a failed write (full disk, read-only folder) leaves the previous
checkpoint of that name as it was and raises the ``OSError`` naming the checkpoint. Nested state (``model.state_dict()``, ``optimizer.state_dict()``,
RNG states) is flattened with ``/``-joined keys; tensors go to safetensors, other leaves to
JSON. Loading uses safetensors only (no pickle).
"""
from __future__ import annotations

import json
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dnact_rl.errors import DNActError
from storage.atomic import name_target, save_safetensors

FORMAT_VERSION = 1
_TENSORS = "tensors.safetensors"
_META = "meta.json"


class CheckpointError(DNActError, RuntimeError):
    """A checkpoint is missing, incomplete or corrupt; the message names the path."""


def _flatten(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """Replace tensors in a nested structure by references, collecting them in ``tensors``."""
    if isinstance(obj, torch.Tensor):
        key = prefix or "_"
        tensors[key] = obj.detach().cpu().contiguous()
        return {"__tensor__": key}
    if isinstance(obj, np.ndarray):
        key = prefix or "_"
        tensors[key] = torch.from_numpy(np.ascontiguousarray(obj))
        return {"__ndarray__": key}
    if isinstance(obj, dict):
        return {"__dict__": [[_flatten(k, f"{prefix}/k{i}", tensors), _flatten(v, f"{prefix}/{_safe(k)}", tensors)]
                             for i, (k, v) in enumerate(obj.items())]}
    if isinstance(obj, (list, tuple)):
        items = [_flatten(v, f"{prefix}/{i}", tensors) for i, v in enumerate(obj)]
        return {"__tuple__": items} if isinstance(obj, tuple) else items
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    raise TypeError(f"cannot store value of type {type(obj).__name__} at {prefix!r} in a checkpoint")


def _safe(k: Any) -> str:
    return str(k).replace("/", "_")


def _unflatten(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__ndarray__" in obj:
            return tensors[obj["__ndarray__"]].numpy()
        if "__tuple__" in obj:
            return tuple(_unflatten(v, tensors) for v in obj["__tuple__"])
        if "__dict__" in obj:
            return {_unflatten(k, tensors): _unflatten(v, tensors) for k, v in obj["__dict__"]}
    if isinstance(obj, list):
        return [_unflatten(v, tensors) for v in obj]
    return obj


def save_checkpoint(path: str | Path, state: dict[str, Any], meta: dict[str, Any] | None = None) -> Path:
    """Write ``state`` (nested dicts/lists of tensors and python values) atomically to folder ``path``."""
    path = Path(path)
    tensors: dict[str, torch.Tensor] = {}
    structure = _flatten(state, "", tensors)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    except OSError as e:
        raise name_target(e, path, None)
    old = path.with_name(f".{path.name}.old")
    moved = False  # the previous checkpoint is at ``old`` until the new one is in place
    try:
        save_safetensors(tensors, tmp / _TENSORS)
        doc = {"format_version": FORMAT_VERSION, "meta": meta or {}, "state": structure}
        (tmp / _META).write_text(json.dumps(doc, indent=1))
        for f in (tmp / _TENSORS, tmp / _META):
            with open(f, "rb+") as fh:
                os.fsync(fh.fileno())
        if path.exists():
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
            moved = True
        os.replace(tmp, path)
        if moved:
            moved = False
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if moved and not path.exists():
            os.replace(old, path)
        if isinstance(e, OSError):
            raise name_target(e, path, tmp)
        raise
    return path


def load_checkpoint(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Return ``(state, meta)`` of the checkpoint folder ``path``."""
    from safetensors.torch import load_file

    path = Path(path)
    if not (path / _META).is_file() or not (path / _TENSORS).is_file():
        raise CheckpointError(f"checkpoint {path} is missing {_META} or {_TENSORS}")
    try:
        doc = json.loads((path / _META).read_text())
        tensors = load_file(str(path / _TENSORS))
    except Exception as e:  # noqa: BLE001 - re-raised with the path
        raise CheckpointError(f"checkpoint {path} is corrupt: {e}") from e
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format_version {doc.get('format_version')!r}, expected {FORMAT_VERSION}")
    try:
        state = _unflatten(doc["state"], tensors)
    except KeyError as e:
        raise CheckpointError(f"checkpoint {path} references missing tensor {e}") from e
    return state, doc.get("meta", {})


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states, storable by :func:`save_checkpoint`."""
    py = random.getstate()
    np_state = np.random.get_state()
    return {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [np_state[0], np_state[1], int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    torch.set_rng_state(state["torch"])


def latest_checkpoint(folder: str | Path, prefix: str = "step_") -> Path | None:
    """The complete checkpoint with the highest step number in ``folder`` (``step_000100`` …)."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    cands = []
    for p in folder.iterdir():
        if p.is_dir() and p.name.startswith(prefix) and (p / _META).is_file() and (p / _TENSORS).is_file():
            try:
                cands.append((int(p.name[len(prefix):]), p))
            except ValueError:
                continue
    return max(cands)[1] if cands else None
