"""Cache of 2D foundation-model features of the demo keyframes, computed once, reused by pretraining.

GNFactor recomputes Stable Diffusion features at every training step; here each
``(extractor, its config hash, demo episode, keyframe, camera)`` is computed once and stored.

Layout of a cache folder (one extractor configuration per folder)::

    <root>/manifest.json                 extractor name, config hash, extractor description,
                                         and per episode: file, sha256, demo checksum, shape,
                                         image size, camera names
    <root>/episodes/<episode>.safetensors  "features": (K, C, D, h, w) float16

Features are stored at the backbone's native resolution ``h×w`` after the fixed projection
to ``D`` (see :mod:`dnact_rl.features.base`); :meth:`FeatureCache.load` upsamples them
bilinearly to the image size, which equals upsampling first because both steps are linear.

The cache knows an extractor only as an object (``name``, ``config_hash``, ``describe()``, ``forward_native``):
the cache of a config is opened and built from demo stores by :mod:`dnact_rl.features.cache`
(``open_feature_cache``, ``build_feature_cache``).

Nothing stale is ever used silently:

* opening a cache whose manifest names another extractor / config hash / format raises
  :class:`FeatureCacheMismatch` (:func:`dnact_rl.features.cache.build_feature_cache` with ``rebuild=True``
  replaces it);
* an episode whose demo checksum (sha256 of its keyframe RGB and instruction) changed, whose
  file is missing, has another size or sha256, or another shape is recomputed by
  :func:`build_from_episodes`; :meth:`FeatureCache.load` raises on a missing/corrupt/mis-shaped
  file and :meth:`FeatureCache.assert_fresh` raises :class:`FeatureCacheStale` for changed demos.
"""
from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from storage.atomic import atomic_path, atomic_write_text, save_safetensors, sha256_file
from dnact_rl.errors import DNActError

log = logging.getLogger(__name__)

FORMAT = "dnact-feature-cache"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
EPISODES = "episodes"
TENSOR_KEY = "features"


class FeatureCacheError(DNActError, RuntimeError):
    """A feature cache is missing, corrupt or incomplete; the message names the path."""


class FeatureCacheMismatch(FeatureCacheError):
    """The cache was built by another extractor / configuration than the one requested."""


class FeatureCacheStale(FeatureCacheError):
    """The cached features of an episode were computed from different demo content."""


def demo_checksum(rgb: torch.Tensor | np.ndarray, instruction: str) -> str:
    """sha256 (32 hex digits) of an episode's keyframe images ``(K, C, H, W, 3)`` uint8 and its instruction."""
    arr = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    h = hashlib.sha256()
    h.update(f"{arr.shape}|{arr.dtype}|".encode())
    h.update(np.ascontiguousarray(arr).tobytes())
    h.update(b"|" + instruction.encode())
    return h.hexdigest()[:32]


def upsample_features(features: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear upsampling of ``(..., D, h, w)`` features to ``(..., D, H, W)`` (computed in float32, dtype kept).

    What :meth:`FeatureCache.load` returns and what ``FeatureExtractor.forward`` computes
    (:mod:`dnact_rl.features.base`), so cached and live features agree.
    """
    import torch.nn.functional as F

    if tuple(features.shape[-2:]) == tuple(size):
        return features
    lead = features.shape[:-3]
    x = features.reshape(-1, *features.shape[-3:]).to(torch.float32)
    up = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)
    return up.to(features.dtype).reshape(*lead, *up.shape[1:])


def _episode_file(episode_id: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", episode_id).strip("._") or "episode"
    return f"{EPISODES}/{safe[:80]}-{hashlib.sha256(episode_id.encode()).hexdigest()[:8]}.safetensors"


def _read_manifest(root: Path) -> dict[str, Any] | None:
    path = root / MANIFEST
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FeatureCacheError(f"feature cache manifest {path} is corrupt: {e}") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("episodes"), dict):
        raise FeatureCacheError(f"{path} is not a dnact feature cache manifest")
    return data


class FeatureCache:
    """One extractor configuration's cached features in ``root``.

    Args:
        root: cache folder.
        extractor_name, config_hash: what the caller expects (``FeatureExtractor.name`` /
            ``.config_hash``, or :func:`dnact_rl.features.extractor_key`); a manifest that
            says otherwise raises :class:`FeatureCacheMismatch`.
        create: start an empty cache when ``root`` has none (else :class:`FeatureCacheError`).
        description: the extractor's ``describe()``, recorded in a new manifest.
    """

    def __init__(self, root: str | Path, extractor_name: str, config_hash: str, *, create: bool = False,
                 description: dict[str, Any] | None = None) -> None:
        self.root = Path(root)
        self.extractor_name = extractor_name
        self.config_hash = config_hash
        data = _read_manifest(self.root)
        if data is None:
            if not create:
                raise FeatureCacheError(f"no feature cache at {self.root} (no {MANIFEST}); build it with "
                                        f"`dnact extract-features --demos DIR --out {self.root}`")
            data = {"format": FORMAT, "format_version": FORMAT_VERSION, "extractor": extractor_name,
                    "config_hash": config_hash, "description": description or {}, "episodes": {}}
            self._manifest = data
            self._save_manifest()
        found = (data.get("format_version"), data.get("extractor"), data.get("config_hash"))
        if found != (FORMAT_VERSION, extractor_name, config_hash):
            raise FeatureCacheMismatch(
                f"feature cache {self.root} holds features of extractor {found[1]!r} (config hash {found[2]}, format "
                f"{found[0]}), but extractor {extractor_name!r} (config hash {config_hash}, format {FORMAT_VERSION}) was "
                f"requested; use another folder or rebuild it (build_feature_cache(..., rebuild=True) / "
                f"`dnact extract-features --rebuild`)")
        self._manifest = data

    # -- manifest -------------------------------------------------------------------------
    def _save_manifest(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.root / MANIFEST, json.dumps(self._manifest, indent=1, sort_keys=True))

    @property
    def description(self) -> dict[str, Any]:
        return dict(self._manifest.get("description", {}))

    @property
    def manifest(self) -> dict[str, Any]:
        return json.loads(json.dumps(self._manifest))

    def episode_ids(self) -> list[str]:
        return sorted(self._manifest["episodes"])

    def entry(self, episode_id: str) -> dict[str, Any]:
        try:
            return self._manifest["episodes"][episode_id]
        except KeyError:
            known = self.episode_ids()
            raise FeatureCacheError(f"episode {episode_id!r} is not in feature cache {self.root} "
                                    f"({len(known)} episodes: {known[:5]}{'…' if len(known) > 5 else ''})") from None

    def is_fresh(self, episode_id: str, checksum: str, verify_file: bool = True) -> bool:
        """True when ``episode_id`` is cached from demo content with ``checksum`` and its file is intact."""
        e = self._manifest["episodes"].get(episode_id)
        if e is None or e.get("demo_checksum") != checksum:
            return False
        path = self.root / e["file"]
        if not path.is_file() or path.stat().st_size != e.get("file_size"):
            return False
        if verify_file and sha256_file(path) != e.get("file_sha256"):
            return False
        try:
            return list(self._header_shape(path)) == list(e["shape"])
        except FeatureCacheError:
            return False

    def assert_fresh(self, episode_id: str, rgb: torch.Tensor | np.ndarray, instruction: str) -> None:
        """Raise :class:`FeatureCacheStale` unless ``episode_id`` was cached from exactly these demo images and instruction."""
        e = self.entry(episode_id)
        now = demo_checksum(rgb, instruction)
        if e.get("demo_checksum") != now:
            raise FeatureCacheStale(f"feature cache {self.root}: episode {episode_id!r} was cached from other demo content "
                                    f"(checksum {e.get('demo_checksum')} vs {now} now); rebuild the cache")

    # -- episodes -------------------------------------------------------------------------
    def write_episode(self, episode_id: str, features: torch.Tensor, *, checksum: str, image_size: Sequence[int],
                      camera_names: Sequence[str] | None = None, instruction: str = "") -> Path:
        """Store ``features (K, C, D, h, w)`` of one episode (float16, atomically) and record it in the manifest."""
        if features.dim() != 5:
            raise ValueError(f"expected episode features of shape (K, C, D, h, w), got {tuple(features.shape)}")
        feature_dim = self._manifest.get("description", {}).get("feature_dim")
        if feature_dim is not None and features.shape[2] != feature_dim:
            raise ValueError(f"expected features with D={feature_dim}, got shape {tuple(features.shape)}")
        if camera_names is not None and len(camera_names) != features.shape[1]:
            raise ValueError(f"{len(camera_names)} camera names for {features.shape[1]} cameras")
        rel = _episode_file(episode_id)
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            save_safetensors({TENSOR_KEY: features.detach().to(torch.float16).contiguous()}, tmp,
                             metadata={"episode_id": episode_id, "config_hash": self.config_hash})
        self._manifest["episodes"][episode_id] = {
            "file": rel, "file_size": path.stat().st_size, "file_sha256": sha256_file(path),
            "demo_checksum": checksum, "shape": list(features.shape), "image_size": [int(s) for s in image_size],
            "camera_names": list(camera_names) if camera_names is not None else None, "instruction": instruction,
        }
        self._save_manifest()
        return path

    def remove_episode(self, episode_id: str) -> None:
        e = self._manifest["episodes"].pop(episode_id, None)
        if e is not None:
            (self.root / e["file"]).unlink(missing_ok=True)
            self._save_manifest()

    def set_build_info(self, info: dict[str, Any]) -> None:
        self._manifest["last_build"] = info
        self._save_manifest()

    def _header_shape(self, path: Path) -> list[int]:
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                return list(f.get_slice(TENSOR_KEY).get_shape())
        except Exception as e:  # noqa: BLE001 — any parse error means a corrupt file
            raise FeatureCacheError(f"feature cache file {path} is corrupt or unreadable: {e}") from e

    def _camera_index(self, e: dict[str, Any], camera: int | str, episode_id: str) -> int:
        n = e["shape"][1]
        if isinstance(camera, str):
            names = e.get("camera_names") or []
            if camera not in names:
                raise FeatureCacheError(f"camera {camera!r} is not among episode {episode_id!r}'s cameras {names}")
            return names.index(camera)
        if not -n <= int(camera) < n:
            raise FeatureCacheError(f"camera index {camera} out of range for episode {episode_id!r} with {n} cameras")
        return int(camera) % n

    def load_native(self, episode_id: str, keyframe: int | None = None, camera: int | str | None = None) -> torch.Tensor:
        """Stored features: ``(K, C, D, h, w)``, or ``(D, h, w)`` for one keyframe and camera; float16."""
        from safetensors import safe_open

        e = self.entry(episode_id)
        path = self.root / e["file"]
        if not path.is_file():
            raise FeatureCacheError(f"feature cache file {path} (episode {episode_id!r}) is missing; rebuild the cache")
        shape = self._header_shape(path)
        if shape != list(e["shape"]):
            raise FeatureCacheError(f"feature cache file {path} has shape {shape}, the manifest says {e['shape']}; rebuild the cache")
        try:
            with safe_open(str(path), framework="pt") as f:
                if keyframe is None and camera is None:
                    return f.get_tensor(TENSOR_KEY)
                if keyframe is None or camera is None:
                    raise ValueError("give both keyframe and camera, or neither")
                k = int(keyframe)
                if not -shape[0] <= k < shape[0]:
                    raise FeatureCacheError(f"keyframe {k} out of range for episode {episode_id!r} with {shape[0]} keyframes")
                c = self._camera_index(e, camera, episode_id)
                return f.get_slice(TENSOR_KEY)[k % shape[0], c]
        except (FeatureCacheError, ValueError):
            raise
        except Exception as e2:  # noqa: BLE001
            raise FeatureCacheError(f"feature cache file {path} is corrupt or unreadable: {e2}") from e2

    def load(self, episode_id: str, keyframe: int, camera: int | str) -> torch.Tensor:
        """Features of one keyframe image, upsampled to the image size: ``(D, H, W)`` float16."""
        native = self.load_native(episode_id, keyframe, camera)
        return upsample_features(native, tuple(self.entry(episode_id)["image_size"]))

    def sample(self, episode_id: str, keyframe: int, camera: int | str, pixels: torch.Tensor) -> torch.Tensor:
        """Features at image pixels ``pixels (..., 2)`` = (row, col) in image pixel units → ``(..., D)`` float32.

        Bilinear from the stored native map; at integer pixels it equals ``load(...)[:, row, col]``
        (up to float16 rounding of the upsampled map), without materialising the ``(D, H, W)`` map —
        what ray-based pretraining needs (e.g. 512 rays per step).
        """
        import torch.nn.functional as F

        if pixels.shape[-1] != 2:
            raise ValueError(f"expected pixels of shape (..., 2) as (row, col), got {tuple(pixels.shape)}")
        native = self.load_native(episode_id, keyframe, camera).to(torch.float32)  # (D, h, w)
        h, w = self.entry(episode_id)["image_size"]
        flat = pixels.reshape(-1, 2).to(torch.float32)
        grid = torch.stack([2 * (flat[:, 1] + 0.5) / w - 1, 2 * (flat[:, 0] + 0.5) / h - 1], dim=-1)  # (N, 2) as (x, y)
        out = F.grid_sample(native[None], grid[None, None], mode="bilinear", padding_mode="border", align_corners=False)
        return out[0, :, 0].T.reshape(*pixels.shape[:-1], native.shape[0])

    def verify(self) -> list[str]:
        """Episode ids whose files are missing or whose sha256 does not match the manifest."""
        bad = []
        for eid, e in self._manifest["episodes"].items():
            path = self.root / e["file"]
            if not path.is_file() or sha256_file(path) != e.get("file_sha256"):
                bad.append(eid)
        return sorted(bad)


# ----------------------------------------------------------------------------- building
@dataclass
class EpisodeImages:
    """What the cache needs of one demo episode: keyframe images ``(K, C, H, W, 3)`` uint8 and the instruction."""

    episode_id: str
    rgb: torch.Tensor
    instruction: str
    camera_names: tuple[str, ...] | None = None


@dataclass
class BuildStats:
    computed: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    images: int = 0  # images run through the extractor
    seconds: float = 0.0


def _open_for_build(root: Path, extractor: Any, rebuild: bool) -> FeatureCache:
    try:
        return FeatureCache(root, extractor.name, extractor.config_hash, create=True, description=extractor.describe())
    except FeatureCacheError as e:
        if not rebuild:
            raise
        log.warning("replacing feature cache %s: %s", root, e)
        try:
            old = _read_manifest(root) or {"episodes": {}}
        except FeatureCacheError:
            old = {"episodes": {}}
        for entry in old["episodes"].values():
            if isinstance(entry, dict) and entry.get("file"):
                (root / entry["file"]).unlink(missing_ok=True)
        if (root / EPISODES).is_dir():
            for stray in (root / EPISODES).glob("*.safetensors"):
                stray.unlink()
        (root / MANIFEST).unlink(missing_ok=True)
        return FeatureCache(root, extractor.name, extractor.config_hash, create=True, description=extractor.describe())


def compute_episode_features(extractor: Any, rgb: torch.Tensor, instruction: str, batch_size: int) -> torch.Tensor:
    """``rgb (K, C, H, W, 3)`` uint8 → native-resolution features ``(K, C, D, h, w)`` float16, in batches."""
    rgb = torch.as_tensor(rgb)
    if rgb.dim() != 5 or rgb.shape[-1] != 3 or rgb.dtype != torch.uint8:
        raise ValueError(f"expected keyframe RGB of shape (K, C, H, W, 3) uint8, got {tuple(rgb.shape)} {rgb.dtype}")
    k, c = rgb.shape[:2]
    flat = rgb.reshape(k * c, *rgb.shape[2:])
    out = [extractor.forward_native(flat[i:i + batch_size], [instruction] * len(flat[i:i + batch_size])).to(torch.float16)
           for i in range(0, len(flat), batch_size)]
    feats = torch.cat(out)
    return feats.reshape(k, c, *feats.shape[1:])


def build_from_episodes(episodes: Iterable[EpisodeImages], cache_dir: str | Path, extractor: Any, *, batch_size: int = 16,
                        rebuild: bool = False, progress: bool = False, total: int | None = None,
                        keep_only: Sequence[str] | None = None) -> tuple[FeatureCache, BuildStats]:
    """Cache the features of ``episodes``: fresh entries are reused, changed or broken ones recomputed.

    ``keep_only`` (the full list of current episode ids) removes entries of episodes no longer present.
    """
    import time

    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    cache = _open_for_build(Path(cache_dir), extractor, rebuild)
    stats = BuildStats()
    for ep in tqdm(episodes, total=total, desc=f"features ({extractor.name})", disable=not progress, unit="episode"):
        checksum = demo_checksum(ep.rgb, ep.instruction)
        if cache.is_fresh(ep.episode_id, checksum):
            stats.reused.append(ep.episode_id)
            continue
        if ep.episode_id in cache.episode_ids():
            log.info("feature cache %s: recomputing episode %s (demo changed or file broken)", cache.root, ep.episode_id)
        feats = compute_episode_features(extractor, ep.rgb, ep.instruction, batch_size)
        cache.write_episode(ep.episode_id, feats, checksum=checksum, image_size=tuple(ep.rgb.shape[2:4]),
                            camera_names=ep.camera_names, instruction=ep.instruction)
        stats.computed.append(ep.episode_id)
        stats.images += int(ep.rgb.shape[0] * ep.rgb.shape[1])
    if keep_only is not None:
        for eid in sorted(set(cache.episode_ids()) - set(keep_only)):
            cache.remove_episode(eid)
            stats.removed.append(eid)
    stats.seconds = time.perf_counter() - t0
    cache.set_build_info({"computed": len(stats.computed), "reused": len(stats.reused), "removed": len(stats.removed),
                          "images": stats.images, "seconds": round(stats.seconds, 3)})
    return cache, stats
