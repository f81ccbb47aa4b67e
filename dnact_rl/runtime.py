"""Process environment for CPU machines, set by the project (not by the user).

* ``OMP_WAIT_POLICY=PASSIVE``: torch's spinning OpenMP threads made identical forward
  passes vary from 0.5 s to 6.8 s on 2 cores; passive waiting removes that.
* Progress bars redraw at most every 10 s when stderr is not a terminal (``TQDM_MININTERVAL``), and Hugging
  Face's bars (model loading, downloads) are off there (``HF_HUB_DISABLE_PROGRESS_BARS``).
* Telemetry off: ``DO_NOT_TRACK``, ``MLFLOW_DISABLE_TELEMETRY``, ``PREFECT_SERVER_ANALYTICS_ENABLED``.
* Vulkan: on a machine without an NVIDIA driver, point the Vulkan loader at Mesa's
  lavapipe ICD when it is installed (scripts/setup.sh installs it), so SAPIEN finds a
  device with no variables exported by hand.

* glibc's allocator keeps freed memory (:func:`retain_freed_memory`): a tiny-preset training step
  allocates and frees ~20 MB of activations (4 MB tensors of 16 × 512 × 128 floats); by default glibc
  gives them back to the kernel and the next step takes ~4,900 page faults to get them again — a
  quarter of the point-vote head's time at ~2 µs a fault on this VM. ``DNACT_RETAIN_FREED_MEMORY=0``
  (or any ``MALLOC_*`` variable of the user's own) leaves glibc's defaults.

Values the user already set are kept.

Work units (one task's demo collection, one checkpoint × task evaluation) fan out over spawned
processes with :func:`run_units_in_processes` (:func:`default_workers` of them), or run in turn
with :func:`run_units_locally`; a ``RunUnits`` is either, or a Prefect mapping of a task. A unit
whose worker process dies is run again on a fresh worker (:data:`UNIT_RETRIES` times); only one that
keeps killing its worker stops the stage (:class:`UnitWorkerDied`).
"""
from __future__ import annotations

import glob
import json
import logging
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dnact_rl.errors import DNActError

log = logging.getLogger(__name__)

DEFAULTS = {
    "OMP_WAIT_POLICY": "PASSIVE",
    "DO_NOT_TRACK": "true",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "TOKENIZERS_PARALLELISM": "false",
    # torchrl's own log lines (e.g. "Initialized LazyTensorStorage") go to stderr like every other log,
    # so the stdout of a --json command is only the JSON
    "TORCHRL_CONSOLE_STREAM": "stderr",
    # Prefect's temporary server can take > 30 s to start on a loaded 2-core machine.
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "180",
}

_LVP_GLOBS = ("/usr/share/vulkan/icd.d/lvp_icd*.json", "/etc/vulkan/icd.d/lvp_icd*.json")
_NVIDIA_GLOBS = ("/usr/share/vulkan/icd.d/nvidia_icd*.json", "/etc/vulkan/icd.d/nvidia_icd*.json",
                 "/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd*.json")


def vulkan_icd_files() -> list[str]:
    """The Vulkan ICD files to use: NVIDIA's where present, else Mesa lavapipe's."""
    nvidia = [p for g in _NVIDIA_GLOBS for p in glob.glob(g)]
    if nvidia:
        return nvidia
    return [p for g in _LVP_GLOBS for p in glob.glob(g)]


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # replaced or closed streams
        return False


def render_backend() -> str:
    """ManiSkill's ``render_backend``: ``"gpu"`` with an NVIDIA Vulkan driver, else ``"cpu"`` (lavapipe).

    ManiSkill defaults to ``"gpu"`` and, without CUDA, warns on every env it builds before falling back."""
    return "gpu" if any("nvidia" in p for p in vulkan_icd_files()) else "cpu"


def configure_process_env(offline: bool | None = None) -> None:
    """Set the process-wide defaults above (idempotent, never overrides user values)."""
    for k, v in DEFAULTS.items():
        os.environ.setdefault(k, v)
    if not _is_terminal(sys.stderr):
        # a log file, not a terminal: progress bars redraw every 10 s (the tiny main job's log was 1 MB of redraws),
        # and Hugging Face's own bars (transformers' "Loading weights" in every evaluation unit) stay out of it
        os.environ.setdefault("TQDM_MININTERVAL", "10")
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    if offline:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    retain_freed_memory()
    if "VK_ICD_FILENAMES" not in os.environ and "VK_DRIVER_FILES" not in os.environ:
        icds = vulkan_icd_files()
        if icds and not any("nvidia" in p for p in icds):
            os.environ["VK_ICD_FILENAMES"] = os.pathsep.join(icds)


# glibc mallopt parameters (malloc.h) and the values set: allocations up to 32 MB (glibc's largest mmap
# threshold) come from the heap, and up to 512 MB of freed memory at its top stays mapped
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_RETAIN = ((_M_MMAP_THRESHOLD, 32 << 20), (_M_TRIM_THRESHOLD, 512 << 20), (_M_TOP_PAD, 64 << 20))


def retain_freed_memory() -> bool:
    """Have glibc keep freed memory mapped instead of returning it to the kernel (``mallopt``; see the module
    docstring). Returns whether it was set: False off glibc (macOS, musl), with ``DNACT_RETAIN_FREED_MEMORY=0``,
    or when the user set a ``MALLOC_*`` variable (glibc read theirs at start-up; theirs win)."""
    if os.environ.get("DNACT_RETAIN_FREED_MEMORY", "1") == "0" or any(k.startswith("MALLOC_") for k in os.environ):
        return False
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # only glibc has both  # noqa: B018
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in _RETAIN)


_RENDER_SYSTEMS: list = []  # process-wide keep-alive, see keep_render_system_alive


def keep_render_system_alive() -> None:
    """Hold one SAPIEN render system for the life of the process (idempotent).

    While any ``RenderSystem`` is alive, a new env's first render reuses lavapipe's compiled
    pipelines (about 0.3 s); otherwise every env recompiles them (10-45 s on 2 cores). Demo
    collection and evaluation create an env per task and unit, so they call this first. On a
    machine without a usable Vulkan device it does nothing (the env reports that error itself).
    """
    if _RENDER_SYSTEMS:
        return
    try:
        import sapien

        device = "cuda" if render_backend() == "gpu" else "cpu"
        _RENDER_SYSTEMS.append(sapien.render.RenderSystem(sapien.Device(device)))
    except Exception:  # noqa: BLE001 - purely an optimisation
        _RENDER_SYSTEMS.append(None)


# ----------------------------------------------------------------------------- work units
RunUnits = Callable[[list[dict[str, Any]]], list[Any]]

#: How many times a unit whose worker process died is run again on a fresh worker before the stage stops.
UNIT_RETRIES = 2


class UnitWorkerDied(DNActError, RuntimeError):
    """A work unit killed its worker process on every attempt; the message names the unit, how it died and how
    to resume."""


def run_units_locally(fn: Callable[[dict[str, Any]], Any]) -> RunUnits:
    """A ``run_units`` that calls ``fn`` on each unit in turn."""
    return lambda units: [fn(u) for u in units]


def unit_label(unit: dict[str, Any]) -> str:
    """A unit in a few words for log lines and errors: its task, split, seeds, episodes, checkpoint (evaluation),
    first seed and store (collection): ``DNAct-TurnTap-v0 test seeds 0,1 checkpoint step_008000``."""
    parts = [str(unit["task"])] if "task" in unit else []
    if unit.get("split"):
        parts.append(str(unit["split"]))
    if unit.get("seeds") is not None:
        parts.append("seeds " + ",".join(map(str, unit["seeds"])))
    if unit.get("episodes") is not None:
        parts.append("episodes {}-{}".format(*unit["episodes"]))
    if unit.get("checkpoint"):
        parts.append(f"checkpoint {os.path.basename(str(unit['checkpoint']).rstrip('/'))}")
    if unit.get("seed_offset") is not None:
        parts.append(f"seeds from {unit['seed_offset']}")
    if unit.get("store"):
        parts.append(f"into {os.path.basename(str(unit['store']).rstrip('/'))}")
    return " ".join(parts) or json.dumps(unit, default=str)[:120]


def exit_description(exitcode: int | None) -> str:
    """How a process ended, in words: ``SIGKILL (signal 9: killed, e.g. by the out-of-memory killer)``, ``exit code 1``."""
    if exitcode is None:
        return "an unknown cause"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = "an unknown signal"
        why = {"SIGKILL": ": killed, e.g. by the out-of-memory killer", "SIGSEGV": ": a segmentation fault",
               "SIGABRT": ": aborted", "SIGBUS": ": a bus error, e.g. a memory-mapped file on a full disk"}.get(name, "")
        return f"{name} (signal {-exitcode}{why})"
    return f"exit code {exitcode}"


def _init_unit_worker() -> None:
    # one process per core: its own threads would only contend; torch reads these when a unit imports it
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _run_unit(fn: Callable[[dict[str, Any]], Any], unit: dict[str, Any], marker: str) -> Any:
    """Run one unit in a worker, first recording there which process runs it (read when a worker dies)."""
    with open(marker, "w") as f:
        f.write(str(os.getpid()))
    return fn(unit)


def _dead_units(in_flight: list[int], markers: Path, processes: dict[int, Any] | None) -> dict[int, int | None] | None:
    """Of the units ``in_flight`` when the pool broke, those whose own worker died: ``{unit index: exit code}``.

    A worker that died by itself has an exit code other than the ``-SIGTERM`` the pool ends the others with.
    ``{}``: the worker that died ran none of them (it died between units); None: the workers' exit codes are
    not known (every unit in flight is suspect)."""
    if processes is None:
        return None
    pid_of: dict[int, int] = {}
    for i in in_flight:
        try:
            pid_of[i] = int((markers / str(i)).read_text())
        except (OSError, ValueError):
            continue
    codes = {pid: p.exitcode for pid, p in processes.items()}
    return {i: codes[pid] for i, pid in pid_of.items() if codes.get(pid, -signal.SIGTERM) not in (None, -signal.SIGTERM)}


def run_units_in_processes(fn: Callable[[dict[str, Any]], Any], workers: int, progress: bool = False,
                           desc: str = "units", retries: int = UNIT_RETRIES) -> RunUnits:
    """A ``run_units`` that fans ``fn`` (a module-level function) over ``workers`` spawned processes.

    Rollouts hold the GIL and SAPIEN is not thread-safe (evaluation serialises them under a lock),
    so on one machine processes are what runs units side by side; results keep the units' order.
    ``workers <= 1`` or a single unit runs in this process.

    A worker that dies (a simulator segfault, the out-of-memory killer) breaks the pool: it is rebuilt and the
    units that had not finished are submitted again (finished ones never are); the unit whose worker died is
    logged as retried, up to ``retries`` times. A unit that kills its worker every time is given up while the
    others finish, then :class:`UnitWorkerDied` names it. An exception a unit raises stops the run at once
    (the units not yet started are cancelled) and propagates.
    """
    def run(units: list[dict[str, Any]]) -> list[Any]:
        if workers <= 1 or len(units) <= 1:
            return [fn(u) for u in units]
        import multiprocessing
        import tempfile
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        from tqdm.auto import tqdm

        results: list[Any] = [None] * len(units)
        pending = list(range(len(units)))
        deaths = [0] * len(units)
        given_up: dict[int, int | None] = {}  # unit index -> exit code of its last worker
        outside = 0  # pool breaks by a worker that ran no unit
        ctx = multiprocessing.get_context("spawn")  # fork after torch / SAPIEN initialisation is unsafe
        with tempfile.TemporaryDirectory(prefix="dnact-units-") as tmp, \
                tqdm(total=len(units), desc=desc, unit="unit", disable=not progress) as bar:
            markers = Path(tmp)
            while pending:
                for i in pending:
                    (markers / str(i)).unlink(missing_ok=True)
                pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=ctx,
                                           initializer=_init_unit_worker)
                processes = getattr(pool, "_processes", None)  # pid -> Process: the exit codes of dead workers
                broken = False
                try:
                    futures = {pool.submit(_run_unit, fn, units[i], str(markers / str(i))): i for i in pending}
                    waiting = set(futures)
                    while waiting and not broken:
                        done, waiting = wait(waiting, return_when=FIRST_COMPLETED)
                        for f in done:
                            try:
                                results[futures[f]] = f.result()
                            except BrokenProcessPool:
                                broken = True
                                continue
                            pending.remove(futures[f])
                            bar.update(1)
                finally:
                    pool.shutdown(wait=True, cancel_futures=True)
                if not broken:
                    continue
                # harvest what finished before the break, then find the unit whose worker died
                for f, i in futures.items():
                    if i in pending and f.done() and not f.cancelled() and f.exception() is None:
                        results[i] = f.result()
                        pending.remove(i)
                        bar.update(1)
                in_flight = [i for i in pending if (markers / str(i)).is_file()]
                dead = _dead_units(in_flight, markers, processes)
                if dead is None:
                    dead = {i: None for i in (in_flight or pending)}
                if not dead:
                    outside += 1
                    codes = [p.exitcode for p in (processes or {}).values() if p.exitcode not in (None, -signal.SIGTERM)]
                    how = exit_description(codes[0] if codes else None)
                    if outside > retries:
                        raise UnitWorkerDied(f"{desc}: worker processes keep dying outside any unit, last: {how}; "
                                             f"finished units are kept: rerun the same command to resume")
                    log.warning("%s: a worker died between units: %s; rebuilding the pool for the %d unfinished unit(s)",
                                desc, how, len(pending))
                for i, code in dead.items():
                    deaths[i] += 1
                    if deaths[i] > retries:
                        log.warning("%s: the worker running unit %s died again: %s; giving the unit up after %d "
                                    "attempts, the other units go on", desc, unit_label(units[i]), exit_description(code),
                                    deaths[i])
                        given_up[i] = code
                        pending.remove(i)
                    else:
                        log.warning("%s: the worker running unit %s died: %s; retrying the unit on a fresh worker "
                                    "(attempt %d of %d)", desc, unit_label(units[i]), exit_description(code),
                                    deaths[i] + 1, retries + 1)
        if given_up:
            first, code = next(iter(given_up.items()))
            others = f" (and {len(given_up) - 1} more unit(s))" if len(given_up) > 1 else ""
            raise UnitWorkerDied(
                f"{desc}: unit {unit_label(units[first])}{others} killed its worker process on each of "
                f"{deaths[first]} attempts, last: {exit_description(code)}; the other {len(units) - len(given_up)} "
                f"unit(s) finished and are kept: rerun the same command to resume")
        return results
    return run


def default_workers() -> int:
    """One worker per CPU core, at most 4: the default fan-out of units on one machine."""
    return max(1, min(4, os.cpu_count() or 1))


def native_bf16(device_type: str = "cpu") -> tuple[bool, str]:
    """Whether ``device_type`` multiplies bfloat16 natively, and what says so: CPU ``avx512_bf16`` or AMX tiles
    (oneDNN's bf16 matmul paths; elsewhere bf16 is emulated and slower than float32), CUDA compute capability ≥ 8."""
    import torch
    if device_type == "cuda":
        if not torch.cuda.is_available():
            return False, "no CUDA device"
        major, minor = torch.cuda.get_device_capability()
        return major >= 8, f"CUDA compute capability {major}.{minor}"
    if device_type != "cpu":
        return False, f"device type {device_type!r}"
    found = [name for name, probe in (("avx512_bf16", "_is_avx512_bf16_supported"), ("amx", "_is_amx_tile_supported"))
             if getattr(torch.cpu, probe, lambda: False)()]
    return bool(found), f"CPU with {' and '.join(found)}" if found else "CPU without avx512_bf16 or AMX"


def autocast_dtype(precision: str, device_type: str = "cpu", setting: str = "train.precision",
                   label: str = "bf16 autocast") -> tuple[Any, str]:
    """``train.precision`` (or another precision ``setting``, e.g. ``train.encoder_precision``, whose bf16 is ``label``)
    resolved for ``device_type``: ``(torch.bfloat16 or None for float32, why)``.

    ``"fp32"`` → None; ``"bf16"`` → bfloat16 (even where it is emulated); ``"auto"`` → bfloat16 where
    :func:`native_bf16` holds, else None. The reason is a short phrase for the log and the run's params.
    """
    if precision not in ("fp32", "bf16", "auto"):
        raise ValueError(f"precision must be 'fp32', 'bf16' or 'auto', got {precision!r}")
    if precision == "fp32":
        return None, f"fp32 ({setting}='fp32')"
    import torch

    native, why = native_bf16(device_type)
    if precision == "bf16":
        return torch.bfloat16, f"{label} ({setting}='bf16'; {why})"
    return (torch.bfloat16, f"{label} ({why})") if native else (None, f"fp32 ({why}: no native bf16)")
