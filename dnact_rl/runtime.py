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
with :func:`run_units_locally`; a ``RunUnits`` is either, or a Prefect mapping of a task.
"""
from __future__ import annotations

import glob
import os
import sys
from collections.abc import Callable
from typing import Any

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
    return max(1, min(4, os.cpu_count() or 1))
