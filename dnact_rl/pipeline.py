"""The stage graph as data, and the one runner that walks it.

:data:`STAGES` is the pipeline, in order: each :class:`Stage` names the config sections its key hashes, the
upstream stages whose outputs it reads, its body and its outputs. ``collect`` records the training tasks' demos
(and the held-out ones); ``pretrain_collect`` the demos of pretraining tasks outside them (task-agnostic
pretraining, ``pretrain.tasks``), in a store of their own, so every method shares the training tasks' store;
``features`` and ``pretrain`` read the stores that hold the pretraining tasks; ``train`` runs once per training
seed; ``evaluate`` plays the trained policies by the one protocol and registers the best one.

:func:`plan_stages` turns a config into the calls a result needs (:class:`StageCall`: key, folder, inputs) and
decides, from their manifests and only there, which must run; :meth:`StagePlan.run` hands those to an executor —
:class:`LocalExecutor` (this process: ``dnact compare``) or the Prefect flows' (``flows.stages``: one task per
call) — which calls :func:`run_stage` for each: the body, then the manifest. :func:`run_stages` is both.

Keys. A stage's key hashes the config sections it reads, the keys of the upstream stages that apply to the
config, and for the collect stages the source of the code that makes the demos (:data:`DEMO_CODE` and each
collected task's module, :func:`demo_code_hash`); so a changed config re-runs exactly the stages it affects
(a new ``train.lr`` re-runs train and evaluate, a new ``features.extractor`` features, pretrain, train and
evaluate), and demos recorded by an older expert are never reused after its code changes.

Manifests: the one cache. A stage writes into ``<workdir>/<stage>/<name>-<key>/`` (``name`` = the preset, or the
method for train and evaluate) and finishes with ``stage.json`` (atomically), listing its outputs with sizes and
checksums and its upstream stages' manifests, all by paths relative to the folder. A stage is done when that
manifest names its key and every output and upstream manifest is unchanged; a done stage is reused without looking
at its inputs, in the run folder or in a copy of it moved anywhere. Prefect's task cache is not used.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from dnact_rl.config import DNActConfig
from dnact_rl.errors import DNActError
from dnact_rl.evaluation.protocol import default_tasks, seed_config, train_seeds
from dnact_rl.runtime import RunUnits, default_workers, run_units_in_processes
from storage.atomic import atomic_write_text, sha256_file

log = logging.getLogger(__name__)

MANIFEST = "stage.json"
#: the collect stage's sub-folder of held-out demos (``demos.holdout_*``): read by the diagnostic, never by training
HOLDOUT = "holdout"
#: the train stage's sub-folder of the offline diagnostic's CSV / PNG (:mod:`dnact_rl.diagnose`)
DIAGNOSE = "diagnose"
#: registered-model alias of a method's newest best-on-validation policy: ``models:/dnact-policy@champion``
CHAMPION = "champion"
#: what a registered policy model loads its checkpoint with (stored in the model, so the package's stable path)
POLICY_LOADER = "dnact_rl.train:load_policy"

#: Modules whose code makes the stored demos, besides each collected task's own module (:func:`demo_code_hash`).
DEMO_CODE = ("envs.base", "envs.simulator", "envs.planner", "envs.observation", "envs.cameras", "envs.tasks._builders",
             "dnact_rl.data.collect", "dnact_rl.data.keyframes", "dnact_rl.actions")


class StageError(DNActError, RuntimeError):
    """A stage's output is missing or inconsistent, or a stage is asked for that the config has not; the message says which."""


# ----------------------------------------------------------------------------- the graph
@dataclass(frozen=True)
class StageOutput:
    """What a stage body made: its outputs (files or folders, by :attr:`Stage.outputs` name) and a record for the manifest."""

    outputs: dict[str, Path]
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StageContext:
    """How a call runs: the logger it writes to (logged stages, when tracked), its units' runner, progress bars."""

    logger: Any = None
    run_units: RunUnits | None = None
    progress: bool = False


@dataclass(frozen=True)
class Stage:
    """One node of the stage graph.

    ``sections``: the config sections its key hashes (beyond its upstream stages' keys). ``upstream``: the stages
    whose outputs it reads, where they apply. ``run(call, context)``: its body. ``outputs``: the names its manifest
    may list. ``named``: its folder is named by the method (:func:`method_name`), not the preset. ``logged``: it
    runs in a tracking run of its own (``stage`` or ``stage/seed<s>``) and logs there. ``per_seed``: one call per
    training seed (:func:`~dnact_rl.evaluation.protocol.train_seeds`). ``acts``: it plays trained policies, so
    inference-only overrides apply to it. ``applies(cfg)``: whether a config has the stage. ``config(cfg)``: the
    config it runs with, when not the method's. ``code(cfg)``: a hash of the code that makes its outputs.
    ``unit`` / ``workers(cfg)``: the work unit its body fans out, and over how many local processes. ``after(call,
    logger)``: what runs in its tracking run once its manifest is written.
    """

    name: str
    sections: tuple[str, ...]
    upstream: tuple[str, ...]
    run: Callable[[StageCall, StageContext], StageOutput]
    outputs: tuple[str, ...]
    named: bool = False
    logged: bool = False
    per_seed: bool = False
    acts: bool = False
    applies: Callable[[DNActConfig], bool] = lambda cfg: True
    config: Callable[[DNActConfig], DNActConfig] | None = None
    code: Callable[[DNActConfig], str] | None = None
    unit: Callable[[dict[str, Any]], Any] | None = None
    workers: Callable[[DNActConfig], int] = lambda cfg: 1
    after: Callable[[StageCall, Any], Any] | None = None


@dataclass(frozen=True)
class StageCall:
    """One stage of one config, resolved: the config it runs with, its key and folder, and its inputs (upstream
    stage → folder; a per-seed stage's → ``{seed: folder}``). ``to_dict`` / ``from_dict``: as a Prefect task gets it."""

    stage: str
    cfg: DNActConfig
    key: str
    folder: Path
    inputs: Mapping[str, Path | Mapping[int, Path]]
    seed: int | None = None
    inference_overrides: Mapping[str, Any] = field(default_factory=dict)

    @property
    def run_name(self) -> str:
        """``stage``, or ``stage/seed<s>`` for a per-seed stage: its tracking run's and Prefect task run's name."""
        return self.stage if self.seed is None else f"{self.stage}/seed{self.seed}"

    def upstream_folders(self) -> list[Path]:
        return [p for f in self.inputs.values() for p in (f.values() if isinstance(f, Mapping) else [f])]

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "config_json": self.cfg.to_json(), "key": self.key, "folder": str(self.folder),
                "inputs": {u: {str(s): str(p) for s, p in f.items()} if isinstance(f, Mapping) else str(f)
                           for u, f in self.inputs.items()},
                "seed": self.seed, "inference_overrides": dict(self.inference_overrides)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StageCall:
        inputs = {u: {int(s): Path(p) for s, p in f.items()} if isinstance(f, Mapping) else Path(f)
                  for u, f in d["inputs"].items()}
        return cls(d["stage"], DNActConfig.from_json(d["config_json"]), d["key"], Path(d["folder"]), inputs,
                   d.get("seed"), dict(d.get("inference_overrides") or {}))


def stage(name: str) -> Stage:
    """The stage of :data:`STAGES` called ``name``."""
    for s in STAGES:
        if s.name == name:
            return s
    raise StageError(f"unknown stage {name!r}; stages: {[s.name for s in STAGES]}")


def stage_key(cfg: DNActConfig, name: str) -> str:
    """Hash of the stage's config sections chained with the keys of its upstream stages that apply to ``cfg``."""
    st = stage(name)
    if not st.applies(cfg):
        raise StageError(f"the config has no {name} stage (e.g. learning from scratch pretrains nothing)")
    own = st.config(cfg) if st.config is not None else cfg
    parts: dict[str, Any] = {"stage": name, "sections": own.section_hash(*st.sections),
                             "upstream": {u: stage_key(cfg, u) for u in st.upstream if stage(u).applies(cfg)}}
    if st.code is not None:
        parts["code"] = st.code(own)
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:12]


def stage_dir(workdir: str | Path, cfg: DNActConfig, name: str) -> Path:
    """``<workdir>/<stage>/<name>-<key>``: ``name`` is the method (:func:`method_name`) for a named stage, else the preset."""
    st = stage(name)
    label = method_name(cfg) if st.named else cfg.preset
    return Path(workdir) / name / f"{label}-{stage_key(cfg, name)}"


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
    """A readable name for the method a config trains (train/evaluate folders, MLflow run and model names)."""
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


def registered_model_name(cfg: DNActConfig) -> str:
    """The registered model a method's policy goes to: ``tracking.model_name`` for DNAct, ``<model_name>-<method>`` else."""
    name = method_name(cfg)
    return cfg.tracking.model_name if name == "dnact" else f"{cfg.tracking.model_name}-{name}"


# ----------------------------------------------------------------------------- manifests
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


def write_manifest(out_dir: str | Path, stage: str, key: str, outputs: Mapping[str, str | Path], info: dict[str, Any] | None = None,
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


def upstream_folder(folder: str | Path, name: str) -> Path | None:
    """The folder of the ``name`` stage that the finished stage in ``folder`` read (from its manifest), if any."""
    for up in read_manifest(folder).upstream:
        with contextlib.suppress(StageError):
            if read_manifest(up).stage == name:
                return Path(up)
    return None


# ----------------------------------------------------------------------------- collect
def pretrain_only_tasks(cfg: DNActConfig) -> tuple[str, ...]:
    """The pretraining tasks (``pretrain.tasks``) that are not training tasks: the ``pretrain_collect`` stage's."""
    training = set(default_tasks(cfg))
    return tuple(t for t in cfg.pretrain.tasks if t not in training)


def pretrain_demos_config(cfg: DNActConfig) -> DNActConfig:
    """The config the ``pretrain_collect`` stage collects with: the pretraining-only tasks, ``pretrain.demos_per_task``
    demos each (0: ``demos.demos_per_task``), no held-out demos."""
    per_task = int(cfg.pretrain.demos_per_task) or int(cfg.demos.demos_per_task)
    return cfg.replace(**{"demos.tasks": pretrain_only_tasks(cfg), "demos.holdout_per_task": 0, "demos.demos_per_task": per_task})


def _pretrains(cfg: DNActConfig) -> bool:
    return bool(cfg.variant.use_pretrained_encoder)


def _pretrains_on_other_tasks(cfg: DNActConfig) -> bool:
    return _pretrains(cfg) and bool(pretrain_only_tasks(cfg))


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
    """A collect stage's units: every task of ``demos.tasks`` (empty = the suite) into ``out/store``, and
    ``demos.holdout_per_task`` held-out demos of each from seeds ``demos.holdout_seed_offset + i`` into
    ``out/holdout`` (:data:`HOLDOUT`; training never reads it)."""
    out = Path(out)
    tasks = default_tasks(cfg)
    units = [{"config_json": cfg.to_json(), "store": str(out / "store"), "task": t} for t in tasks]
    if cfg.demos.holdout_per_task > 0:
        units += [{"config_json": cfg.to_json(), "store": str(out / HOLDOUT), "task": t,
                   "seed_offset": int(cfg.demos.holdout_seed_offset), "demos_per_task": int(cfg.demos.holdout_per_task)}
                  for t in tasks]
    return units


def collect_stage(call: StageCall, ctx: StageContext) -> StageOutput:
    """Expert demos of the call's tasks into ``store/`` and the held-out demos into ``holdout/`` (:func:`collect_units`)."""
    run_units = ctx.run_units or run_units_in_processes(collect_unit, 1)
    reports = run_units(collect_units(call.cfg, call.folder))
    outputs = {"store": call.folder / "store"}
    if call.cfg.demos.holdout_per_task > 0:
        outputs["holdout"] = call.folder / HOLDOUT
    return StageOutput(outputs, {"reports": reports})


# ----------------------------------------------------------------------------- features
def pretrain_stores(call: StageCall) -> list[Path]:
    """The demo stores pretraining reads: the training tasks' store when a pretraining task is among them (or
    ``pretrain.tasks`` is empty: pretrain on the training tasks), and the pretraining-only tasks' store."""
    cfg, stores = call.cfg, []
    if "collect" in call.inputs and (not cfg.pretrain.tasks or set(cfg.pretrain.tasks) & set(default_tasks(cfg))):
        stores.append(Path(call.inputs["collect"]) / "store")
    if "pretrain_collect" in call.inputs:
        stores.append(Path(call.inputs["pretrain_collect"]) / "store")
    if not stores:
        raise StageError(f"{call.stage}: no demo store holds the pretraining tasks {list(cfg.pretrain.tasks)}")
    return stores


def features_stage(call: StageCall, ctx: StageContext) -> StageOutput:
    """2D features of every keyframe view of the stores pretraining reads (:func:`pretrain_stores`) into ``cache/``."""
    from dnact_rl.features.cache import build_feature_cache

    cache = build_feature_cache(pretrain_stores(call), call.folder / "cache", call.cfg, progress=ctx.progress)
    return StageOutput({"cache": cache}, {"extractor": call.cfg.features.extractor})


# ----------------------------------------------------------------------------- pretrain
def pretrain_stage(call: StageCall, ctx: StageContext) -> StageOutput:
    """The 3D encoder pre-trained by neural rendering on :func:`pretrain_stores`; output ``checkpoint``."""
    from dnact_rl.pretrain import pretrain_encoder

    result = pretrain_encoder(call.cfg, pretrain_stores(call), Path(call.inputs["features"]) / "cache", call.folder / "run",
                              logger=ctx.logger, progress=ctx.progress)
    return StageOutput({"checkpoint": result.checkpoint}, {"metrics": result.metrics})


def log_pretrain_pictures(pretrain_dir: str | Path, logger: Any) -> None:
    """A pretrain stage's rendered views + feature PCA next to ground truth and its loss / PSNR curves,
    as ``pretrain`` artifacts of ``logger`` (nothing without one)."""
    if logger is not None:
        for png in sorted((Path(pretrain_dir) / "run").glob("*.png")):
            logger.log_artifact(png, "pretrain")


def _after_pretrain(call: StageCall, logger: Any) -> None:
    log_pretrain_pictures(call.folder, logger)


def headline_pictures(evaluate_dir: str | Path, pretrain_dir: str | Path | None = None) -> list[Path]:
    """What a run page should open first: an evaluate stage's success charts (``success_<kind>.png``) and the
    pretrain stage's rendered views (``run/views.png``), those that exist."""
    from dnact_rl.evaluation.runner import REPORTS

    found = [Path(evaluate_dir) / f"success_{kind}.png" for kind in REPORTS]
    if pretrain_dir is not None:
        found.append(Path(pretrain_dir) / "run" / "views.png")
    return [p for p in found if p.is_file()]


# ----------------------------------------------------------------------------- train
def train_stage(call: StageCall, ctx: StageContext) -> StageOutput:
    """The policy of one training seed trained on the collect stage's keyframes (with the pretrained encoder, when
    the config has one); outputs ``checkpoint`` and ``diagnosis`` (:func:`diagnose_final`)."""
    from dnact_rl.features.language import make_language_encoder
    from dnact_rl.train import train_policy, training_dataset

    cfg, out, demos_dir = call.cfg, call.folder, Path(call.inputs["collect"])
    encoder = None
    if cfg.variant.use_pretrained_encoder:
        from dnact_rl.pretrain import load_encoder

        encoder = load_encoder(read_manifest(call.inputs["pretrain"]).path("checkpoint"))
    language = make_language_encoder(cfg.features)
    dataset = training_dataset(demos_dir / "store", cfg, language, progress=ctx.progress)
    result = train_policy(cfg, dataset, out / "run", encoder=encoder, logger=ctx.logger, resume=True, progress=ctx.progress)
    del dataset
    diag = diagnose_final(result.checkpoint, demos_dir, out / DIAGNOSE, language, logger=ctx.logger)
    return StageOutput({"checkpoint": result.checkpoint, "diagnosis": diag.files["csv"]},
                       {"metrics": result.metrics, "checkpoints": [portable_path(p, out) for p in result.checkpoints],
                        "parameter_counts": result.parameter_counts,
                        "diagnosis": [r for r in diag.rows if r["keyframe"] == "all"]})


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
def evaluation_unit(unit: dict[str, Any]) -> str:
    """One evaluation unit (:func:`dnact_rl.evaluation.eval_unit`: a checkpoint × task × split); the JSON path."""
    from dnact_rl.evaluation import eval_unit

    return eval_unit(unit)


def evaluation_workers(cfg: DNActConfig) -> int:
    """Processes for evaluation units (:func:`dnact_rl.evaluation.eval_workers`)."""
    from dnact_rl.evaluation import eval_workers

    return eval_workers(cfg)


def evaluate_stage(call: StageCall, ctx: StageContext) -> StageOutput:
    """The one evaluation protocol (:func:`dnact_rl.evaluation.run`) of a trained method, as a stage.

    The call's ``train`` input maps each training seed (:func:`~dnact_rl.evaluation.protocol.train_seeds`) to its
    train stage folder; each folder's checkpoints (:func:`train_checkpoints`) are one policy. The call's
    ``inference_overrides`` change only how the trained weights act (``dnact compare``'s "actions from
    diffusion"). Outputs ``results`` (the final table's JSON) and ``evaluation``.
    """
    from dnact_rl.evaluation import PolicyRun, assign_seeds, run

    cfg, out = call.cfg, call.folder
    train_dirs = call.inputs["train"]
    policies = {int(s): str(d) for s, d in train_dirs.items()} if isinstance(train_dirs, Mapping) else str(train_dirs)
    runs = [PolicyRun(d, tuple(str(c) for c in train_checkpoints(d)), tuple(seeds))
            for d, seeds in assign_seeds(cfg, policies).items()]
    ev = run(cfg, runs, out, name=method_name(cfg), logger=ctx.logger, run_units=ctx.run_units,
             inference_overrides=call.inference_overrides,
             fingerprint=",".join(sha256_file(Path(r.name) / MANIFEST) for r in runs))
    return StageOutput({"results": ev.files["final"]["json"], "evaluation": out / "evaluation.json"},
                       {"success_mean": ev.final.overall().mean, "best_success_mean": ev.best.overall().mean, **ev.extra()})


def register_policy(call: StageCall, tracker: Any) -> str | None:
    """Register an evaluate stage's best-on-validation policy (of its first training seed) as
    :func:`registered_model_name` with alias :data:`CHAMPION`, a real observation as its input example; returns
    the version. The one registration, whichever executor ran the stage. Nothing when ``tracking.register_model``
    is off, or for inference-only overrides (those act with another method's weights, registered by it)."""
    if not call.cfg.tracking.register_model or call.inference_overrides:
        return None
    from dnact_rl.evaluation import Evaluation

    ev = Evaluation.load(call.folder)
    first = min(ev.seeds, key=lambda policy: min(ev.seeds[policy]))
    demos_dir = upstream_folder(first, "collect")
    example = policy_input_example(demos_dir, call.cfg) if demos_dir is not None else None
    name = registered_model_name(call.cfg)
    info = tracker.log_policy_model(ev.best_checkpoints[first], registered_model_name=name, loader=POLICY_LOADER,
                                    input_example=example)
    version = getattr(info, "registered_model_version", None)
    if version is None:
        return None
    tracker.set_model_alias(name, CHAMPION, version)
    return str(version)


# ----------------------------------------------------------------------------- the stage table
#: The pipeline, in the order its stages run (each after its upstream stages): the one place it is written.
STAGES: tuple[Stage, ...] = (
    Stage("collect", ("env", "demos"), (), collect_stage, ("store", HOLDOUT),
          code=lambda cfg: demo_code_hash(default_tasks(cfg)), unit=collect_unit, workers=lambda cfg: default_workers()),
    Stage("pretrain_collect", ("env", "demos"), (), collect_stage, ("store",),
          applies=_pretrains_on_other_tasks, config=pretrain_demos_config,
          code=lambda cfg: demo_code_hash(default_tasks(cfg)), unit=collect_unit, workers=lambda cfg: default_workers()),
    Stage("features", ("features",), ("collect", "pretrain_collect"), features_stage, ("cache",), applies=_pretrains),
    Stage("pretrain", ("voxel", "encoder", "render", "pretrain"), ("collect", "pretrain_collect", "features"),
          pretrain_stage, ("checkpoint",), logged=True, applies=_pretrains, after=_after_pretrain),
    Stage("train", ("pointnext", "fusion", "diffusion", "policy", "loss", "variant", "train"), ("collect", "pretrain"),
          train_stage, ("checkpoint", "diagnosis"), named=True, logged=True, per_seed=True),
    Stage("evaluate", ("eval",), ("train",), evaluate_stage, ("results", "evaluation"), named=True, logged=True,
          acts=True, unit=evaluation_unit, workers=evaluation_workers, after=register_policy),
)


def method_stage_keys(cfg: DNActConfig, inference_overrides: Mapping[str, Any] | None = None) -> dict[str, str | None]:
    """Every stage's key for a method's config (its own ``train.seed``; None where the config has no such stage)."""
    acting = cfg.replace(**dict(inference_overrides)) if inference_overrides else cfg
    out: dict[str, str | None] = {}
    for st in STAGES:
        c = acting if st.acts else cfg
        out[st.name] = stage_key(c, st.name) if st.applies(c) else None
    return out


# ----------------------------------------------------------------------------- the runner
def run_stage(call: StageCall, *, logger: Any = None, run_units: RunUnits | None = None, progress: bool = False) -> Path:
    """Run one stage call: its body, then its manifest (outputs and upstream manifests), then, with a ``logger``,
    its ``after`` step (the pretrain pictures, the policy's registration). What every executor calls; whether
    the call must run at all was decided by :func:`plan_stages`."""
    st = stage(call.stage)
    call.folder.mkdir(parents=True, exist_ok=True)
    made = st.run(call, StageContext(logger=logger if st.logged else None, run_units=run_units, progress=progress))
    unknown = set(made.outputs) - set(st.outputs)
    if unknown:
        raise StageError(f"stage {call.stage} made outputs {sorted(unknown)} it does not declare; declared: {list(st.outputs)}")
    write_manifest(call.folder, call.stage, call.key, made.outputs, info=made.info, upstream=call.upstream_folders())
    if st.after is not None and logger is not None:
        st.after(call, logger)
    return call.folder


class Executor(Protocol):
    """Runs a batch of independent stage calls (the train stage's seeds, or one call), each with :func:`run_stage`."""

    def __call__(self, calls: Sequence[StageCall]) -> None: ...


@contextlib.contextmanager
def stage_tracking(tracker: Any, call: StageCall) -> Iterator[Any]:
    """The logger a call writes to: for a logged stage, a run named :attr:`StageCall.run_name` nested in the
    tracker's current run, with the call's config; None without a tracker or for an unlogged stage."""
    if tracker is None or not stage(call.stage).logged:
        yield None
        return
    with tracker.stage_run(call.run_name):
        tracker.log_config(call.cfg)
        yield tracker


@dataclass
class LocalExecutor:
    """Runs calls one after another in this process, their units in ``workers`` local processes (default: each
    stage's :attr:`Stage.workers`; 1 = in this process); logged stages nest a run in ``tracker``'s current one."""

    tracker: Any = None
    progress: bool = False
    workers: int | None = None

    def __call__(self, calls: Sequence[StageCall]) -> None:
        for call in calls:
            st = stage(call.stage)
            units = None
            if st.unit is not None:
                workers = self.workers if self.workers is not None else st.workers(call.cfg)
                units = run_units_in_processes(st.unit, workers, progress=self.progress, desc=f"{call.run_name} units")
            with stage_tracking(self.tracker, call) as logger:
                run_stage(call, logger=logger, run_units=units, progress=self.progress)


@dataclass
class StagePlan:
    """The stage calls of a config (:func:`plan_stages`) and those of them that must run."""

    calls: list[StageCall]
    pending: list[StageCall]
    folders: dict[str, Path | dict[int, Path]]

    def run(self, executor: Executor | None = None) -> list[StageCall]:
        """Run the pending calls, stage by stage in :data:`STAGES` order, a stage's calls as one batch; returns them."""
        executor = executor if executor is not None else LocalExecutor()
        for st in STAGES:
            batch = [c for c in self.pending if c.stage == st.name]
            if batch:
                executor(batch)
        return list(self.pending)


def _given_folders(given: Mapping[str, Any]) -> dict[str, Path | dict[int, Path]]:
    out: dict[str, Path | dict[int, Path]] = {}
    for name, f in given.items():
        if f is None:
            continue
        stage(name)  # a known stage
        out[name] = {int(s): Path(p).absolute() for s, p in f.items()} if isinstance(f, Mapping) else Path(f).absolute()
    return out


def stage_calls(cfg: DNActConfig, workdir: str | Path, *, given: Mapping[str, Any] | None = None,
                inference_overrides: Mapping[str, Any] | None = None) -> dict[str, list[StageCall]]:
    """Every stage call of a method's config, by stage in :data:`STAGES` order (keys and folders, nothing read).

    ``given``: stage → folder (per-seed: ``{seed: folder}``) of outputs made elsewhere, used as they are and not
    called. ``inference_overrides``: applied to the stages that act (:attr:`Stage.acts`).
    """
    workdir = Path(workdir).absolute()
    folders = _given_folders(given or {})
    overrides = dict(inference_overrides or {})
    acting = cfg.replace(**overrides) if overrides else cfg
    calls: dict[str, list[StageCall]] = {}
    for st in STAGES:
        base = acting if st.acts else cfg
        if not st.applies(base):
            if st.name in folders:
                raise StageError(f"a {st.name} folder was given, but the config has no {st.name} stage")
            continue
        if st.name in folders:
            continue
        inputs = {u: folders[u] for u in st.upstream if u in folders}
        variants = [(s, seed_config(base, s)) for s in train_seeds(base)] if st.per_seed else [(None, base)]
        made = [StageCall(st.name, st.config(c) if st.config is not None else c, stage_key(c, st.name),
                          stage_dir(workdir, c, st.name), inputs, seed, overrides if st.acts else {})
                for seed, c in variants]
        calls[st.name] = made
        folders[st.name] = {c.seed: c.folder for c in made} if st.per_seed else made[0].folder
    return calls


def plan_stages(cfg: DNActConfig, workdir: str | Path, *, targets: Sequence[str] | None = None,
                given: Mapping[str, Any] | None = None, inference_overrides: Mapping[str, Any] | None = None) -> StagePlan:
    """The calls that make ``targets`` (default: the last stage; targets the config has not are skipped), and which
    of them must run.

    A call runs when its manifest is not valid (:func:`manifest_valid`, checked once per call, here) or when an
    upstream call it reads runs; a valid call is reused without looking further up, so a finished evaluation is
    reused even where an input it was made from has since gone. ``given`` and ``inference_overrides``: as
    :func:`stage_calls`.
    """
    calls = stage_calls(cfg, workdir, given=given, inference_overrides=inference_overrides)
    order = [c for st in STAGES for c in calls.get(st.name, [])]
    ids = {(c.stage, c.seed): c for c in order}
    ups = {(c.stage, c.seed): [(u.stage, u.seed) for name in stage(c.stage).upstream for u in calls.get(name, [])]
           for c in order}
    wanted = targets if targets is not None else (STAGES[-1].name,)
    for name in wanted:
        stage(name)
    needed = {(c.stage, c.seed) for name in wanted for c in calls.get(name, [])}
    valid: dict[tuple[str, int | None], bool] = {}
    running: set[tuple[str, int | None]] = set()
    changed = True
    while changed:  # until no call is added: a call that runs needs its upstream calls, which may run in turn
        changed = False
        for cid in ids:
            if cid not in needed or cid in running:
                continue
            if cid not in valid:
                valid[cid] = manifest_valid(ids[cid].folder, ids[cid].key)
            if not valid[cid] or any(u in running for u in ups[cid]):
                running.add(cid)
                needed.update(ups[cid])
                changed = True
    pending = [c for cid, c in ids.items() if cid in running]
    for cid, c in ids.items():
        if cid in needed:
            log.info("stage %s: %s (%s)", c.run_name, "runs" if cid in running else "done, reused", c.folder)
    folders: dict[str, Path | dict[int, Path]] = _given_folders(given or {})
    for name, cs in calls.items():
        folders[name] = {c.seed: c.folder for c in cs} if stage(name).per_seed else cs[0].folder
    return StagePlan(calls=order, pending=pending, folders=folders)


def run_stages(cfg: DNActConfig, workdir: str | Path, *, targets: Sequence[str] | None = None,
               given: Mapping[str, Any] | None = None, inference_overrides: Mapping[str, Any] | None = None,
               executor: Executor | None = None) -> StagePlan:
    """:func:`plan_stages`, then :meth:`StagePlan.run` on ``executor`` (default :class:`LocalExecutor`): the one
    runner, which the Prefect flows and ``dnact compare`` both call."""
    plan = plan_stages(cfg, workdir, targets=targets, given=given, inference_overrides=inference_overrides)
    plan.run(executor)
    return plan
