"""The ``dnact`` command line: one line and exit 1 for every project error, usage errors exit 2, ``--json`` alone on stdout."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))
from test_diagnose import _write_store, small_checkpoint  # noqa: E402,F401  (fixture)

BAD_SET = ["--set", "train.batch_size=-1"]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, small_checkpoint):  # noqa: F811
    root = tmp_path_factory.mktemp("cli")
    store = _write_store(root / "store", range(0, 2))
    bad_ck = root / "bad_ck"
    shutil.copytree(small_checkpoint, bad_ck)
    (bad_ck / "tensors.safetensors").write_bytes(b"not a safetensors file")
    bad_store = root / "bad_store"
    shutil.copytree(store, bad_store)
    victim = next((bad_store / "episodes" / "Synthetic-A-v0").glob("*.safetensors"))
    victim.write_bytes(victim.read_bytes()[:200])
    return {"root": root, "store": store, "ck": small_checkpoint, "bad_ck": bad_ck, "bad_store": bad_store, "victim": victim.name}


#: (command line, what the one line must name); ``{name}`` is filled from the ``inputs`` fixture.
CASES = {
    "train/set": ("train --demos {store} --out {root}/t --lfs --preset smoke " + " ".join(BAD_SET), "train.batch_size"),
    "train/store": ("train --demos {bad_store} --out {root}/t --lfs --preset smoke --set demos.tasks=[] --no-progress", "{victim}"),
    "train/task": ("train --demos {store} --out {root}/t --lfs --preset smoke --set demos.tasks=[\"Nope-v0\"]", "Nope-v0"),
    "train/checkpoint": ("train --demos {store} --out {root}/t --encoder {bad_ck} --preset smoke", "bad_ck"),
    "pretrain/set": ("pretrain --demos {store} --features {root} --out {root}/p " + " ".join(BAD_SET), "train.batch_size"),
    "evaluate/set": ("evaluate --oracle --workdir {root}/e " + " ".join(BAD_SET), "train.batch_size"),
    "evaluate/task": ("evaluate --oracle --preset smoke --workdir {root}/e --tasks DNAct-Nope-v0", "DNAct-Nope-v0"),
    "evaluate/checkpoint": ("evaluate --checkpoint {bad_ck} --workdir {root}/e", "bad_ck"),
    "diagnose/checkpoint": ("diagnose --checkpoint {bad_ck} --demos {store} --out {root}/d", "bad_ck"),
    "diagnose/store": ("diagnose --checkpoint {ck} --demos {bad_store} --out {root}/d", "{victim}"),
    "diagnose/folder": ("diagnose --checkpoint {ck} --demos {root}/missing --out {root}/d", "missing"),
    "diagnose/task": ("diagnose --checkpoint {ck} --demos {store} --tasks Nope-v0 --out {root}/d", "Nope-v0"),
    "diagnose/nothing": ("diagnose --checkpoint {ck} --out {root}/d", "--rollouts"),
    "diagnose/rollouts": ("diagnose --checkpoint {ck} --rollouts -1 --out {root}/d", "--rollouts"),
    "diagnose/rollout-task": ("diagnose --checkpoint {ck} --rollouts 1 --tasks DNAct-Nope-v0 --out {root}/d", "DNAct-Nope-v0"),
    "diagnose/train-split": ("diagnose --checkpoint {ck} --rollouts 1 --split train --out {root}/d", "--demos"),
    "collect/set": ("collect --out {root}/c " + " ".join(BAD_SET), "train.batch_size"),
    "collect/task": ("collect --out {root}/c --preset smoke --tasks DNAct-Nope-v0", "DNAct-Nope-v0"),
    "extract-features/set": ("extract-features --demos {store} --out {root}/f " + " ".join(BAD_SET), "train.batch_size"),
    "params/set": ("params " + " ".join(BAD_SET), "train.batch_size"),
    "compare/set": ("compare --workdir {root}/cmp --no-track " + " ".join(BAD_SET), "train.batch_size"),
    "config/set": ("config show " + " ".join(BAD_SET), "train.batch_size"),
    "pipeline/set": ("pipeline --workdir {root}/pl " + " ".join(BAD_SET), "train.batch_size"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_project_error_is_one_line_naming_the_value_and_exit_1(case, inputs, capsys):
    from dnact_rl.cli import main

    line, named = CASES[case]
    argv = line.format(**inputs).split()
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith(f"dnact {argv[0]}: ")]  # (model loaders may draw bars too)
    assert rc == 1, (case, err[-2000:])
    assert "Traceback" not in err and len(lines) == 1 and named.format(**inputs) in lines[0], (case, err[-2000:])


def test_bare_dnact_prints_the_help_and_exits_2():
    out = subprocess.run([sys.executable, "-m", "dnact_rl"], capture_output=True, text=True)
    assert out.returncode == 2 and "COMMAND" in out.stderr and out.stdout == ""


def test_usage_errors_exit_2(inputs, capsys):
    from dnact_rl.cli import main

    assert main(["train", "--demos", str(inputs["store"]), "--out", str(inputs["root"] / "t"), "--preset", "smoke"]) == 2
    assert "--encoder CKPT is required" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["train", "--bogus"])
    assert e.value.code == 2


@pytest.mark.parametrize("uri", [None, "sqlite:////elsewhere/shared.db"])
def test_compare_names_the_tracking_store_its_runs_went_to(uri, tmp_path, capsys, monkeypatch):
    import types

    import dnact_rl.compare
    from dnact_rl.cli import main

    seen = {}

    def fake_compare(cfg, methods, workdir, **kw):  # the comparison itself is tested in test_compare.py
        seen["uri"] = cfg.tracking.tracking_uri
        (tmp_path / "eval").mkdir(exist_ok=True)
        return types.SimpleNamespace(markdown="", tables={"ablation": {"md": tmp_path / "eval" / "ablation.md"}},
                                     mlflow_run_id="abc123", failures={})

    monkeypatch.setattr(dnact_rl.compare, "compare_methods", fake_compare)
    argv = ["compare", "--preset", "smoke", "--methods", "dnact", "--workdir", str(tmp_path / "w")]
    assert main(argv + (["--tracking-uri", uri] if uri else [])) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("MLflow parent run abc123")]
    expected = uri or f"sqlite:///{(tmp_path / 'w').resolve() / 'mlflow.db'}"
    assert seen["uri"] == uri and len(line) == 1 and line[0].endswith(f"--backend-store-uri {expected})"), line


def test_ablation_flags_and_set_build_the_same_config_on_a_command_and_in_the_pipeline():
    from dnact_rl.cli import build_parser
    from dnact_rl.cli.common import make_command_config
    from flows.dnact_pipeline import pipeline_config

    args = build_parser().parse_args(["params", "--preset", "smoke", "--lfs", "--no-diffusion", "--set", "train.lr=0.5"])
    cli_cfg = make_command_config(args)
    flow_cfg = pipeline_config("smoke", lfs=True, no_diffusion=True, overrides={"train.lr": 0.5})
    assert cli_cfg.to_dict() == flow_cfg.to_dict()
    assert not cli_cfg.variant.use_pretrained_encoder and not cli_cfg.variant.use_diffusion and cli_cfg.train.lr == 0.5


def test_train_json_is_the_only_thing_on_stdout(inputs):
    cmd = [sys.executable, "-m", "dnact_rl", "train", "--demos", str(inputs["store"]), "--out", str(inputs["root"] / "tj"),
           "--lfs", "--preset", "smoke", "--set", "demos.tasks=[]", "train.iterations=1", "train.checkpoint_every=1",
           "train.buffer_storage=\"memory\"", "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    doc = json.loads(out.stdout)  # the whole of stdout is one JSON document
    assert Path(doc["checkpoint"]).is_dir()


#: Writing commands on a folder another process is writing: {folder} is the held folder (or one below it).
BUSY = {
    "collect": "collect --out {folder} --preset smoke --tasks DNAct-SlideBlock-v0 --no-progress",
    "train": "train --demos {store} --out {folder} --lfs --preset smoke --set demos.tasks=[] --no-progress",
    "evaluate": "evaluate --oracle --preset smoke --tasks DNAct-SlideBlock-v0 --workdir {folder} --no-progress",
    "compare": "compare --workdir {folder} --no-track --preset smoke --methods dnact",
    "pipeline": "pipeline --workdir {folder} --preset smoke",
}


@pytest.mark.parametrize("command", sorted(BUSY))
def test_a_second_writer_of_a_folder_stops_at_once_with_one_line_naming_the_first(command, inputs, tmp_path, capsys):
    import time

    from dnact_rl.cli import main
    from test_locks import held_by_another_process

    folder = tmp_path / "busy"
    argv = BUSY[command].format(folder=folder, store=inputs["store"]).split()
    with held_by_another_process(folder) as pid:
        t0 = time.perf_counter()
        rc = main(argv)
        seconds = time.perf_counter() - t0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err, err[-2000:]
    assert lines[0].startswith(f"dnact {command}: {folder}") and f"another process" in lines[0], lines[0]
    assert f"pid {pid} on " in lines[0] and f"dnact collect --out {folder}" in lines[0], lines[0]
    assert seconds < 15, seconds  # before any simulator, model or Prefect server starts


def _collect_synthetic(n_ok: int):
    """A stand-in for ``collect_demos`` that writes synthetic episodes through the real demo store."""
    def collect_demos(cfg, out_dir, tasks=None, progress=True, retry_failed=False, **kwargs):
        sys.path.insert(0, str(TESTS / "storage"))
        from synthetic_demos import synthetic_episode

        from storage.demo_store import DemoStore

        store = DemoStore(out_dir)
        for seed in range(n_ok + 1):
            ep = synthetic_episode(seed=seed)
            if ep["episode_id"] not in store:
                store.write_episode(**ep)
        raise AssertionError("the last write should have failed")
    return collect_demos


def test_a_full_disk_while_collecting_is_one_line_and_exit_1_and_the_store_keeps_its_episodes(tmp_path, capsys, monkeypatch,
                                                                                              full_disk):
    import dnact_rl.data.collect as collect
    from dnact_rl.cli import main
    from storage.demo_store import DemoStore

    out = tmp_path / "store"
    monkeypatch.setattr(collect, "collect_demos", _collect_synthetic(n_ok=2))
    full_disk(after=2)  # the third episode meets a full disk
    rc = main(["collect", "--out", str(out), "--preset", "smoke", "--no-progress"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    victim = out / "episodes" / "Synthetic-A-v0" / "seed000002.safetensors"
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err, err[-2000:]
    assert lines[0].startswith(f"dnact collect: no space left on device writing {victim} (errno 28, needs ")
    assert lines[0].endswith("; free space and rerun the same command to resume")
    store = DemoStore(out)
    assert store.episode_ids() == ["Synthetic-A-v0/seed000000", "Synthetic-A-v0/seed000001"] and store.verify() == {}
    assert not [p for p in out.rglob("*") if p.suffix == ".tmp" or p.name == ".dnact.lock"]


def test_a_read_only_output_folder_is_one_line_and_exit_1(tmp_path, capsys, read_only):
    from dnact_rl.cli import main

    ro = tmp_path / "ro"
    read_only(ro)
    rc = main(["collect", "--out", str(ro), "--preset", "smoke", "--tasks", "DNAct-SlideBlock-v0", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err == f"dnact collect: read-only file system writing {ro} (errno 30); write to another folder (or " \
                              f"remount it writable) and rerun the same command\n"


def test_the_main_job_reports_a_full_disk_on_one_line_and_releases_its_workdir(tmp_path, capsys, monkeypatch):
    import errno

    import flows.dnact_pipeline as pipeline_flow
    from flows.full_pipeline import main

    def full(cfg, workdir, tracking_uri=None):
        err = OSError(errno.ENOSPC, "No space left on device", str(Path(workdir) / "train" / "x" / "tensors.safetensors"))
        raise err

    monkeypatch.setattr(pipeline_flow, "run_pipeline", full)
    rc = main(["--workdir", str(tmp_path / "w"), "--preset", "smoke"])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith(f"pipeline: no space left on device writing {tmp_path / 'w' / 'train'}") \
        and err.count("\n") == 1, err
    assert not (tmp_path / "w" / ".dnact.lock").exists()
