from __future__ import annotations

import pytest
import torch

from storage.checkpoints import CheckpointError, latest_checkpoint, load_checkpoint, rng_state, save_checkpoint, set_rng_state


def test_checkpoint_round_trip_with_optimizer_and_rng(tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters())
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    state = {"model": model.state_dict(), "optim": opt.state_dict(), "rng": rng_state(), "step": 7}
    save_checkpoint(tmp_path / "step_000007", state, meta={"preset": "tiny"})
    loaded, meta = load_checkpoint(tmp_path / "step_000007")
    assert meta == {"preset": "tiny"} and loaded["step"] == 7
    m2 = torch.nn.Linear(3, 2)
    m2.load_state_dict(loaded["model"])
    o2 = torch.optim.Adam(m2.parameters())
    o2.load_state_dict(loaded["optim"])
    assert torch.equal(m2.weight, model.weight)
    assert torch.equal(o2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    set_rng_state(loaded["rng"])
    a = torch.rand(3)
    set_rng_state(loaded["rng"])
    assert torch.equal(a, torch.rand(3))


def test_corrupt_checkpoint_names_path(tmp_path):
    p = save_checkpoint(tmp_path / "step_000001", {"w": torch.ones(2)})
    (p / "tensors.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="step_000001"):
        load_checkpoint(p)


def test_latest_checkpoint_ignores_incomplete(tmp_path):
    save_checkpoint(tmp_path / "step_000002", {"w": torch.ones(1)})
    (tmp_path / "step_000009").mkdir()  # half-written: no files
    assert latest_checkpoint(tmp_path).name == "step_000002"


def test_a_failed_write_keeps_the_previous_checkpoint_and_names_it(tmp_path, full_disk, monkeypatch):
    import errno
    import os

    p = save_checkpoint(tmp_path / "step_000001", {"w": torch.ones(2)})
    full_disk()
    with pytest.raises(OSError) as e:
        save_checkpoint(p, {"w": torch.zeros(2)})
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(p)
    assert torch.equal(load_checkpoint(p)[0]["w"], torch.ones(2))
    assert sorted(q.name for q in tmp_path.iterdir()) == ["step_000001"]  # no temporary folder left
    # the new checkpoint written, but its rename into place fails: the previous one is put back
    monkeypatch.undo()
    real = os.replace

    def replace(src, dst):
        if str(src).startswith(str(tmp_path / ".step_000001.")) and not str(src).endswith(".old"):
            raise OSError(errno.EROFS, "Read-only file system", str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError) as e:
        save_checkpoint(p, {"w": torch.zeros(2)})
    assert e.value.errno == errno.EROFS and e.value.filename == str(p)
    assert torch.equal(load_checkpoint(p)[0]["w"], torch.ones(2))
    assert sorted(q.name for q in tmp_path.iterdir()) == ["step_000001"]
