from __future__ import annotations

import importlib.util
from pathlib import Path

from PIL import Image

from dnact_rl.cli import main


def _synthetic_demos():
    spec = importlib.util.spec_from_file_location("synthetic_demos", Path(__file__).parents[1] / "storage" / "synthetic_demos.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_extract_features_cli_builds_reuses_and_draws(tmp_path, capsys):
    from storage.demo_store import DemoStore

    store = DemoStore(tmp_path / "demos")
    store.write_episode(**_synthetic_demos().synthetic_episode(seed=0, num_keyframes=2, size=16))
    args = ["extract-features", "--demos", str(tmp_path / "demos"), "--out", str(tmp_path / "feat"), "--preset", "smoke",
            "--feature-dim", "8", "--no-progress", "--png", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "computed 1 episodes" in out and "reused 0" in out
    pngs = sorted((tmp_path / "feat" / "pca").glob("*.png"))
    assert len(pngs) == 2  # one per camera
    assert Image.open(pngs[0]).size == (16 * (16 * 2 + 2), 16 * 16)  # image | PCA, enlarged to 256 px high
    assert main(args) == 0
    assert "computed 0 episodes" in capsys.readouterr().out


def test_extract_features_cli_refuses_a_cache_of_another_config(tmp_path, capsys):
    from storage.demo_store import DemoStore

    store = DemoStore(tmp_path / "demos")
    store.write_episode(**_synthetic_demos().synthetic_episode(seed=0, num_keyframes=2, size=16))
    base = ["extract-features", "--demos", str(tmp_path / "demos"), "--out", str(tmp_path / "feat"), "--preset", "smoke",
            "--no-progress", "--png", "0"]
    assert main(base + ["--feature-dim", "8"]) == 0
    assert main(base + ["--feature-dim", "4"]) == 1
    assert "config hash" in capsys.readouterr().err
    assert main(base + ["--feature-dim", "4", "--rebuild"]) == 0
