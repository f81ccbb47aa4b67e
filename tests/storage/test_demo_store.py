"""Demo store: round trip, derived keys, atomicity, no duplicates, named errors for corrupt files."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from dnact_rl import keys
from dnact_rl.rotation import quaternion_to_bins
from storage.demo_store import DemoStore, DemoStoreError
from synthetic_demos import BOUNDS, synthetic_episode


def test_write_load_round_trip_with_derived_keys(tmp_path):
    store = DemoStore(tmp_path)
    ep = synthetic_episode(num_keyframes=3)
    store.write_episode(**ep)
    assert store.episode_ids() == [ep["episode_id"]]
    got = store.load_episode(ep["episode_id"])
    K = 3
    kf = got.keyframes
    assert kf.batch_size == torch.Size([K])
    for k in keys.OBSERVATION_KEYS + keys.TARGET_KEYS + (keys.ACTION,):
        assert k in kf.keys(), k
    for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS, keys.PROPRIO, keys.ACTION):
        assert np.array_equal(kf[k].numpy(), ep["keyframes"][k]), k
    assert kf[keys.RGB].dtype == torch.uint8
    # point map derived from depth: the table plane z = 0 under cameras 1 m up
    assert kf[keys.POINT_MAP].shape == (K, 2, 16, 16, 3)
    mask = kf[keys.POINT_MASK]
    assert mask.dtype == torch.bool and not bool(mask[:, :, 0, 0].any()) and int(mask.sum()) == K * 2 * (256 - 1)
    assert torch.allclose(kf[keys.POINT_MAP][..., 2][mask], torch.zeros(()), atol=1e-5)
    # targets come from the stored next-keyframe action
    a = torch.from_numpy(ep["keyframes"][keys.ACTION])
    assert torch.equal(kf[keys.TARGET_TRANS], a[:, :3])
    assert torch.equal(kf[keys.TARGET_ROT], quaternion_to_bins(a[:, 3:7]))
    assert kf[keys.TARGET_OPEN].tolist() == [1, 1, 0] and kf[keys.TARGET_OPEN].dtype == torch.int64
    assert kf[keys.ACTION_SEQ].shape == (K, 4, 9)
    assert kf[keys.TASK_ID].tolist() == [0] * K and kf[keys.VARIATION].dtype == torch.int64
    assert got.steps.batch_size == torch.Size([40]) and torch.equal(got.steps["qvel"], torch.from_numpy(ep["steps"]["qvel"]))
    for k in ("env_id", "env_kwargs", "seed", "variation", "instruction"):
        assert got.meta[k] == json.loads(json.dumps(ep["meta"][k]))
    # horizon override at load
    assert store.load_episode(ep["episode_id"], action_seq_len=2).keyframes[keys.ACTION_SEQ].shape == (K, 2, 9)


def test_existing_episode_is_not_duplicated(tmp_path):
    store = DemoStore(tmp_path)
    ep = synthetic_episode()
    store.write_episode(**ep)
    with pytest.raises(DemoStoreError, match="already exists"):
        store.write_episode(**ep)
    store.write_episode(**ep, overwrite=True)
    assert len(store) == 1


def test_interrupted_write_leaves_no_partial_episode(tmp_path, monkeypatch):
    import safetensors.torch as st

    store = DemoStore(tmp_path)
    store.write_episode(**synthetic_episode(seed=0))
    real = st.save_file

    def dying_save(tensors, filename, metadata=None):
        with open(filename, "wb") as f:  # half a file, then the process "dies"
            f.write(b"\x00" * 100)
        raise KeyboardInterrupt

    monkeypatch.setattr(st, "save_file", dying_save)
    with pytest.raises(KeyboardInterrupt):
        store.write_episode(**synthetic_episode(seed=1))
    monkeypatch.setattr(st, "save_file", real)
    assert store.episode_ids() == ["Synthetic-A-v0/seed000000"]
    leftovers = [p for p in tmp_path.rglob("*") if p.is_file() and p.suffix == ".tmp"]
    assert leftovers == []
    assert store.verify() == {}


def test_truncated_file_names_itself_and_others_still_load(tmp_path):
    store = DemoStore(tmp_path)
    for s in range(3):
        store.write_episode(**synthetic_episode(seed=s))
    bad = store.path_of("Synthetic-A-v0/seed000001")
    size = bad.stat().st_size
    with open(bad, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(DemoStoreError, match=str(bad)):
        store.load_episode("Synthetic-A-v0/seed000001")
    assert set(store.verify()) == {"Synthetic-A-v0/seed000001"}
    for s in (0, 2):
        assert store.load_episode(f"Synthetic-A-v0/seed{s:06d}").keyframes.batch_size[0] == 3


def test_flipped_byte_fails_checksum(tmp_path):
    store = DemoStore(tmp_path)
    ep = synthetic_episode()
    store.write_episode(**ep)
    path = store.path_of(ep["episode_id"])
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # inside the last tensor's bytes
    path.write_bytes(bytes(data))
    with pytest.raises(DemoStoreError, match=r"checksum mismatch"):
        store.load_episode(ep["episode_id"])


def test_garbage_and_wrong_version_are_named(tmp_path):
    store = DemoStore(tmp_path)
    ep = synthetic_episode()
    store.write_episode(**ep)
    path = store.path_of(ep["episode_id"])
    path.write_bytes(b"not a safetensors file at all")
    with pytest.raises(DemoStoreError, match="corrupt or truncated"):
        store.load_episode(ep["episode_id"])
    (tmp_path / "STORE.json").write_text(json.dumps({"format": "dnact-demo-store", "version": 99}))
    with pytest.raises(DemoStoreError, match="version 99"):
        DemoStore(tmp_path)
    with pytest.raises(DemoStoreError, match="does not exist"):
        DemoStore(tmp_path / "new").load_episode("Synthetic-A-v0/seed000123")


def test_failed_attempt_markers(tmp_path):
    store = DemoStore(tmp_path)
    store.mark_failed("Synthetic-A-v0/seed000004", {"reason": "planner failed"})
    assert store.is_failed("Synthetic-A-v0/seed000004") and not store.is_failed("Synthetic-A-v0/seed000005")
    assert store.failed_ids() == ["Synthetic-A-v0/seed000004"]
    assert store.episode_ids() == []


def test_bad_ids_and_payloads_are_named(tmp_path):
    store = DemoStore(tmp_path)
    ep = synthetic_episode()
    with pytest.raises(ValueError, match="episode id"):
        store.write_episode(**{**ep, "episode_id": "no slash"})
    bad = dict(ep["keyframes"])
    del bad[keys.DEPTH]
    with pytest.raises(ValueError, match=r"keyframes are missing \['depth'\]"):
        store.write_episode(**{**ep, "keyframes": bad})
    bad = dict(ep["keyframes"], action=np.zeros((3, 8), np.float32))
    with pytest.raises(ValueError, match=r"keyframes.action must be \(K, 9\)"):
        store.write_episode(**{**ep, "keyframes": bad})
    with pytest.raises(ValueError, match="meta is missing"):
        store.write_episode(**{**ep, "meta": {"env_id": "x"}})
    assert store.episode_ids() == []


def test_demos_info_cli_reports_counts_and_corrupt_files(tmp_path, capsys):
    from dnact_rl.cli import main

    store = DemoStore(tmp_path)
    for s in range(2):
        store.write_episode(**synthetic_episode(seed=s))
    assert main(["demos-info", str(tmp_path)]) == 0
    assert "Synthetic-A-v0: 2 episodes, 6 keyframe samples, 0 failed attempts" in capsys.readouterr().out
    bad = store.path_of("Synthetic-A-v0/seed000001")
    bad.write_bytes(bad.read_bytes()[:-7])
    assert main(["demos-info", str(tmp_path)]) == 1
    assert f"CORRUPT Synthetic-A-v0/seed000001: episode file {bad}" in capsys.readouterr().out


def test_an_older_episode_holding_intermediate_rows_still_loads(tmp_path):
    """Stores written while PerAct's demo augmentation existed hold ``intermediate.<key>`` rows: they load, without them."""
    from safetensors.torch import save_file

    from storage.demo_store import _META_KEY, _sha256

    store = DemoStore(tmp_path)
    ep = synthetic_episode(num_keyframes=3)
    path = store.write_episode(**ep)
    doc, tensors = store.load_raw(ep["episode_id"])
    for k in (keys.RGB, keys.KEYFRAME_INDEX, keys.ACTION):
        tensors[f"intermediate.{k}"] = tensors[f"keyframes.{k}"][[0, 2]].clone()
    doc["meta"]["num_intermediate_samples"] = 2
    doc["checksums"] = {k: _sha256(t) for k, t in tensors.items()}
    save_file(tensors, str(path), metadata={_META_KEY: json.dumps(doc)})
    assert store.verify() == {}
    got = store.load_episode(ep["episode_id"])
    assert got.keyframes.batch_size == torch.Size([3])
    assert np.array_equal(got.keyframes[keys.RGB].numpy(), ep["keyframes"][keys.RGB])


def test_a_full_disk_is_an_os_error_naming_the_episode_and_the_store_stays_as_it_was(tmp_path, full_disk):
    import errno

    from dnact_rl.errors import one_line

    store = DemoStore(tmp_path)
    store.write_episode(**synthetic_episode(seed=0))
    full_disk()
    with pytest.raises(OSError) as e:
        store.write_episode(**synthetic_episode(seed=1))
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(store.path_of("Synthetic-A-v0/seed000001"))
    assert e.value.needed_bytes > 0
    line = one_line(e.value)
    assert line.startswith(f"no space left on device writing {store.path_of('Synthetic-A-v0/seed000001')} (errno 28, needs ")
    assert "free space and rerun the same command to resume" in line
    assert store.episode_ids() == ["Synthetic-A-v0/seed000000"]
    assert [p for p in tmp_path.rglob("*") if p.suffix == ".tmp"] == []
    assert store.verify() == {}
