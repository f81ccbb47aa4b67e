"""Pipeline stages as library functions: keys, output folders, manifests, and the one stage runner.

The Prefect flows (``flows/``) and :mod:`dnact_rl.compare` both drive the pipeline through
:func:`run_stage` over the ``*_stage`` functions here, so there is one way to run a stage and
one notion of a stage being done (:func:`stage_status`).

Each stage's cache key is a hash of the config sections it reads plus the key of the
stage before it, so a changed config re-runs exactly the stages it affects (a new
``train.lr`` re-runs train and evaluate, a new ``features.extractor`` re-runs features,
pretrain, train and evaluate). The collect key also hashes the source of the code that makes the
demos (:data:`DEMO_CODE` and each collected task's module, :func:`demo_code_hash`): demos recorded by
an older expert are never reused after its code changes. Each stage writes into ``<workdir>/<stage>/<name>-<key>/``
and finishes by writing ``stage.json`` (atomically) listing its outputs with sizes and
checksums. A stage counts as done only when that manifest exists, names the same key
and every listed output is present and unchanged; otherwise it runs again. The Prefect
tasks use the same key as their ``cache_key_fn`` with persisted results, and the flows
pass ``refresh_cache=True`` when a manifest is invalid, so Prefect's cache can never hand
back a path whose files are gone or corrupt.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ContextManager

from dnact_rl.config import DNActConfig
from dnact_rl.runtime import RunUnits, run_units_locally
from storage.atomic import atomic_write_text, sha256_file
from dnact_rl.errors import DNActError

MANIFEST = "stage.json"
#: the collect stage's sub-folder of held-out demos (``demos.holdout_*``): read by the diagnostic, never by training
HOLDOUT = "holdout"
#: the train stage's sub-folder of the offline diagnostic's CSV / PNG (:mod:`dnact_rl.diagnose`)
DIAGNOSE = "diagnose"

#: Modules whose code makes the stored demos, besides each collected task's own module (:func:`demo_code_hash`).
DEMO_CODE = ("envs.base", "envs.simulator", "envs.planner", "envs.observation", "envs.cameras", "envs.tasks._builders",
             "dnact_rl.data.collect", "dnact_rl.data.keyframes", "dnact_rl.data.actions")

#: Config sections each stage reads (beyond what its upstream stage already hashed).
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "collect": ("env", "demos"),
    "features": ("features",),
    "pretrain": ("voxel", "encoder", "render", "pretrain"),
    "train": ("pointnext", "fusion", "diffusion", "policy", "loss", "variant", "train"),
    "evaluate": ("eval",),
}
UPSTREAM: dict[str, str | None] = {
    "collect": None,
    "features": "collect",
    "pretrain": "features",
    "train": "pretrain",
    "evaluate": "train",
}
STAGES = tuple(STAGE_SECTIONS)


class StageError(DNActError, RuntimeError):
    """A stage's output is missing or inconsistent; the message names the path."""


def stage_key(cfg: DNActConfig, stage: str) -> str:
    """Hash of ``stage``'s config sections chained with its upstream stages' keys."""
    if stage not in STAGE_SECTIONS:
        raise StageError(f"unknown stage {stage!r}; stages: {list(STAGES)}")
    up = UPSTREAM[stage]
    parts = {"stage": stage, "sections": cfg.section_hash(*STAGE_SECTIONS[stage]), "upstream": stage_key(cfg, up) if up else None}
    if stage in ("collect", "pretrain"):  # the store also holds the pretraining tasks' demos
        parts["pretrain_tasks"] = list(cfg.pretrain.tasks)
    if stage == "collect":
        parts["demo_code"] = demo_code_hash(collect_tasks(cfg))
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:12]


def _module_source(module: str) -> bytes:
    """The source bytes of ``module`` (found, not imported)."""
    import importlib.util

    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise StageError(f"cannot find the source of module {module!r} to key the collect stage")
    return Path(spec.origin).read_bytes()


def demo_code_hash(tasks: Sequence[str]) -> str:
    """Hash of the source of :data:`DEMO_CODE` and of the modules defining ``tasks`` and their base classes in
    ``envs`` (the experts and scenes: OpenFridge's live in open_door.py's ``HingedDoorEnv``, a variant's in its task's)."""
    from envs.tasks import get_task_class

    defining = {c.__module__ for t in tasks for c in get_task_class(t).__mro__ if c.__module__.split(".")[0] == "envs"}
    modules = sorted(set(DEMO_CODE) | defining)
    h = hashlib.sha256()
    for m in modules:
        h.update(m.encode() + b"\0" + _module_source(m) + b"\0")
    return h.hexdigest()[:12]


def method_name(cfg: DNActConfig) -> str:
    """A readable name for the method a config trains (train/evaluate folders and MLflow run names)."""
    parts = []
    if not cfg.variant.use_pretrained_encoder:
        parts.append("lfs")
    if not cfg.variant.use_diffusion:
        parts.append("no-diffusion")
    if cfg.variant.actions_from_diffusion:
        parts.append("actions-from-diffusion")
    if cfg.variant.use_pretrained_encoder and cfg.features.extractor != "efficientnet":
        parts.append(cfg.features.extractor)
    if cfg.variant.use_pretrained_encoder and cfg.pretrain.tasks:
        parts.append("task-agnostic")
    return "-".join(parts) or "dnact"


def stage_dir(workdir: str | Path, cfg: DNActConfig, stage: str, name: str | None = None) -> Path:
    """``<workdir>/<stage>/<name>-<key>`` (name defaults to the preset)."""
    return Path(workdir) / stage / f"{name or cfg.preset}-{stage_key(cfg, stage)}"


@dataclass
class Manifest:
    stage: str
    key: str
    outputs: dict[str, dict[str, Any]]  # name -> {"path", "bytes", "sha256"}
    info: dict[str, Any]
    created: float
    upstream: dict[str, str]  # upstream stage folder -> sha256 of its manifest

    def path(self, name: str) -> Path:
        return Path(self.outputs[name]["path"])


def portable_path(path: str | Path, stage_folder: str | Path) -> str:
    """How a manifest records ``path``: relative to the stage folder when it lies in the same workdir (the
    folder's grandparent), so a workdir moved or copied elsewhere is still recognised; absolute otherwise."""
    path, folder = Path(path).absolute(), Path(stage_folder).absolute()
    workdir = folder.parent.parent
    if path == workdir or workdir in path.parents:
        return os.path.relpath(path, folder)
    return str(path)


def resolve_path(recorded: str, stage_folder: str | Path) -> Path:
    """The path a manifest's ``recorded`` entry names (:func:`portable_path`'s inverse)."""
    p = Path(recorded)
    return p if p.is_absolute() else Path(os.path.normpath(Path(stage_folder).absolute() / p))


def _describe(path: Path) -> dict[str, Any]:
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file())
        h = hashlib.sha256()
        total = 0
        for f in files:
            st = f.stat()
            total += st.st_size
            h.update(f"{f.relative_to(path)}:{st.st_size}".encode())
        return {"path": str(path), "bytes": total, "sha256": h.hexdigest(), "kind": "dir"}
    return {"path": str(path), "bytes": path.stat().st_size, "sha256": sha256_file(path), "kind": "file"}


def write_manifest(out_dir: str | Path, stage: str, key: str, outputs: dict[str, str | Path], info: dict[str, Any] | None = None,
                   upstream: Sequence[str | Path] = ()) -> Path:
    """Record that ``stage`` finished in ``out_dir`` with these outputs (files or folders).

    ``upstream`` lists the stage folders this one read; their manifests' checksums are
    recorded, so re-running an upstream stage invalidates this one.
    """
    out_dir = Path(out_dir)
    described = {}
    for name, p in outputs.items():
        p = Path(p)
        if not p.exists():
            raise StageError(f"stage {stage}: output {name!r} does not exist at {p}")
        described[name] = _describe(p) | {"path": portable_path(p, out_dir)}
    ups = {portable_path(u, out_dir): sha256_file(Path(u) / MANIFEST) for u in upstream if u is not None}
    doc = {"stage": stage, "key": key, "outputs": described, "upstream": ups, "info": info or {}, "created": time.time()}
    path = out_dir / MANIFEST
    atomic_write_text(path, json.dumps(doc, indent=1, default=str))
    return path


def read_manifest(out_dir: str | Path) -> Manifest:
    path = Path(out_dir) / MANIFEST
    try:
        doc = json.loads(path.read_text())
        outputs = {k: dict(v) | {"path": str(resolve_path(v["path"], out_dir))} for k, v in doc["outputs"].items()}
        upstream = {str(resolve_path(u, out_dir)): sha for u, sha in doc.get("upstream", {}).items()}
        return Manifest(doc["stage"], doc["key"], outputs, doc.get("info", {}), doc["created"], upstream)
    except FileNotFoundError as e:
        raise StageError(f"no stage manifest at {path}") from e
    except (json.JSONDecodeError, KeyError) as e:
        raise StageError(f"stage manifest {path} is corrupt: {e}") from e


def manifest_valid(out_dir: str | Path, key: str) -> bool:
    """True when ``out_dir`` holds a finished stage with this key and unchanged outputs."""
    try:
        m = read_manifest(out_dir)
    except StageError:
        return False
    if m.key != key:
        return False
    for desc in m.outputs.values():
        p = Path(desc["path"])
        if not p.exists():
            return False
        try:
            now = _describe(p)
        except OSError:
            return False
        if now["bytes"] != desc["bytes"] or now["sha256"] != desc["sha256"]:
            return False
    for up, sha in m.upstream.items():
        f = Path(up) / MANIFEST
        if not f.is_file() or sha256_file(f) != sha:
            return False
    return True


def cache_key_from_params(context: Any, parameters: dict[str, Any]) -> str:
    """Prefect ``cache_key_fn``: the stage key passed to every stage task."""
    # the workdir is in the key: a moved workdir's stages are found by their manifests (relative paths), and a
    # cached Prefect result, which holds the old folder's absolute path, is not returned for the new one
    where = hashlib.sha256(str(Path(parameters.get("workdir", "")).absolute()).encode()).hexdigest()[:8]
    return f"dnact-{parameters['stage']}-{parameters['key']}-{where}"


# ----------------------------------------------------------------------------- collect
def collect_tasks(cfg: DNActConfig) -> list[str]:
    """Every task whose demos a pipeline needs: the training tasks plus the pretraining tasks."""
    import envs

    tasks = list(cfg.demos.tasks) or envs.list_tasks()
    return list(dict.fromkeys([*tasks, *cfg.pretrain.tasks]))


def collect_unit(unit: dict[str, Any]) -> dict[str, Any]:
    """Collect one task's demos into the store ``unit["store"]`` (resumes what is there); optional
    ``seed_offset`` / ``demos_per_task`` override the config's (held-out units)."""
    from dnact_rl.data.collect import collect_demos
    from dnact_rl.runtime import keep_render_system_alive

    keep_render_system_alive()
    cfg = DNActConfig.from_json(unit["config_json"])
    return collect_demos(cfg, unit["store"], tasks=[unit["task"]], progress=unit.get("progress", True),
                         seed_offset=unit.get("seed_offset"), demos_per_task=unit.get("demos_per_task")).to_dict()


def collect_units(cfg: DNActConfig, out: str | Path) -> list[dict[str, Any]]:
    """The collect stage's units: every task of :func:`collect_tasks` into ``out/store``, and
    ``demos.holdout_per_task`` held-out demos of every training task from seeds
    ``demos.holdout_seed_offset + i`` into ``out/holdout`` (:data:`HOLDOUT`; training never reads it)."""
    import envs

    out = Path(out)
    units = [{"config_json": cfg.to_json(), "store": str(out / "store"), "task": t} for t in collect_tasks(cfg)]
    if cfg.demos.holdout_per_task > 0:
        units += [{"config_json": cfg.to_json(), "store": str(out / HOLDOUT), "task": t,
                   "seed_offset": int(cfg.demos.holdout_seed_offset), "demos_per_task": int(cfg.demos.holdout_per_task)}
                  for t in (list(cfg.demos.tasks) or envs.list_tasks())]
    return units


def collect_stage(cfg: DNActConfig, workdir: str | Path, run_units: RunUnits | None = None) -> Path:
    """Expert demos of :func:`collect_tasks` into ``<stage dir>/store`` and the held-out demos into
    ``<stage dir>/holdout`` (:func:`collect_units`); returns the stage folder."""
    key, out = stage_key(cfg, "collect"), stage_dir(workdir, cfg, "collect")
    if manifest_valid(out, key):
        return out
    reports = (run_units or run_units_locally(collect_unit))(collect_units(cfg, out))
    outputs = {"store": out / "store"}
    if cfg.demos.holdout_per_task > 0:
        outputs["holdout"] = out / HOLDOUT
    write_manifest(out, "collect", key, outputs, info={"reports": reports})
    return out


# ----------------------------------------------------------------------------- features
def features_stage(cfg: DNActConfig, workdir: str | Path, demos_dir: str | Path, progress: bool = True) -> Path:
    """2D features of every stored keyframe view into ``<stage dir>/cache``."""
    from storage.feature_cache import build_feature_cache

    key, out = stage_key(cfg, "features"), stage_dir(workdir, cfg, "features")
    if manifest_valid(out, key):
        return out
    cache = build_feature_cache(Path(demos_dir) / "store", out / "cache", cfg, progress=progress)
    write_manifest(out, "features", key, {"cache": cache}, info={"extractor": cfg.features.extractor}, upstream=[demos_dir])
    return out


# ----------------------------------------------------------------------------- pretrain
def pretrain_stage(cfg: DNActConfig, workdir: str | Path, demos_dir: str | Path, features_dir: str | Path,
                   logger: Any = None, progress: bool = True) -> Path:
    """The 3D encoder pre-trained by neural rendering; manifest output ``checkpoint``."""
    from dnact_rl.pretrain import pretrain_encoder

    key, out = stage_key(cfg, "pretrain"), stage_dir(workdir, cfg, "pretrain")
    if manifest_valid(out, key):
        return out
    result = pretrain_encoder(cfg, Path(demos_dir) / "store", Path(features_dir) / "cache", out / "run",
                              logger=logger, progress=progress)
    write_manifest(out, "pretrain", key, {"checkpoint": result.checkpoint}, info={"metrics": result.metrics},
                   upstream=[demos_dir, features_dir])
    return out


def log_pretrain_pictures(pretrain_dir: str | Path, logger: Any) -> None:
    """A pretrain stage's rendered views + feature PCA next to ground truth and its loss / PSNR curves,
    as ``pretrain`` artifacts of ``logger`` (nothing without one)."""
    if logger is not None:
        for png in sorted((Path(pretrain_dir) / "run").glob("*.png")):
            logger.log_artifact(png, "pretrain")


def headline_pictures(evaluate_dir: str | Path, pretrain_dir: str | Path | None = None) -> list[Path]:
    """What a run page should open first: an evaluate stage's success charts (``success_<kind>.png``) and the
    pretrain stage's rendered views (``run/views.png``), those that exist."""
    from dnact_rl.evaluation.runner import REPORTS

    found = [Path(evaluate_dir) / f"success_{kind}.png" for kind in REPORTS]
    if pretrain_dir is not None:
        found.append(Path(pretrain_dir) / "run" / "views.png")
    return [p for p in found if p.is_file()]


# ----------------------------------------------------------------------------- train
def train_stage(cfg: DNActConfig, workdir: str | Path, demos_dir: str | Path, pretrain_dir: str | Path | None,
                name: str = "dnact", logger: Any = None, progress: bool = True) -> Path:
    """The policy trained on the keyframe replay buffer; manifest outputs ``checkpoint`` and ``run``."""
    from dnact_rl.features.language import make_language_encoder
    from dnact_rl.train import train_policy, training_dataset

    key, out = stage_key(cfg, "train"), stage_dir(workdir, cfg, "train", name)
    if manifest_valid(out, key):
        return out
    encoder = None
    if cfg.variant.use_pretrained_encoder:
        if pretrain_dir is None:
            raise StageError("train: the config uses the pretrained encoder but no pretrain stage folder was given")
        from dnact_rl.pretrain import load_encoder

        encoder = load_encoder(read_manifest(pretrain_dir).path("checkpoint"))
    language = make_language_encoder(cfg.features)
    dataset = training_dataset(Path(demos_dir) / "store", cfg, language, progress=progress)
    result = train_policy(cfg, dataset, out / "run", encoder=encoder, logger=logger, resume=True, progress=progress)
    del dataset
    diag = diagnose_final(result.checkpoint, demos_dir, out / DIAGNOSE, language, logger=logger)
    write_manifest(out, "train", key, {"checkpoint": result.checkpoint, "diagnosis": diag.files["csv"]},
                   info={"metrics": result.metrics, "checkpoints": [portable_path(p, out) for p in result.checkpoints],
                         "parameter_counts": result.parameter_counts,
                         "diagnosis": [r for r in diag.rows if r["keyframe"] == "all"]},
                   upstream=[demos_dir] + ([pretrain_dir] if encoder is not None else []))
    return out


def diagnose_final(checkpoint: str | Path, demos_dir: str | Path, out_dir: str | Path, language_encoder: Any = None,
                   logger: Any = None) -> Any:
    """The offline diagnostic (:func:`dnact_rl.diagnose.diagnose_checkpoint`) of a trained checkpoint on the
    collect stage's training keyframes (``fit``) and held-out demos (``heldout``, when collected); CSV / PNG
    into ``out_dir``, metrics ``diag/...`` and the files to ``logger`` (the train stage's MLflow run)."""
    from dnact_rl.diagnose import diagnose_checkpoint

    splits = {"fit": Path(demos_dir) / "store"}
    if (Path(demos_dir) / HOLDOUT).is_dir():
        splits["heldout"] = Path(demos_dir) / HOLDOUT
    return diagnose_checkpoint(checkpoint, splits, language_encoder=language_encoder, out_dir=out_dir, logger=logger)


def train_checkpoints(train_dir: str | Path) -> list[Path]:
    """The checkpoints a finished train stage wrote, oldest first (the last is the final one)."""
    m = read_manifest(train_dir)
    cks = [resolve_path(p, train_dir) for p in m.info.get("checkpoints", [])] or [m.path("checkpoint")]
    missing = [p for p in cks if not p.exists()]
    if missing:
        raise StageError(f"train stage {train_dir}: checkpoints missing on disk: {[str(p) for p in missing]}")
    return cks


def policy_input_example(demos_dir: str | Path, cfg: DNActConfig, language_encoder: Any = None) -> dict[str, Any]:
    """A real observation for a logged policy model's signature and input example: the first keyframe
    of the first stored demo (held-out store first), batch of 1, as numpy arrays of the actor's inputs."""
    import torch

    from dnact_rl import keys
    from storage.demo_store import DemoStore

    demos_dir = Path(demos_dir)
    stores = [d for d in (demos_dir / HOLDOUT, demos_dir / "store", demos_dir) if (d / "STORE.json").is_file()]
    if not stores:
        raise StageError(f"no demo store under {demos_dir} to take an input example from")
    store = DemoStore(stores[0])
    ids = store.episode_ids()
    if not ids:
        raise StageError(f"the demo store {stores[0]} holds no episode")
    ep = store.load_episode(ids[0], bounds=cfg.env.bounds)
    kf = ep.keyframes[:1]
    if language_encoder is None:
        from dnact_rl.features.language import make_language_encoder

        language_encoder = make_language_encoder(cfg.features)
    lang = language_encoder([str(ep.meta["instruction"])]).detach().to(torch.float32)
    out = {k: kf[k].numpy() for k in (keys.POINT_MAP, keys.POINT_MASK, keys.RGB, keys.PROPRIO)}
    out[keys.LANG_EMB] = lang.numpy()
    return out


# ----------------------------------------------------------------------------- evaluate
def evaluate_stage(cfg: DNActConfig, workdir: str | Path, train_dirs: Mapping[int, str | Path] | str | Path, name: str = "dnact",
                   logger: Any = None, run_units: RunUnits | None = None,
                   inference_overrides: Mapping[str, Any] | None = None) -> Path:
    """The one evaluation protocol (:func:`dnact_rl.evaluation.run`) of a trained method, as a stage.

    ``train_dirs`` maps each training seed (:func:`~dnact_rl.evaluation.protocol.train_seeds`) to its
    train stage folder (a single folder means one policy for every evaluation seed); each folder's
    checkpoints (:func:`train_checkpoints`) are one policy. ``inference_overrides`` change only how the
    trained weights act (``dnact compare``'s "actions from diffusion"). Writes what
    :func:`dnact_rl.evaluation.run` writes and the manifest (outputs ``results`` = the final table's
    JSON, ``evaluation``), recording the train stages' manifests as upstream.
    """
    from dnact_rl.evaluation import PolicyRun, assign_seeds, run

    key, out = stage_key(cfg, "evaluate"), stage_dir(workdir, cfg, "evaluate", name)
    if manifest_valid(out, key):
        return out
    policies = {int(s): str(d) for s, d in train_dirs.items()} if isinstance(train_dirs, Mapping) else str(train_dirs)
    runs = [PolicyRun(d, tuple(str(c) for c in train_checkpoints(d)), tuple(seeds))
            for d, seeds in assign_seeds(cfg, policies).items()]
    dirs = [r.name for r in runs]
    ev = run(cfg, runs, out, name=name, logger=logger, run_units=run_units, inference_overrides=inference_overrides,
             fingerprint=",".join(sha256_file(Path(d) / MANIFEST) for d in dirs))
    write_manifest(out, "evaluate", key, {"results": ev.files["final"]["json"], "evaluation": out / "evaluation.json"},
                   info={"success_mean": ev.final.overall().mean, "best_success_mean": ev.best.overall().mean, **ev.extra()},
                   upstream=dirs)
    return out


# ----------------------------------------------------------------------------- running a stage
@dataclass(frozen=True)
class StageStatus:
    """Where a stage of a config writes and whether it is done (a valid manifest for its key)."""

    stage: str
    key: str
    folder: Path
    done: bool


@dataclass(frozen=True)
class StageRun:
    """The folder of a stage after :func:`run_stage`; ``ran`` is False when its output was reused."""

    stage: str
    key: str
    folder: Path
    ran: bool


def stage_status(cfg: DNActConfig, workdir: str | Path, stage: str, name: str | None = None) -> StageStatus:
    """The stage's key, folder (:func:`stage_dir`) and whether :func:`manifest_valid` holds there."""
    key, folder = stage_key(cfg, stage), stage_dir(workdir, cfg, stage, name)
    return StageStatus(stage, key, folder, manifest_valid(folder, key))


STAGE_FUNCTIONS: dict[str, Callable[..., Path]] = {"collect": collect_stage, "features": features_stage,
                                                    "pretrain": pretrain_stage, "train": train_stage,
                                                    "evaluate": evaluate_stage}
#: stages whose folder is named by the method (``name``), not the preset
NAMED_STAGES = ("train", "evaluate")
#: stages that log metrics and artifacts to a ``logger``
LOGGED_STAGES = ("pretrain", "train", "evaluate")


def run_stage(stage: str, cfg: DNActConfig, workdir: str | Path, *, name: str | None = None,
              tracking: Callable[[], ContextManager[Any]] | None = None,
              after: Callable[[Path, Any], None] | None = None, **inputs: Any) -> StageRun:
    """Run one stage, or reuse its output when its manifest is valid: the one way flows and ``dnact compare`` run stages.

    ``inputs`` are the stage function's arguments (:data:`STAGE_FUNCTIONS`: upstream folders, ``run_units``,
    ``progress`` ...). ``tracking()`` is entered only when the stage runs and yields the logger the stage
    writes to (e.g. a nested MLflow run); ``after(folder, logger)`` runs inside it once the stage finished.
    """
    if stage not in STAGE_FUNCTIONS:
        raise StageError(f"unknown stage {stage!r}; stages: {list(STAGES)}")
    kwargs = dict(inputs)
    if stage in NAMED_STAGES:
        name = kwargs["name"] = name or "dnact"  # the stage functions' default method name
    status = stage_status(cfg, workdir, stage, name if stage in NAMED_STAGES else None)
    if status.done:
        return StageRun(stage, status.key, status.folder, ran=False)
    with (tracking() if tracking is not None else contextlib.nullcontext()) as logger:
        if stage in LOGGED_STAGES:
            kwargs["logger"] = logger
        folder = Path(STAGE_FUNCTIONS[stage](cfg, workdir, **kwargs))
        if after is not None:
            after(folder, logger)
    return StageRun(stage, status.key, folder, ran=True)
