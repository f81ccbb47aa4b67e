"""The on-disk demo store: one self-describing, checksummed, atomically written file per episode.

Format (version 1)
------------------
A store is a folder::

    <root>/STORE.json                               {"format": "dnact-demo-store", "version": 1}
    <root>/episodes/<env_id>/<name>.safetensors     one file per successful episode
    <root>/failed/<env_id>/<name>.json              attempts that failed (collection skips them on resume)

The episode id is ``"<env_id>/<name>"`` (expert demos: ``<name> = seed<seed:06d>``; ManiSkill
imports: ``maniskill-<file stem>-<episode>``); ids use only ``[A-Za-z0-9._-]`` and one ``/``.

Each episode file is a `safetensors <https://huggingface.co/docs/safetensors>`_ file (no pickle;
tensors are read zero-copy). Its string metadata holds one entry, ``"dnact_episode"``: a JSON
document ::

    {"format": "dnact-demo-episode", "version": 1, "episode_id": ..., "meta": {...},
     "checksums": {tensor name: sha256 hex of its raw little-endian bytes}}

``meta`` holds what is needed to replay the episode and to interpret it: ``env_id``, ``task``
(the task's short name), ``task_id`` (index in ``envs.list_tasks()``, ``-1`` for envs outside
the suite), ``env_kwargs``, ``seed``, ``variation``, ``instruction``, ``control_mode``,
``source`` (``"expert"`` or ``"maniskill"``), ``camera_names``, ``image_size``, ``bounds`` and
``max_keyframes`` (the :class:`~dnact_rl.config.EnvConfig` values the observations were made
with; ``env_config`` the whole section), ``action_seq_len``, ``keyframe_rule`` (velocity
threshold and buffer), ``target_pose`` (``"commanded"`` or ``"measured"``), ``keyframe_frames``,
``num_steps``, ``num_keyframe_samples`` (the last two filled in by :meth:`DemoStore.write_episode`).

Tensors (``S`` control steps, ``K`` keyframe samples, ``C`` cameras):

* ``steps.<name>`` — per control step, leading dim ``S``: ``qpos (S, 9)``, ``qvel (S, 9)``,
  ``gripper_open (S,)``, ``tcp_pose (S, 7)`` (xyz + wxyz), ``action (S, A)`` (the controller
  command sent, ``pd_joint_pos``), ``state (S, D)`` (ManiSkill flat sim state *after* the step;
  ``set_state`` of it reproduces the frame), ``keyframe_action (S, 9)`` (the executed 9-d
  keyframe action the step belongs to; its last entry is the ignore_collisions flag);
* ``keyframes.<key>`` — one row per keyframe *sample*: the observation at frame 0 and at every
  keyframe but the last, each paired with the **next** keyframe's action:
  ``rgb (K, C, H, W, 3) uint8``, ``depth (K, C, H, W) float32`` (metres, 0 = invalid),
  ``intrinsics (K, C, 3, 3)``, ``extrinsics (K, C, 4, 4)`` (OpenCV camera-to-world),
  ``proprio (K, 18)``, ``keyframe_index (K,)``, ``frame (K,)`` (control step of the
  observation), ``action (K, 9)`` (target: the next keyframe's pose — commanded by the expert
  action that reached it, or measured there, see ``meta.target_pose`` — gripper open state and
  ignore_collisions flag);
* ``extra.<name>`` — anything else (e.g. the expert's commanded keyframe actions).

Tensors under any other prefix (older stores may hold ``intermediate.<key>`` rows) are checksummed
with the rest and otherwise ignored.

The point cloud is **derived on load** (``POINT_MAP``/``POINT_MASK`` from depth + intrinsics +
extrinsics with :func:`envs.observation.depth_to_point_map` and :func:`envs.observation.crop_mask`
— the same functions that make the live observation), as are the targets
(``TARGET_TRANS/ROT/OPEN/COLLISION`` from ``action``) and ``ACTION_SEQ``
(:func:`dnact_rl.actions.action_sequences` with the stored bounds and horizon). Storing
only depth keeps a keyframe at ``7·C·H·W`` bytes instead of ``19·C·H·W``, and preprocessing
choices (bins, horizon, bounds) can change without re-collecting.

Safety: a file is written to a temporary name beside it, fsynced and renamed
(:mod:`storage.atomic`), so an interrupted write leaves no partial episode; a file that cannot
be parsed or whose checksums disagree raises :class:`DemoStoreError` naming the file, and the
other episodes stay readable (:meth:`DemoStore.verify` lists the bad ones).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch
from tensordict import TensorDict

from dnact_rl import keys
from dnact_rl.actions import action_sequences, as_bounds
from dnact_rl.rotation import quaternion_to_bins
from dnact_rl.errors import DNActError
from storage.atomic import atomic_path, atomic_write_text, save_safetensors

FORMAT_VERSION = 1
STORE_FORMAT = "dnact-demo-store"
EPISODE_FORMAT = "dnact-demo-episode"
_META_KEY = "dnact_episode"
_ID_RE = re.compile(r"^[A-Za-z0-9._-]+/[A-Za-z0-9._-]+$")

#: per-step record names (``steps.<name>``)
STEP_KEYS = ("qpos", "qvel", "gripper_open", "tcp_pose", "action", "state", "keyframe_action")
#: stored keyframe tensors (``keyframes.<name>``); everything else in ``Episode.keyframes`` is derived
FRAME = "frame"
STORED_KEYFRAME_KEYS = (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS, keys.PROPRIO, keys.KEYFRAME_INDEX, keys.ACTION, FRAME)
REQUIRED_META = ("env_id", "task", "task_id", "env_kwargs", "seed", "variation", "instruction", "bounds", "action_seq_len")


class DemoStoreError(DNActError, RuntimeError):
    """An episode file (or the store) is missing, corrupt, truncated or of another version; names the path."""


def episode_id_for(env_id: str, name: str) -> str:
    """``"<env_id>/<name>"`` after checking both parts are safe file names."""
    eid = f"{env_id}/{name}"
    if not _ID_RE.match(eid):
        raise ValueError(f"episode id {eid!r} must be '<env_id>/<name>' with only [A-Za-z0-9._-] in each part")
    return eid


def expert_episode_id(env_id: str, seed: int) -> str:
    """Episode id of the expert demo of ``env_id`` collected with env seed ``seed``."""
    return episode_id_for(env_id, f"seed{int(seed):06d}")


def _sha256(t: torch.Tensor) -> str:
    import hashlib

    return hashlib.sha256(t.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"").hexdigest()


@dataclass
class Episode:
    """One stored episode.

    ``keyframes`` (batch ``[K]``) holds :data:`dnact_rl.keys.OBSERVATION_KEYS`,
    :data:`dnact_rl.keys.TARGET_KEYS` and ``ACTION`` (plus ``frame``); ``steps`` (batch ``[S]``)
    the per-control-step records; ``meta`` the JSON metadata (see the module docstring).
    """

    episode_id: str
    meta: dict[str, Any]
    keyframes: TensorDict
    steps: TensorDict
    extra: dict[str, torch.Tensor] = field(default_factory=dict)
    path: Path | None = None


def _put_rows(tensors: dict[str, torch.Tensor], episode_id: str, group: str, rows: Mapping[str, Any] | TensorDict) -> int:
    """Validate one group of observation rows (``keyframes``), add them to ``tensors``; returns the row count."""
    rows = dict(rows.items()) if isinstance(rows, TensorDict) else dict(rows)
    missing = [k for k in STORED_KEYFRAME_KEYS if k not in rows]
    if missing:
        raise ValueError(f"episode {episode_id}: {group} are missing {missing}")
    n = None
    for k in STORED_KEYFRAME_KEYS:
        t = _to_tensor(rows[k], f"{group}.{k}")
        n = t.shape[0] if n is None and t.ndim else n
        if t.ndim == 0 or t.shape[0] != n:
            raise ValueError(f"episode {episode_id}: {group}.{k} has shape {tuple(t.shape)}, expected leading dim {n}")
        tensors[f"{group}.{k}"] = t
    if tensors[f"{group}.{keys.RGB}"].dtype != torch.uint8:
        raise ValueError(f"episode {episode_id}: {group}.rgb must be uint8, got {tensors[f'{group}.{keys.RGB}'].dtype}")
    a = tensors[f"{group}.{keys.ACTION}"]
    if a.shape[1:] != (9,):
        raise ValueError(f"episode {episode_id}: {group}.action must be (K, 9), got {tuple(a.shape)}")
    return int(n)


def _to_tensor(v: Any, name: str) -> torch.Tensor:
    if isinstance(v, torch.Tensor):
        t = v.detach().cpu()
    else:
        a = np.asarray(v)
        if a.dtype == np.float64:
            a = a.astype(np.float32)
        if a.dtype == object:
            raise TypeError(f"{name}: cannot store an object array")
        t = torch.from_numpy(np.ascontiguousarray(a))
    if t.dtype == torch.float64:
        t = t.to(torch.float32)
    return t.contiguous()


def _observation_rows(rows: dict[str, torch.Tensor], bounds: Any, path: Path) -> dict[str, torch.Tensor]:
    """Stored observation rows plus the derived ``POINT_MAP`` / ``POINT_MASK`` (depth → world points, cropped to ``bounds``)."""
    from envs.observation import crop_mask, depth_to_point_map

    n = rows[keys.ACTION].shape[0]
    try:
        depth = rows[keys.DEPTH].numpy()
        pm = np.stack([depth_to_point_map(depth[i], rows[keys.INTRINSICS][i].numpy(), rows[keys.EXTRINSICS][i].numpy()) for i in range(n)])
        mask = np.stack([crop_mask(pm[i], depth[i], bounds.tolist()) for i in range(n)])
    except ValueError as e:
        raise DemoStoreError(f"episode file {path}: inconsistent camera tensors: {e}") from e
    out = dict(rows)
    out[keys.POINT_MAP] = torch.from_numpy(pm)
    out[keys.POINT_MASK] = torch.from_numpy(mask)
    return out


class DemoStore:
    """A folder of episode files (format in the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        marker = self.root / "STORE.json"
        if marker.is_file():
            try:
                doc = json.loads(marker.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise DemoStoreError(f"demo store marker {marker} is corrupt: {e}") from e
            if doc.get("format") != STORE_FORMAT or doc.get("version") != FORMAT_VERSION:
                raise DemoStoreError(f"{marker} describes format {doc.get('format')!r} version {doc.get('version')!r}; "
                                     f"this code reads {STORE_FORMAT!r} version {FORMAT_VERSION}")

    # ------------------------------------------------------------------ paths
    def path_of(self, episode_id: str) -> Path:
        if not _ID_RE.match(episode_id):
            raise ValueError(f"invalid episode id {episode_id!r}: expected '<env_id>/<name>'")
        env_id, name = episode_id.split("/")
        return self.root / "episodes" / env_id / f"{name}.safetensors"

    def _failed_path(self, episode_id: str) -> Path:
        env_id, name = self.path_of(episode_id).parent.name, episode_id.split("/")[1]
        return self.root / "failed" / env_id / f"{name}.json"

    def _ensure_marker(self) -> None:
        marker = self.root / "STORE.json"
        if not marker.is_file():
            atomic_write_text(marker, json.dumps({"format": STORE_FORMAT, "version": FORMAT_VERSION}) + "\n")

    # ------------------------------------------------------------------ listing
    def episode_ids(self, env_id: str | None = None) -> list[str]:
        """Sorted ids of the stored episodes (optionally of one env)."""
        base = self.root / "episodes"
        if not base.is_dir():
            return []
        dirs = [base / env_id] if env_id is not None else sorted(p for p in base.iterdir() if p.is_dir())
        out = []
        for d in dirs:
            if not d.is_dir():
                continue
            for f in sorted(d.glob("*.safetensors")):
                if not f.name.startswith("."):
                    out.append(f"{d.name}/{f.stem}")
        return out

    def __contains__(self, episode_id: str) -> bool:
        return self.path_of(episode_id).is_file()

    def __len__(self) -> int:
        return len(self.episode_ids())

    def failed_ids(self, env_id: str | None = None) -> list[str]:
        base = self.root / "failed"
        if not base.is_dir():
            return []
        dirs = [base / env_id] if env_id is not None else sorted(p for p in base.iterdir() if p.is_dir())
        return [f"{d.name}/{f.stem}" for d in dirs if d.is_dir() for f in sorted(d.glob("*.json")) if not f.name.startswith(".")]

    def is_failed(self, episode_id: str) -> bool:
        return self._failed_path(episode_id).is_file()

    def mark_failed(self, episode_id: str, info: Mapping[str, Any]) -> None:
        """Record (atomically) that the attempt ``episode_id`` failed, so a resumed collection skips it."""
        self._ensure_marker()
        atomic_write_text(self._failed_path(episode_id), json.dumps(dict(info), indent=1, default=str) + "\n")

    # ------------------------------------------------------------------ writing
    def write_episode(
        self,
        episode_id: str,
        meta: Mapping[str, Any],
        steps: Mapping[str, Any] | TensorDict,
        keyframes: Mapping[str, Any] | TensorDict,
        extra: Mapping[str, Any] | None = None,
        overwrite: bool = False,
    ) -> Path:
        """Write one episode atomically; an existing id is an error unless ``overwrite``.

        A write that fails (full disk, read-only folder) raises the ``OSError`` naming the episode's file and
        leaves the store as it was."""
        path = self.path_of(episode_id)
        if path.exists() and not overwrite:
            raise DemoStoreError(f"episode {episode_id} already exists at {path}")
        missing = [k for k in REQUIRED_META if k not in meta]
        if missing:
            raise ValueError(f"episode {episode_id}: meta is missing {missing}")
        tensors: dict[str, torch.Tensor] = {}
        steps_d = dict(steps.items()) if isinstance(steps, TensorDict) else dict(steps)
        if not steps_d:
            raise ValueError(f"episode {episode_id}: steps are empty")
        S = None
        for k, v in steps_d.items():
            t = _to_tensor(v, f"steps.{k}")
            if t.ndim == 0:
                raise ValueError(f"episode {episode_id}: steps.{k} must have a leading step dimension, got a scalar")
            S = t.shape[0] if S is None else S
            if t.shape[0] != S:
                raise ValueError(f"episode {episode_id}: steps.{k} has {t.shape[0]} steps, expected {S}")
            tensors[f"steps.{k}"] = t
        K = _put_rows(tensors, episode_id, "keyframes", keyframes)
        if K == 0:
            raise ValueError(f"episode {episode_id}: no keyframe samples")
        counts = {"num_steps": int(S), "num_keyframe_samples": int(K)}
        for k, v in (extra or {}).items():
            tensors[f"extra.{k}"] = _to_tensor(v, f"extra.{k}")
        doc = {
            "format": EPISODE_FORMAT,
            "version": FORMAT_VERSION,
            "episode_id": episode_id,
            "meta": json.loads(json.dumps({**dict(meta), **counts}, default=_json_default)),
            "checksums": {k: _sha256(t) for k, t in tensors.items()},
        }
        self._ensure_marker()
        with atomic_path(path) as tmp:
            save_safetensors(tensors, tmp, metadata={_META_KEY: json.dumps(doc)})
        return path

    # ------------------------------------------------------------------ reading
    def read_header(self, episode_id: str) -> dict[str, Any]:
        """The JSON header of an episode file (cheap: tensors are not read)."""
        return self._header(self.path_of(episode_id), episode_id)

    def _header(self, path: Path, episode_id: str) -> dict[str, Any]:
        from safetensors import safe_open

        if not path.is_file():
            raise DemoStoreError(f"episode {episode_id}: file {path} does not exist")
        try:
            with safe_open(str(path), framework="pt") as f:
                md = f.metadata() or {}
        except Exception as e:  # noqa: BLE001 - re-raised naming the file
            raise DemoStoreError(f"episode file {path} is corrupt or truncated: {e}") from e
        try:
            doc = json.loads(md[_META_KEY])
        except (KeyError, json.JSONDecodeError) as e:
            raise DemoStoreError(f"episode file {path} has no valid '{_META_KEY}' header: {e}") from e
        if doc.get("format") != EPISODE_FORMAT or doc.get("version") != FORMAT_VERSION:
            raise DemoStoreError(f"episode file {path} is format {doc.get('format')!r} version {doc.get('version')!r}; "
                                 f"this code reads {EPISODE_FORMAT!r} version {FORMAT_VERSION}")
        return doc

    def load_raw(self, episode_id: str, verify: bool = True) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """``(header, tensors)`` of an episode file, checksums verified."""
        from safetensors.torch import load_file

        path = self.path_of(episode_id)
        doc = self._header(path, episode_id)
        try:
            tensors = load_file(str(path))
        except Exception as e:  # noqa: BLE001
            raise DemoStoreError(f"episode file {path} is corrupt or truncated: {e}") from e
        sums = doc.get("checksums", {})
        if set(sums) != set(tensors):
            raise DemoStoreError(f"episode file {path}: tensors {sorted(set(tensors) ^ set(sums))} do not match the header")
        if verify:
            bad = [k for k, t in tensors.items() if _sha256(t) != sums[k]]
            if bad:
                raise DemoStoreError(f"episode file {path} is corrupt: checksum mismatch in {bad}")
        return doc, tensors

    def load_episode(self, episode_id: str, verify: bool = True, bounds=None, action_seq_len: int | None = None, num_bins: int = 72) -> Episode:
        """Load an episode with the derived keys (point map/mask, targets, ``ACTION_SEQ``).

        ``bounds`` / ``action_seq_len`` default to the values stored in the episode's meta.
        """
        doc, tensors = self.load_raw(episode_id, verify=verify)
        path = self.path_of(episode_id)
        meta = doc["meta"]
        bounds = as_bounds(meta["bounds"] if bounds is None else bounds)
        T = int(meta["action_seq_len"] if action_seq_len is None else action_seq_len)
        kf = {k[len("keyframes."):]: v for k, v in tensors.items() if k.startswith("keyframes.")}
        steps = {k[len("steps."):]: v for k, v in tensors.items() if k.startswith("steps.")}
        extra = {k[len("extra."):]: v for k, v in tensors.items() if k.startswith("extra.")}
        K = kf[keys.ACTION].shape[0]
        action = kf[keys.ACTION].to(torch.float32)
        out = _observation_rows(kf, bounds, path)
        out[keys.TASK_ID] = torch.full((K,), int(meta["task_id"]), dtype=torch.int64)
        out[keys.VARIATION] = torch.full((K,), int(meta["variation"]), dtype=torch.int64)
        out[keys.KEYFRAME_INDEX] = kf[keys.KEYFRAME_INDEX].to(torch.int64)
        out[keys.TARGET_TRANS] = action[:, :3].clone()
        out[keys.TARGET_ROT] = quaternion_to_bins(action[:, 3:7], num_bins)
        out[keys.TARGET_OPEN] = (action[:, 7] > 0.5).to(torch.int64)
        out[keys.TARGET_COLLISION] = (action[:, 8] > 0.5).to(torch.int64)
        out[keys.ACTION_SEQ] = action_sequences(action, T, bounds)
        keyframes = TensorDict(out, batch_size=[K])
        S = next(iter(steps.values())).shape[0] if steps else 0
        return Episode(
            episode_id=episode_id,
            meta=meta,
            keyframes=keyframes,
            steps=TensorDict(steps, batch_size=[S]),
            extra=extra,
            path=path,
        )

    def verify(self, episode_ids: Iterable[str] | None = None) -> dict[str, str]:
        """``{episode_id: error}`` of every unreadable / corrupt episode (empty when all are fine)."""
        bad = {}
        for eid in episode_ids if episode_ids is not None else self.episode_ids():
            try:
                self.load_raw(eid, verify=True)
            except DemoStoreError as e:
                bad[eid] = str(e)
        return bad

    def summary(self) -> dict[str, dict[str, int]]:
        """Per env id: number of episodes, failed attempts and keyframe samples (from the headers)."""
        out: dict[str, dict[str, int]] = {}
        for eid in self.episode_ids():
            env_id = eid.split("/")[0]
            row = out.setdefault(env_id, {"episodes": 0, "failed": 0, "keyframes": 0})
            row["episodes"] += 1
            try:
                row["keyframes"] += int(self.read_header(eid)["meta"].get("num_keyframe_samples", 0))
            except DemoStoreError:
                pass
        for eid in self.failed_ids():
            out.setdefault(eid.split("/")[0], {"episodes": 0, "failed": 0, "keyframes": 0})["failed"] += 1
        return out



class DemoStores:
    """Several demo stores read as one (the training tasks' and the pretraining-only tasks'): an episode id names
    its task, so stores of different tasks never share one, and a shared id is an error naming both stores."""

    def __init__(self, roots: Iterable[str | Path]) -> None:
        self.stores = [DemoStore(r) for r in roots]
        self._store_of: dict[str, DemoStore] = {}
        for store in self.stores:
            for eid in store.episode_ids():
                if eid in self._store_of:
                    raise DemoStoreError(f"episode {eid} is in both {self._store_of[eid].root} and {store.root}")
                self._store_of[eid] = store

    def _store(self, episode_id: str) -> DemoStore:
        try:
            return self._store_of[episode_id]
        except KeyError:
            raise DemoStoreError(f"episode {episode_id} is in none of {[str(s.root) for s in self.stores]}") from None

    def episode_ids(self, env_id: str | None = None) -> list[str]:
        """The stores' ids, store by store (each store's sorted)."""
        return [eid for store in self.stores for eid in store.episode_ids(env_id)]

    def read_header(self, episode_id: str) -> dict[str, Any]:
        return self._store(episode_id).read_header(episode_id)

    def load_raw(self, episode_id: str, verify: bool = True) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        return self._store(episode_id).load_raw(episode_id, verify=verify)

    def load_episode(self, episode_id: str, **kwargs: Any) -> Episode:
        return self._store(episode_id).load_episode(episode_id, **kwargs)


def open_demo_stores(roots: str | Path | Iterable[str | Path]) -> DemoStore | DemoStores:
    """One store for one folder, :class:`DemoStores` for several."""
    if isinstance(roots, (str, Path)):
        return DemoStore(roots)
    roots = list(roots)
    if not roots:
        raise DemoStoreError("expected at least one demo store folder, got none")
    return DemoStore(roots[0]) if len(roots) == 1 else DemoStores(roots)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, (tuple, set)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"meta value of type {type(o).__name__} is not JSON-serialisable")
