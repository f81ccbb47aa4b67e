"""Pipeline stages as library functions: keys, output folders, manifests, and the stage runners.

The Prefect flows (``flows/``) and :mod:`dnact_rl.compare` both drive the pipeline through
the ``*_stage`` functions here, so there is one way to run a stage and one notion of a
stage being done.

Each stage's cache key is a hash of the config sections it reads plus the key of the
stage before it, so a changed config re-runs exactly the stages it affects (a new
``train.lr`` re-runs train and evaluate, a new ``features.extractor`` re-runs features,
pretrain, train and evaluate). Each stage writes into ``<workdir>/<stage>/<name>-<key>/``
and finishes by writing ``stage.json`` (atomically) listing its outputs with sizes and
checksums. A stage counts as done only when that manifest exists, names the same key
and every listed output is present and unchanged; otherwise it runs again. The Prefect
tasks use the same key as their ``cache_key_fn`` with persisted results, and the flows
pass ``refresh_cache=True`` when a manifest is invalid, so Prefect's cache can never hand
back a path whose files are gone or corrupt.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from dnact_rl.config import DNActConfig
from storage.atomic import atomic_write_text, sha256_file

MANIFEST = "stage.json"
#: the collect stage's sub-folder of held-out demos (``demos.holdout_*``): read by the diagnostic, never by training
HOLDOUT = "holdout"
#: the train stage's sub-folder of the offline diagnostic's CSV / PNG (:mod:`dnact_rl.diagnose`)
DIAGNOSE = "diagnose"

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


class StageError(RuntimeError):
    """A stage's output is missing or inconsistent; the message names the path."""


def stage_key(cfg: DNActConfig, stage: str) -> str:
    """Hash of ``stage``'s config sections chained with its upstream stages' keys."""
    if stage not in STAGE_SECTIONS:
        raise StageError(f"unknown stage {stage!r}; stages: {list(STAGES)}")
    up = UPSTREAM[stage]
    parts = {"stage": stage, "sections": cfg.section_hash(*STAGE_SECTIONS[stage]), "upstream": stage_key(cfg, up) if up else None}
    if stage in ("collect", "pretrain"):  # the store also holds the pretraining tasks' demos
        parts["pretrain_tasks"] = list(cfg.pretrain.tasks)
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:12]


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
        described[name] = _describe(p)
    ups = {str(Path(u)): sha256_file(Path(u) / MANIFEST) for u in upstream if u is not None}
    doc = {"stage": stage, "key": key, "outputs": described, "upstream": ups, "info": info or {}, "created": time.time()}
    path = out_dir / MANIFEST
    atomic_write_text(path, json.dumps(doc, indent=1, default=str))
    return path


def read_manifest(out_dir: str | Path) -> Manifest:
    path = Path(out_dir) / MANIFEST
    try:
        doc = json.loads(path.read_text())
        return Manifest(doc["stage"], doc["key"], doc["outputs"], doc.get("info", {}), doc["created"], doc.get("upstream", {}))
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
    return f"dnact-{parameters['stage']}-{parameters['key']}"


RunUnits = Callable[[list[dict[str, Any]]], list[Any]]


def run_units_locally(fn: Callable[[dict[str, Any]], Any]) -> RunUnits:
    """A ``run_units`` that calls ``fn`` on each unit in turn."""
    return lambda units: [fn(u) for u in units]


def _init_unit_worker() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core: its own threads would only contend


def run_units_in_processes(fn: Callable[[dict[str, Any]], Any], workers: int, progress: bool = False,
                           desc: str = "units") -> RunUnits:
    """A ``run_units`` that fans ``fn`` (a module-level function) over ``workers`` spawned processes.

    Rollouts hold the GIL and SAPIEN is not thread-safe (evaluation serialises them under a lock),
    so on one machine processes are what runs units side by side; results keep the units' order.
    ``workers <= 1`` or a single unit runs in this process.
    """
    def run(units: list[dict[str, Any]]) -> list[Any]:
        if workers <= 1 or len(units) <= 1:
            return [fn(u) for u in units]
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from tqdm.auto import tqdm

        results: list[Any] = [None] * len(units)
        ctx = multiprocessing.get_context("spawn")  # fork after torch / SAPIEN initialisation is unsafe
        with ProcessPoolExecutor(max_workers=min(workers, len(units)), mp_context=ctx, initializer=_init_unit_worker) as pool:
            futures = {pool.submit(fn, u): i for i, u in enumerate(units)}
            with tqdm(total=len(units), desc=desc, unit="unit", disable=not progress) as bar:
                for f in as_completed(futures):
                    results[futures[f]] = f.result()
                    bar.update(1)
        return results
    return run


def default_workers() -> int:
    """One worker per CPU core, at most 4: the default fan-out of units on one machine."""
    import os

    return max(1, min(4, os.cpu_count() or 1))


def eval_workers(cfg: DNActConfig) -> int:
    """Processes for evaluation units: ``eval.workers``, or :func:`default_workers` when 0."""
    return int(cfg.eval.workers) or default_workers()


def _log(logger: Any, **metrics: float) -> None:
    if logger is not None:
        logger.log_metrics(metrics)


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
                   info={"metrics": result.metrics, "checkpoints": [str(p) for p in result.checkpoints],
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
    cks = [Path(p) for p in m.info.get("checkpoints", [])] or [m.path("checkpoint")]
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
def eval_unit(unit: dict[str, Any]) -> str:
    """Evaluate one checkpoint on one task, split and seed set; writes and returns an EvalResult JSON path."""
    from dnact_rl.evaluate import evaluate_policy
    from dnact_rl.train import load_policy

    from dnact_rl.runtime import keep_render_system_alive

    out = Path(unit["out"])
    if out.exists():
        return str(out)  # units are deterministic; a finished one is reused
    keep_render_system_alive()
    cfg = DNActConfig.from_json(unit["config_json"])
    actor, _ = load_policy(unit["checkpoint"])
    res = evaluate_policy(actor, cfg, [unit["task"]], unit["split"], seeds=unit.get("seeds"), checkpoint=unit["checkpoint"],
                          frames_dir=unit.get("frames_dir"), progress=unit.get("progress", False))
    res.save(out)
    return str(out)


def _units(cfg: DNActConfig, checkpoint: Path, tasks: Sequence[str], split: str, seeds: Sequence[int], folder: Path,
           frames_dir: Path | None = None) -> list[dict[str, Any]]:
    """One unit per (checkpoint, task): all of a run's seeds in one env (building a simulator is the costly part)."""
    from dnact_rl.evaluate import checkpoint_step

    step = checkpoint_step(checkpoint)
    tag = f"{checkpoint.parent.parent.parent.name}-step{step}" if step is not None else checkpoint.name
    seeds = [int(s) for s in seeds]
    stag = "-".join(map(str, seeds))
    return [{"config_json": cfg.to_json(), "checkpoint": str(checkpoint), "task": t, "split": split, "seeds": seeds,
             "out": str(folder / f"{split}-{tag}-{t}-seeds{stag}.json"),
             "frames_dir": str(frames_dir) if frames_dir else None}
            for t in tasks]


def train_seeds(cfg: DNActConfig) -> list[int]:
    """Training seeds of a method: one policy per evaluation seed when ``eval.train_per_seed`` (the paper's
    3 seeds), else the single ``train.seed``."""
    return [int(s) for s in cfg.eval.seeds] if cfg.eval.train_per_seed else [int(cfg.train.seed)]


def seed_config(cfg: DNActConfig, seed: int) -> DNActConfig:
    return cfg.replace(**{"train.seed": int(seed)}) if cfg.train.seed != seed else cfg


def _reset_units_if_stale(units_dir: Path, train_dirs: Sequence[str | Path]) -> None:
    """Finished evaluation units are reused on resume, but only for the same trained checkpoints."""
    import shutil

    stamp = units_dir / "train_manifests.sha256"
    sha = ",".join(sha256_file(Path(d) / MANIFEST) for d in train_dirs)
    if units_dir.exists() and (not stamp.is_file() or stamp.read_text() != sha):
        shutil.rmtree(units_dir)
    units_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(stamp, sha)


def evaluate_stage(cfg: DNActConfig, workdir: str | Path, train_dirs: dict[int, str | Path] | str | Path, name: str = "dnact",
                   logger: Any = None, run_units: RunUnits | None = None) -> Path:
    """The one evaluation protocol for a trained method, fanned out over checkpoints × tasks × seeds.

    ``train_dirs`` maps each training seed (:func:`train_seeds`) to its train stage folder (a single
    folder means one policy for every evaluation seed). For each seed's run:

    1. every checkpoint on that seed's **validation** episodes → its best checkpoint (highest mean
       success over all tasks; ties: the later one), never chosen on test episodes;
    2. the final and the best checkpoint on the **test** episodes, reported separately;
    3. the final checkpoint on the generalization variants (``eval.generalization``).

    Results merge over seeds (mean ± std over seeds, Wilson interval over episodes). Writes
    ``{final,best,generalization}/results.{md,csv,json}`` and ``evaluation.json``.
    """
    import envs
    from dnact_rl.evaluate import EvalResult, best_checkpoint, checkpoint_step, generalization_tasks, write_results

    if not isinstance(train_dirs, dict) or (not cfg.eval.train_per_seed and len(train_dirs) == 1):
        only = next(iter(train_dirs.values())) if isinstance(train_dirs, dict) else train_dirs
        train_dirs = {s: only for s in cfg.eval.seeds}  # one policy serves every evaluation seed
    key, out = stage_key(cfg, "evaluate"), stage_dir(workdir, cfg, "evaluate", name)
    if manifest_valid(out, key):
        return out
    run = run_units or run_units_in_processes(eval_unit, eval_workers(cfg))
    units_dir = out / "units"
    dirs = list(dict.fromkeys(str(d) for d in train_dirs.values()))
    _reset_units_if_stale(units_dir, dirs)
    tasks = list(cfg.demos.tasks) or envs.list_tasks()
    # one policy per distinct train folder; the evaluation seeds it serves
    runs: dict[str, list[int]] = {}
    for s in cfg.eval.seeds:
        if s not in train_dirs:
            raise StageError(f"evaluate: no trained policy for evaluation seed {s}; have seeds {sorted(train_dirs)}")
        runs.setdefault(str(train_dirs[s]), []).append(int(s))
    cks = {d: train_checkpoints(d) for d in runs}

    # 1. validation of every checkpoint of every run (skipped for a run with one checkpoint)
    val_units = [u for d, seeds in runs.items() if len(cks[d]) > 1 for ck in cks[d]
                 for u in _units(cfg, ck, tasks, "validation", seeds, units_dir)]
    val_paths = run(val_units) if val_units else []
    val: dict[str, dict[Path, list[EvalResult]]] = {}
    for u, p in zip(val_units, val_paths):
        d = next(d for d in runs if u["checkpoint"] in map(str, cks[d]))
        val.setdefault(d, {}).setdefault(Path(u["checkpoint"]), []).append(EvalResult.load(p))
    best_ck: dict[str, Path] = {}
    curves: dict[str, list] = {}
    for d in runs:
        if d not in val:
            best_ck[d] = cks[d][-1]
            continue
        merged = {ck: EvalResult.merge(rs) for ck, rs in val[d].items()}
        best_ck[d] = best_checkpoint(merged)
        curves[d] = [(checkpoint_step(ck), r.overall().mean) for ck, r in merged.items()]
        if logger is not None:
            for i, (ck, r) in enumerate(merged.items()):
                step = checkpoint_step(ck)
                logger.log_metrics(r.metrics("val/"), step=step if step is not None else i)

    # 2. test episodes: final and best of each run; 3. generalization of the final checkpoints
    frames = out / "frames"
    gen_tasks = generalization_tasks(tasks) if cfg.eval.generalization else []
    groups: dict[str, list[dict[str, Any]]] = {"final": [], "best": [], "generalization": []}
    for d, seeds in runs.items():
        groups["final"] += _units(cfg, cks[d][-1], tasks, "test", seeds, units_dir, frames)
        if best_ck[d] != cks[d][-1]:
            groups["best"] += _units(cfg, best_ck[d], tasks, "test", seeds, units_dir)
        if gen_tasks:
            groups["generalization"] += _units(cfg, cks[d][-1], gen_tasks, "test", seeds, units_dir)
    flat = [u for g in groups.values() for u in g]
    paths = iter(run(flat))
    loaded = {g: [EvalResult.load(next(paths)) for _ in us] for g, us in groups.items()}
    final = EvalResult.merge(loaded["final"])
    # a run whose best checkpoint is its final one contributes its final test episodes to "best"
    same = [u for u in groups["final"] if any(u["checkpoint"] == str(best_ck[d]) for d in runs)]
    best_parts = loaded["best"] + [EvalResult.load(u["out"]) for u in same]
    best = EvalResult.merge(best_parts)
    extra: dict[str, Any] = {"train_dirs": {str(s): str(d) for s, d in train_dirs.items()},
                             "final_checkpoints": {d: str(c[-1]) for d, c in cks.items()},
                             "best_checkpoints": {d: str(c) for d, c in best_ck.items()},
                             "validation_curves": curves}
    tables = {"final": ({name: final}, f"{name}: final checkpoint"),
              "best": ({f"{name} (best)": best}, f"{name}: best checkpoint on validation")}
    if loaded["generalization"]:
        gen = EvalResult.merge(loaded["generalization"])
        tables["generalization"] = ({f"{name} (generalization)": gen}, f"{name}: generalization (final checkpoint)")
    files = {sub: write_results(res, out / sub, title=title, extra=extra) for sub, (res, title) in tables.items()}
    if logger is not None:
        logger.log_metrics(final.metrics())
        logger.log_metrics(best.metrics("best/"))
        if "generalization" in tables:
            logger.log_metrics(next(iter(tables["generalization"][0].values())).metrics("generalization/"))
    summary = {"final": final.to_dict(), "best": best.to_dict(), **extra}
    atomic_write_text(out / "evaluation.json", json.dumps(summary, indent=1, default=str))
    write_manifest(out, "evaluate", key, {"results": files["final"]["json"], "evaluation": out / "evaluation.json"},
                   info={"success_mean": final.overall().mean, "best_success_mean": best.overall().mean, **extra},
                   upstream=dirs)
    return out
