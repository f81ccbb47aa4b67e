"""Experiment tracking.

Library functions (pretraining, training, evaluation) take an optional ``logger`` that
follows :class:`MetricLogger`; they never import MLflow themselves. The flows pass an
MLflow-backed implementation (:class:`MLflowTracker`); tests may pass :class:`MemoryLogger`.

MLflow layout written by :class:`MLflowTracker`
-----------------------------------------------
* Backend: ``sqlite:///<workdir>/mlflow.db`` with artifacts under ``<workdir>/mlartifacts``
  (the experiment is created with that ``artifact_location``; MLflow 3.10+ no longer
  supports the ``./mlruns`` file store). Any other tracking URI works too.
* One **parent run** per pipeline run (:meth:`MLflowTracker.parent_run`), **nested runs**
  per stage (:meth:`MLflowTracker.stage_run`, tag ``dnact.stage``); they may nest deeper
  (comparison → method → stage). Each run carries the host and pid of the process that opened it (``dnact.host``,
  ``dnact.pid``): a top-level run ends the runs still marked RUNNING whose process on this host is gone (a killed
  job's, :meth:`MLflowTracker.end_orphaned_runs`) as ``KILLED``, so the UI does not list them as running forever.
* Params: the whole config, flattened to dotted keys (:func:`flatten_params`), plus
  ``config.json`` as an artifact (:meth:`MLflowTracker.log_config`).
* Metrics with steps; evaluation metric names are the same for every method
  (``success/mean``, ``success/<task>``, ``success/<task>/v<k>``, see
  :meth:`dnact_rl.evaluation.EvalResult.metrics`).
* The **headline** of a pipeline's parent run and of each compared method's run (:meth:`MLflowTracker.log_headline`,
  logged first): a few short-named metrics (``success_final``, ``success_best``, ``generalization``,
  ``wall_minutes``; :func:`dnact_rl.evaluation.report.headline_metrics`; per method, ``success_final/<method>``, on
  a comparison's parent run) that head the run page's metrics, sit side by side in the compare view and become the
  runs table's column with one "Sort" pick; a Markdown description (MLflow's ``mlflow.note.content`` tag, the run
  page's "Description"); the success-rate charts and rendered views as top-level artifacts. Links into the UI:
  :func:`ui_url`.
* The trained policy as an MLflow **pyfunc** model (:meth:`MLflowTracker.log_policy_model`):
  the safetensors checkpoint folder is the model's artifact and
  :class:`PolicyPythonModel` loads it with the loader the caller names (``"module:function"``,
  stored in the model's ``model_config``; the pipeline names ``dnact_rl.train:load_policy``, which
  sits above this module) and maps a dict of observation arrays (batch first) to ``(B, 9)``
  keyframe actions. Logged as MLflow "models from code" (``dnact_rl/mlflow_policy_model.py``): no
  pickled object or torch module, no ``pt2`` export (which would freeze the example's batch size);
  signature and input example from a real observation. Registered under ``cfg.tracking.model_name``.
"""
from __future__ import annotations

import contextlib
import functools
import importlib
import json
import logging
import math
import os
import socket
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from dnact_rl.locks import process_alive

log = logging.getLogger(__name__)

#: Tags of every run: the host and pid of the process that opened it (:meth:`MLflowTracker.end_orphaned_runs`).
HOST_TAG = "dnact.host"
PID_TAG = "dnact.pid"



#: MLflow 3's experiment-kind tag: a model-training experiment opens on its runs in the UI, not on the GenAI
#: onboarding page ("Send your first trace") it shows for an experiment of unknown kind.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
#: The tag is not enough for MLflow 3.18's UI, which shows an experiment in its GenAI workflow (the trace onboarding
#: page, "Evaluation runs") unless the URL or the user's toggle asks for model training: :func:`ui_url` asks for it.
UI_WORKFLOW = "machine_learning"
#: The run's description in MLflow's UI (Markdown, on the run's overview page).
NOTE_TAG = "mlflow.note.content"
#: MLflow refuses longer tag values.
MAX_TAG_LENGTH = 8000


@runtime_checkable
class MetricLogger(Protocol):
    """What a stage may report while it runs."""

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None: ...

    def log_params(self, params: dict[str, Any]) -> None: ...

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None: ...


class MemoryLogger:
    """Keeps everything in lists (for tests and for returning curves)."""

    def __init__(self) -> None:
        self.metrics: list[tuple[int | None, dict[str, float]]] = []
        self.params: dict[str, Any] = {}
        self.artifacts: list[tuple[Path, str | None]] = []
        self.note: str | None = None

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        self.metrics.append((step, {k: float(v) for k, v in metrics.items()}))

    def log_params(self, params: dict[str, Any]) -> None:
        self.params.update(params)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        self.artifacts.append((Path(path), artifact_path))

    def log_headline(self, metrics: Mapping[str, float], note: str | None = None,
                     pictures: Sequence[str | Path] = ()) -> None:
        """As :meth:`MLflowTracker.log_headline`: metrics, the description in :attr:`note`, top-level pictures."""
        self.log_metrics(dict(metrics))
        self.note = note if note else self.note
        for p in pictures:
            self.log_artifact(p)

    def series(self, name: str) -> list[tuple[int | None, float]]:
        return [(s, m[name]) for s, m in self.metrics if name in m]


# ============================================================================ helpers
def flatten_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested dicts to dotted keys; lists/tuples/None as JSON text: ``{"train": {"lr": 5e-4}} -> {"train.lr": "0.0005"}``."""
    out: dict[str, str] = {}
    for k, v in params.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            if v:
                out.update(flatten_params(v, key + "."))
            else:
                out[key] = "{}"
        elif isinstance(v, (list, tuple)) or v is None or isinstance(v, bool):
            out[key] = json.dumps(list(v) if isinstance(v, tuple) else v)
        else:
            out[key] = str(v)
    return out


def ui_url(base_url: str, experiment_id: str, run_id: str | None = None, compare: Sequence[str] = ()) -> str:
    """The MLflow UI page (at ``base_url``, e.g. ``http://127.0.0.1:5000``) of an experiment's runs list, of one run
    (``run_id``), or of the compare view of several runs (``compare``), in the model-training workflow."""
    from urllib.parse import quote

    base, query = base_url.rstrip("/"), f"workflowType={UI_WORKFLOW}"
    if compare:
        runs, exps = (quote(json.dumps(list(v)), safe="") for v in (compare, [experiment_id]))
        return f"{base}/#/compare-runs?runs={runs}&experiments={exps}&{query}"
    if run_id is not None:
        return f"{base}/#/experiments/{experiment_id}/runs/{run_id}?{query}"
    return f"{base}/#/experiments/{experiment_id}/runs?{query}"


def _metric_value(name: str, value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise TypeError(f"metric {name!r} must be a number, got {value!r}") from e
    return None if math.isnan(v) else v


# ============================================================================ pyfunc model
@functools.cache
def _policy_python_model_class() -> type:
    """Build (once) the ``mlflow.pyfunc.PythonModel`` subclass; importing mlflow only when needed."""
    import mlflow.pyfunc

    class PolicyPythonModel(mlflow.pyfunc.PythonModel):
        """A dnact policy checkpoint as a pyfunc model.

        ``predict(model_input)``: ``model_input`` maps observation keys (``dnact_rl.keys``:
        e.g. ``points``, ``point_rgb``, ``proprio``, ``lang_emb``, ``task_id`` ...) to arrays
        with a leading batch dimension ``B``; returns the ``(B, 9)`` float32 keyframe action.
        ``loader`` (``"module:function"``, from the model's ``model_config``) turns the checkpoint folder into
        ``(actor, cfg)``.
        """

        # ``predict`` takes a dict of batch-first observation arrays, which MLflow's type-hint schemas cannot express
        # (they want ``list[...]`` of instances; every other hint warns at class creation under MLflow's own
        # "once" filter); the signature comes from a real observation (``log_policy_model(input_example=...)``).
        # This is the switch MLflow's own ChatModel uses to opt out of type-hint validation.
        _skip_type_hint_validation = True

        def __init__(self, loader: str | None = None, action_key: str = "action") -> None:
            self.loader = loader
            self.action_key = action_key
            self._actor = None

        def load_context(self, context) -> None:
            config = dict(getattr(context, "model_config", None) or {})  # models from code: set by log_policy_model
            self.loader = config.get("loader", self.loader)
            if not self.loader:
                raise ValueError("the policy model names no checkpoint loader (model_config 'loader'); log it with "
                                 "MLflowTracker.log_policy_model(..., loader=...)")
            self._actor = load_actor(context.artifacts["checkpoint"], self.loader)

        def predict(self, context, model_input, params=None):
            return act_on_arrays(self._actor, model_input, self.action_key)

    PolicyPythonModel.__module__ = __name__
    PolicyPythonModel.__qualname__ = "PolicyPythonModel"
    return PolicyPythonModel


def __getattr__(name: str) -> Any:
    # ``PolicyPythonModel`` is created lazily so that importing this module never imports mlflow;
    # pickles refer to it as ``dnact_rl.tracking.PolicyPythonModel`` and resolve through here.
    if name == "PolicyPythonModel":
        return _policy_python_model_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load_actor(checkpoint: str | Path, loader: str):
    """Load ``(actor, cfg)`` with ``loader`` (``"module:function"``) and return the actor in eval mode."""
    mod_name, _, fn_name = loader.partition(":")
    if not fn_name:
        raise ValueError(f"loader must look like 'module:function', got {loader!r}")
    fn = getattr(importlib.import_module(mod_name), fn_name)
    loaded = fn(Path(checkpoint))
    actor = loaded[0] if isinstance(loaded, tuple) else loaded
    if hasattr(actor, "eval"):
        actor.eval()
    return actor


def act_on_arrays(actor: Any, model_input: Mapping[str, Any], action_key: str = "action"):
    """Run a TensorDict policy on a dict of batch-first arrays; return the action array ``(B, 9)``."""
    import numpy as np
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    if actor is None:
        raise RuntimeError("the policy model has not been loaded (load_context was not called)")
    if hasattr(model_input, "to_dict") and not isinstance(model_input, Mapping):  # pandas DataFrame
        raise TypeError("expected a dict of observation arrays (batch first), got a DataFrame; pass {key: np.ndarray}")
    if not isinstance(model_input, Mapping) or not model_input:
        raise TypeError(f"expected a non-empty dict of observation arrays, got {type(model_input).__name__}")
    arrays = {k: torch.as_tensor(np.asarray(v)) for k, v in model_input.items()}
    sizes = {k: (v.shape[0] if v.ndim else None) for k, v in arrays.items()}
    batch = {s for s in sizes.values() if s is not None}
    if len(batch) != 1:
        raise ValueError(f"every observation array needs the same leading batch size, got {sizes}")
    td = TensorDict(arrays, batch_size=[batch.pop()])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td)
    if action_key not in out.keys():
        raise KeyError(f"the policy did not write {action_key!r}; it wrote {sorted(map(str, out.keys()))}")
    return out.get(action_key).detach().cpu().float().numpy()


# ============================================================================ tracker
@dataclass
class _Run:
    run_id: str
    name: str


class MLflowTracker:
    """MLflow implementation of :class:`MetricLogger` with parent and nested stage runs.

    Uses an explicit ``MlflowClient`` (no global active-run state) for runs, params, metrics
    and artifacts; only model logging goes through MLflow's fluent API, inside a scope that
    sets and restores the tracking URI and the active run.

    >>> tracker = MLflowTracker(workdir="runs/a")          # sqlite:///runs/a/mlflow.db
    >>> with tracker.parent_run("pipeline"):                  # doctest: +SKIP
    ...     tracker.log_config(cfg)
    ...     with tracker.stage_run("train"):
    ...         train_policy(cfg, dataset, out, logger=tracker)
    """

    def __init__(self, workdir: str | Path | None = None, tracking_uri: str | None = None, experiment: str = "dnact",
                 artifact_location: str | Path | None = None) -> None:
        if workdir is None and tracking_uri is None:
            raise ValueError("MLflowTracker needs a workdir (for the default SQLite store) or a tracking_uri")
        self.workdir = Path(workdir).expanduser().resolve() if workdir is not None else None
        if tracking_uri is None:
            assert self.workdir is not None
            self.workdir.mkdir(parents=True, exist_ok=True)
            tracking_uri = f"sqlite:///{self.workdir / 'mlflow.db'}"
        self.tracking_uri = tracking_uri
        if artifact_location is None and self.workdir is not None:
            artifact_location = self.workdir / "mlartifacts"
        self.artifact_location = (Path(artifact_location).expanduser().resolve().as_uri()
                                  if artifact_location is not None and "://" not in str(artifact_location)
                                  else (str(artifact_location) if artifact_location is not None else None))
        self.experiment = experiment
        self._client = None
        self._experiment_id: str | None = None
        self._stack: list[_Run] = []

    @classmethod
    def from_config(cls, cfg: Any, workdir: str | Path) -> "MLflowTracker":
        """From ``cfg.tracking`` (``tracking_uri`` None = the workdir's SQLite store)."""
        return cls(workdir=workdir, tracking_uri=cfg.tracking.tracking_uri, experiment=cfg.tracking.experiment)

    # -- client and experiment
    @property
    def client(self):
        if self._client is None:
            from dnact_rl.runtime import configure_process_env

            configure_process_env()
            from mlflow.tracking import MlflowClient

            self._client = MlflowClient(tracking_uri=self.tracking_uri, registry_uri=self.tracking_uri)
        return self._client

    @property
    def experiment_id(self) -> str:
        if self._experiment_id is None:
            exp = self.client.get_experiment_by_name(self.experiment)
            if exp is None:
                kwargs = {"artifact_location": self.artifact_location} if self.artifact_location else {}
                self._experiment_id = self.client.create_experiment(self.experiment, tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND},
                                                                    **kwargs)
            else:
                if exp.lifecycle_stage == "deleted":
                    raise RuntimeError(f"MLflow experiment {self.experiment!r} is deleted in {self.tracking_uri}; "
                                       "restore it or choose another tracking.experiment")
                self._experiment_id = exp.experiment_id
                if EXPERIMENT_KIND_TAG not in exp.tags:  # an experiment made before the tag; a user's own kind is kept
                    self.client.set_experiment_tag(self._experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
        return self._experiment_id

    @property
    def run_id(self) -> str:
        """The innermost open run."""
        if not self._stack:
            raise RuntimeError("no MLflow run is open; use `with tracker.parent_run(name):` first")
        return self._stack[-1].run_id

    @property
    def active(self) -> bool:
        return bool(self._stack)

    # -- runs
    @contextlib.contextmanager
    def _run(self, name: str, tags: Mapping[str, str]) -> Iterator[str]:
        from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

        all_tags = {MLFLOW_RUN_NAME: name, HOST_TAG: socket.gethostname(), PID_TAG: str(os.getpid()),
                    **{k: str(v) for k, v in tags.items()}}
        if self._stack:
            all_tags[MLFLOW_PARENT_RUN_ID] = self._stack[-1].run_id
        else:
            self.end_orphaned_runs()
        run = self.client.create_run(self.experiment_id, run_name=name, tags=all_tags)
        self._stack.append(_Run(run.info.run_id, name))
        status = "FINISHED"
        try:
            yield run.info.run_id
        except KeyboardInterrupt:
            status = "KILLED"
            raise
        except BaseException:
            status = "FAILED"
            raise
        finally:
            self._stack.pop()
            self.client.set_terminated(run.info.run_id, status=status)

    def end_orphaned_runs(self) -> list[str]:
        """End as ``KILLED`` this experiment's runs still marked RUNNING whose process (``dnact.host`` /
        ``dnact.pid`` tags) was on this host and is gone — what a SIGKILLed job leaves behind; returns their ids.
        Runs of other hosts, of live processes and without the tags (made before them) are left alone."""
        host, ended = socket.gethostname(), []
        runs = self.client.search_runs([self.experiment_id], filter_string="attributes.status = 'RUNNING'", max_results=1000)
        for run in runs:
            tags = run.data.tags
            if not str(tags.get(PID_TAG, "")).isdigit() or process_alive(tags.get(HOST_TAG), int(tags[PID_TAG])):
                continue
            self.client.set_tag(run.info.run_id, "dnact.ended", f"its process {tags[PID_TAG]} on {host} was gone when a later run started")
            self.client.set_terminated(run.info.run_id, status="KILLED")
            ended.append(run.info.run_id)
        if ended:
            log.info("ended %d MLflow run(s) of processes that are gone as KILLED", len(ended))
        return ended

    @contextlib.contextmanager
    def attach(self, run_id: str) -> Iterator[str]:
        """Make an existing run (e.g. the parent opened by another process) the current one, without ending it.

        ``with tracker.attach(parent_id), tracker.stage_run("train"): ...`` nests a stage run under
        a parent run owned elsewhere (a Prefect task in a worker process).
        """
        try:
            run = self.client.get_run(run_id)
        except Exception as e:  # noqa: BLE001 - MlflowException for unknown ids, re-raised with context
            raise LookupError(f"no MLflow run {run_id!r} in {self.tracking_uri}: {e}") from e
        self._stack.append(_Run(run.info.run_id, run.info.run_name or run_id))
        try:
            yield run.info.run_id
        finally:
            self._stack.pop()

    def parent_run(self, name: str, tags: Mapping[str, str] | None = None) -> contextlib.AbstractContextManager[str]:
        """Open the pipeline's top-level run (or a nested one if a run is already open); yields its id."""
        return self._run(name, {"dnact.kind": "pipeline", **(tags or {})})

    def stage_run(self, stage: str, tags: Mapping[str, str] | None = None) -> contextlib.AbstractContextManager[str]:
        """Open a run nested in the current one for one stage (``pretrain``, ``train``, ``evaluate`` ...)."""
        if not self._stack:
            raise RuntimeError(f"stage_run({stage!r}) needs an open parent run")
        return self._run(stage, {"dnact.kind": "stage", "dnact.stage": stage, **(tags or {})})

    # -- MetricLogger
    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        import time

        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        items = [(k, _metric_value(k, v)) for k, v in metrics.items()]
        batch = [Metric(key=k, value=v, timestamp=ts, step=int(step or 0)) for k, v in items if v is not None]
        for i in range(0, len(batch), 1000):
            self.client.log_batch(self.run_id, metrics=batch[i:i + 1000])

    def log_params(self, params: dict[str, Any]) -> None:
        from mlflow.entities import Param

        flat = flatten_params(params)
        existing = self.client.get_run(self.run_id).data.params
        new = []
        for k, v in flat.items():
            v = v if len(v) <= 6000 else v[:5990] + "…"
            if k in existing:
                if existing[k] != v:
                    log.warning("MLflow param %r already logged as %r in run %s; keeping it (new value %r)",
                                k, existing[k], self.run_id, v)
                continue
            new.append(Param(k, v))
        for i in range(0, len(new), 100):
            self.client.log_batch(self.run_id, params=new[i:i + 100])

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"artifact {path} does not exist")
        if path.is_dir():
            self.client.log_artifacts(self.run_id, str(path), artifact_path=(artifact_path + "/" if artifact_path else "") + path.name)
        else:
            self.client.log_artifact(self.run_id, str(path), artifact_path=artifact_path)

    # -- conveniences
    def set_note(self, text: str) -> None:
        """The current run's description (``mlflow.note.content``, Markdown), cut to what MLflow stores."""
        if len(text) > MAX_TAG_LENGTH:
            text = text[:MAX_TAG_LENGTH - 2] + "\n…"
        self.client.set_tag(self.run_id, NOTE_TAG, text)

    def log_headline(self, metrics: Mapping[str, float], note: str | None = None,
                     pictures: Sequence[str | Path] = ()) -> None:
        """What a run's page and the runs table should show first, on the current run: ``metrics`` under their
        short names (step 0), ``note`` as the run's description, and each picture (PNG) as a top-level artifact,
        where the run's artifact view opens it."""
        self.log_metrics(dict(metrics))
        if note:
            self.set_note(note)
        for p in pictures:
            self.log_artifact(p)

    def log_config(self, cfg: Any) -> None:
        """The whole config as flattened params plus ``config.json`` as an artifact."""
        data = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)
        self.log_params(data)
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "config.json"
            p.write_text(json.dumps(data, indent=2, sort_keys=True))
            self.log_artifact(p)

    @contextlib.contextmanager
    def _fluent_scope(self) -> Iterator[None]:
        """Point MLflow's fluent API at this store and the current run, then restore both.

        The previous URIs are restored as they were (unset stays unset, and the
        ``MLFLOW_TRACKING_URI``/``MLFLOW_REGISTRY_URI`` environment variables are put back).
        """
        import os

        import mlflow
        from mlflow.tracking._model_registry import utils as registry_utils
        from mlflow.tracking._tracking_service import utils as tracking_utils

        env_before = {k: os.environ.get(k) for k in ("MLFLOW_TRACKING_URI", "MLFLOW_REGISTRY_URI")}
        prev_uri = getattr(tracking_utils, "_tracking_uri", None)
        prev_registry = getattr(registry_utils, "_registry_uri", None)
        mlflow.set_tracking_uri(self.tracking_uri)
        mlflow.set_registry_uri(self.tracking_uri)
        started = False
        try:
            if self._stack:
                active = mlflow.active_run()
                if active is None or active.info.run_id != self.run_id:
                    mlflow.start_run(run_id=self.run_id, nested=active is not None)
                    started = True
            yield
        finally:
            if started:
                # end_run marks the run FINISHED; the tracker sets the final status when the run closes
                mlflow.end_run()
                self.client.update_run(self.run_id, status="RUNNING")
            mlflow.set_tracking_uri(prev_uri)
            mlflow.set_registry_uri(prev_registry)
            for k, v in env_before.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def log_policy_model(self, checkpoint: str | Path, name: str = "policy", registered_model_name: str | None = None,
                         *, loader: str, input_example: Mapping[str, Any] | None = None):
        """Log a policy checkpoint folder as a pyfunc model of the current run (and register it).

        ``loader`` (``"module:function"``, e.g. the pipeline's ``dnact_rl.train:load_policy``) turns the folder into
        ``(actor, cfg)``; the model stores it in its ``model_config`` and loads the checkpoint with it wherever it is served.
        Returns MLflow's ``ModelInfo`` (``model_uri``, ``registered_model_version``). With
        ``input_example`` (a dict of batch-first observation arrays) the model signature is
        inferred from it with a variable batch dimension.
        """
        import mlflow
        import mlflow.pyfunc
        import numpy as np

        checkpoint = Path(checkpoint)
        if not checkpoint.is_dir():
            raise FileNotFoundError(f"policy checkpoint folder {checkpoint} does not exist")
        signature, example = None, None
        if input_example is not None:
            from mlflow.models import infer_signature

            example = {k: np.asarray(v) for k, v in input_example.items()}
            actor = load_actor(checkpoint, loader)
            signature = infer_signature(example, act_on_arrays(actor, example))
        reqs = _pip_requirements()
        code = Path(__file__).with_name("mlflow_policy_model.py")  # models from code: no pickled object
        with self._fluent_scope():
            info = mlflow.pyfunc.log_model(name=name, python_model=str(code), artifacts={"checkpoint": str(checkpoint)},
                                           model_config={"loader": loader}, signature=signature, input_example=example,
                                           pip_requirements=reqs, registered_model_name=registered_model_name,
                                           await_registration_for=0)
        return info

    def load_model(self, model_uri: str):
        """``mlflow.pyfunc.load_model`` against this tracker's store (``models:/<name>/<version>``, ``runs:/...``)."""
        import mlflow.pyfunc

        with self._fluent_scope():
            return mlflow.pyfunc.load_model(model_uri)

    def set_model_alias(self, name: str, alias: str, version: str | int) -> None:
        """Point ``models:/<name>@<alias>`` (e.g. ``champion``) at a registered version."""
        self.client.set_registered_model_alias(name, alias, str(version))

    def model_checkpoint(self, model_uri: str, dst: str | Path) -> Path:
        """The policy checkpoint folder inside a logged model (``models:/dnact-policy@champion``, ``runs:/…``),
        downloaded under ``dst``."""
        import mlflow.artifacts

        with self._fluent_scope():
            local = Path(mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=str(dst)))
        found = [p.parent for p in local.rglob("tensors.safetensors")]
        if not found:
            raise FileNotFoundError(f"the model {model_uri} holds no policy checkpoint (no tensors.safetensors under {local})")
        return sorted(found)[0]

    def model_version_by_alias(self, name: str, alias: str) -> str:
        return str(self.client.get_model_version_by_alias(name, alias).version)

    def latest_model_version(self, name: str) -> str:
        versions = self.client.search_model_versions(f"name='{name}'")
        if not versions:
            raise LookupError(f"no registered model named {name!r} in {self.tracking_uri}")
        return str(max(int(v.version) for v in versions))


def _pip_requirements() -> list[str]:
    """Pinned requirements of a logged policy model (given explicitly: MLflow's inference loads the model in a subprocess)."""
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for pkg in ("dnact-rl", "torch", "torchrl", "tensordict", "safetensors", "numpy", "mlflow"):
        try:
            out.append(f"{pkg}=={version(pkg).split('+')[0]}")
        except PackageNotFoundError:
            continue
    return out
