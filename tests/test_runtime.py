from __future__ import annotations

import os

import numpy as np
import pytest

from dnact_rl.runtime import configure_process_env, run_units_in_processes, vulkan_icd_files


def test_process_env_defaults_are_set_without_overriding(monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    monkeypatch.delenv("MLFLOW_DISABLE_TELEMETRY", raising=False)
    configure_process_env()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"  # user value kept
    assert os.environ["MLFLOW_DISABLE_TELEMETRY"] == "true"


def test_vulkan_driver_is_found():
    assert vulkan_icd_files(), "no Vulkan ICD found: run scripts/setup.sh (installs Mesa lavapipe)"


def test_sapien_renders_a_camera_image_on_cpu():
    import sapien

    scene = sapien.Scene()
    scene.set_ambient_light([0.5, 0.5, 0.5])
    scene.add_directional_light([0, 1, -1], [1.0, 1.0, 1.0])
    builder = scene.create_actor_builder()
    builder.add_box_visual(half_size=[0.1, 0.1, 0.1], material=[1.0, 0.0, 0.0])
    builder.build_static(name="box")
    cam = scene.add_camera("cam", 64, 64, 1.0, 0.01, 10.0)
    cam.set_local_pose(sapien.Pose([-1.0, 0, 0]))
    scene.update_render()
    cam.take_picture()
    rgba = cam.get_picture("Color")
    assert rgba.shape == (64, 64, 4)
    centre = np.asarray(rgba)[28:36, 28:36, :3]
    assert centre[..., 0].mean() > 0.3 and centre[..., 1].mean() < 0.2  # the red box is in view


def test_render_backend_follows_the_vulkan_driver(monkeypatch):
    from dnact_rl import runtime

    monkeypatch.setattr(runtime, "vulkan_icd_files", lambda: ["/usr/share/vulkan/icd.d/nvidia_icd.json"])
    assert runtime.render_backend() == "gpu"
    monkeypatch.setattr(runtime, "vulkan_icd_files", lambda: ["/usr/share/vulkan/icd.d/lvp_icd.x86_64.json"])
    assert runtime.render_backend() == "cpu"  # ManiSkill's "gpu" default would warn and fall back on every env


def test_progress_bars_redraw_rarely_when_stderr_is_not_a_terminal(monkeypatch):
    import io

    from dnact_rl import runtime

    monkeypatch.delenv("TQDM_MININTERVAL", raising=False)
    monkeypatch.setattr(runtime.sys, "stderr", io.StringIO())
    runtime.configure_process_env()
    assert os.environ["TQDM_MININTERVAL"] == "10"
    monkeypatch.setenv("TQDM_MININTERVAL", "1")  # a user's own value is kept
    runtime.configure_process_env()
    assert os.environ["TQDM_MININTERVAL"] == "1"


def test_hugging_face_progress_bars_are_off_when_stderr_is_a_file(tmp_path):
    import subprocess
    import sys

    code = ("from dnact_rl.runtime import configure_process_env; configure_process_env(); "
            "from transformers.utils import logging; print(logging.is_progress_bar_enabled())")
    env = {k: v for k, v in os.environ.items() if k != "HF_HUB_DISABLE_PROGRESS_BARS"}
    with open(tmp_path / "err.log", "w") as err:
        out = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=err, text=True, env=env, check=True)
    assert out.stdout.strip() == "False"


def test_torchrl_log_lines_go_to_stderr_not_stdout():
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "TORCHRL_CONSOLE_STREAM"}
    code = "import dnact_rl; from torchrl import torchrl_logger; torchrl_logger.info('from torchrl')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout == "" and "from torchrl" in out.stderr


def _pid_and_square(unit):
    import torch

    return os.getpid(), unit["x"] ** 2, torch.get_num_threads()


def test_units_in_processes_keep_their_order_and_run_in_workers():
    units = [{"x": i} for i in range(6)]
    out = run_units_in_processes(_pid_and_square, workers=2)(units)
    assert [sq for _, sq, _ in out] == [i * i for i in range(6)]
    assert all(pid != os.getpid() for pid, _, _ in out)
    assert all(threads == 1 for _, _, threads in out)
    # one worker (or one unit) runs here, in order
    local = run_units_in_processes(_pid_and_square, workers=1)(units[:2])
    assert [pid for pid, _, _ in local] == [os.getpid()] * 2


def _unit_that_may_kill_its_worker(unit):
    """A stand-in unit: records each start and finish in ``unit["dir"]``; ``kill="once"`` SIGKILLs its own worker on
    the first attempt (as the out-of-memory killer would), ``kill="always"`` on every attempt."""
    import signal
    import time
    from pathlib import Path

    d = Path(unit["dir"])
    with open(d / f"start-{unit['x']}", "a") as f:
        f.write("start\n")
    time.sleep(unit.get("sleep", 0.0))
    kill = unit.get("kill")
    if kill == "always" or (kill == "once" and not (d / f"killed-{unit['x']}").exists()):
        (d / f"killed-{unit['x']}").touch()
        os.kill(os.getpid(), signal.SIGKILL)
    with open(d / f"done-{unit['x']}", "a") as f:
        f.write("done\n")
    return unit["x"] ** 2


def _runs(d, what, x):
    p = d / f"{what}-{x}"
    return len(p.read_text().splitlines()) if p.is_file() else 0


def test_a_unit_whose_worker_is_killed_is_retried_on_a_fresh_worker_and_finished_units_are_not_redone(tmp_path, caplog):
    units = [{"x": i, "dir": str(tmp_path), "task": f"Task{i}-v0", "seeds": [0, 1], "sleep": 0.3 if i == 2 else 0.0,
              "kill": "once" if i == 2 else None} for i in range(5)]
    with caplog.at_level("WARNING", logger="dnact_rl.runtime"):
        out = run_units_in_processes(_unit_that_may_kill_its_worker, workers=2, desc="toy units")(units)
    assert out == [i * i for i in range(5)]  # every unit, in the units' order
    assert [_runs(tmp_path, "done", i) for i in range(5)] == [1] * 5  # each finished exactly once
    assert _runs(tmp_path, "start", 2) == 2
    retried = [r.getMessage() for r in caplog.records if "retrying" in r.getMessage()]
    assert len(retried) == 1 and "toy units: the worker running unit Task2-v0 seeds 0,1 died: SIGKILL (signal 9" in retried[0]
    assert "attempt 2 of 3" in retried[0]


def test_a_unit_that_keeps_killing_its_worker_stops_the_run_naming_it_after_the_others_finish(tmp_path):
    import pytest

    from dnact_rl.runtime import UnitWorkerDied

    units = [{"x": i, "dir": str(tmp_path), "task": f"Task{i}-v0", "seeds": [3], "kill": "always" if i == 1 else None}
             for i in range(4)]
    with pytest.raises(UnitWorkerDied) as e:
        run_units_in_processes(_unit_that_may_kill_its_worker, workers=2, desc="toy units", retries=1)(units)
    assert str(e.value) == ("toy units: unit Task1-v0 seeds 3 killed its worker process on each of 2 attempts, last: SIGKILL "
                            "(signal 9: killed, e.g. by the out-of-memory killer); the other 3 unit(s) finished and are "
                            "kept: rerun the same command to resume")
    assert _runs(tmp_path, "start", 1) == 2 and [_runs(tmp_path, "done", i) for i in (0, 2, 3)] == [1, 1, 1]


def test_a_unit_error_propagates_and_the_units_not_started_are_cancelled(tmp_path):
    import pytest

    units = [{"x": i, "dir": str(tmp_path)} for i in range(2)] + [{"x": "bad", "dir": str(tmp_path)}]
    units += [{"x": i, "dir": str(tmp_path), "sleep": 0.5} for i in range(3, 9)]
    with pytest.raises(TypeError):
        run_units_in_processes(_unit_that_may_kill_its_worker, workers=2)(units)
    assert sum(_runs(tmp_path, "start", i) for i in range(3, 9)) < 6


def _page_faults_of_vote_head_steps(env: dict[str, str]) -> float:
    """Minor page faults per forward + backward of the tiny preset's point-vote head (16 × 512 points, 128 hidden:
    4 MB activations, allocated and freed every pass), in a fresh process."""
    import subprocess
    import sys

    code = """
import resource, torch, dnact_rl
from dnact_rl.modules.q_heads import PointVoteTranslationHead
torch.set_num_threads(1)
torch.manual_seed(0)
head = PointVoteTranslationHead(128, 35, 128, 0.25, film_dim=32)
fused, xyz, feats, lang = torch.randn(16, 128), torch.rand(16, 512, 3), torch.randn(16, 512, 35), torch.randn(16, 32)
def step():
    t, p, l = head(fused, xyz, feats, lang)
    (t.sum() + p.sum() + l.sum()).backward()
step(); step()
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0) / 5)
"""
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", code], env=clean | env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def test_freed_activations_stay_mapped_so_steps_take_fewer_page_faults(monkeypatch):
    import sys

    from dnact_rl import runtime

    if not sys.platform.startswith("linux"):
        assert runtime.retain_freed_memory() is False
        return
    retained = _page_faults_of_vote_head_steps({"DNACT_RETAIN_FREED_MEMORY": "1"})
    default = _page_faults_of_vote_head_steps({"DNACT_RETAIN_FREED_MEMORY": "0"})
    assert retained * 10 < default, (retained, default)  # measured: 0-205 vs 6,370-6,740 a pass
    monkeypatch.setenv("DNACT_RETAIN_FREED_MEMORY", "0")
    assert runtime.retain_freed_memory() is False
    monkeypatch.setenv("DNACT_RETAIN_FREED_MEMORY", "1")
    monkeypatch.setenv("MALLOC_ARENA_MAX", "2")  # the user's own glibc settings win
    assert runtime.retain_freed_memory() is False


def test_precision_resolves_to_an_autocast_dtype_with_a_reason():
    import torch

    from dnact_rl.runtime import autocast_dtype, native_bf16

    assert autocast_dtype("fp32")[0] is None
    assert autocast_dtype("bf16")[0] is torch.bfloat16
    native, why = native_bf16("cpu")
    dtype, reason = autocast_dtype("auto")
    assert (dtype is torch.bfloat16) == native and why in reason
    assert autocast_dtype("auto", "meta")[0] is None  # no native bf16 known there: float32
    assert "train.encoder_precision='fp32'" in autocast_dtype("fp32", setting="train.encoder_precision")[1]
    with pytest.raises(ValueError, match="precision"):
        autocast_dtype("fp16")
