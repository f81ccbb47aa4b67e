"""Keyframe dataset + replay buffer: documented keys/shapes/dtypes, deterministic points,
task-balanced batches, save/load."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from dnact_rl import keys
from dnact_rl.config import make_config
from dnact_rl.data.replay import (
    EPISODE_INDEX,
    TaskBalancedSampler,
    build_keyframe_dataset,
    load_replay_buffer,
    make_replay_buffer,
    save_replay_buffer,
)
from storage.demo_store import DemoStore

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "storage"))
from synthetic_demos import synthetic_episode  # noqa: E402

LANG_DIM = 6


def hash_encoder(texts: list[str]) -> torch.Tensor:
    """Small deterministic text encoder: a vector seeded by the text's bytes."""
    out = []
    for t in texts:
        g = torch.Generator().manual_seed(sum((i + 1) * b for i, b in enumerate(t.encode())) % (2**31))
        out.append(torch.randn(LANG_DIM, generator=g))
    return torch.stack(out)


@pytest.fixture
def store_dir(tmp_path):
    """3 tasks, unbalanced: task 0 has 4 episodes x 3 samples, task 1 one x 2, an outside env one x 5."""
    store = DemoStore(tmp_path / "demos")
    for s in range(4):
        store.write_episode(**synthetic_episode("Synthetic-A-v0", seed=s, task_id=0, variation=s % 2, num_keyframes=3))
    store.write_episode(**synthetic_episode("Synthetic-B-v0", seed=0, task_id=1, num_keyframes=2))
    store.write_episode(**synthetic_episode("Outside-C-v1", seed=0, task_id=-1, num_keyframes=5))
    return tmp_path / "demos"


def _cfg(**kw):
    return make_config("smoke", **{"pointnext.num_points": 64, "demos.action_seq_len": 4, "train.batch_size": 12,
                                   "train.buffer_storage": "memory", **kw})


def test_dataset_has_documented_keys_shapes_dtypes(store_dir):
    ds = build_keyframe_dataset(store_dir, _cfg(), hash_encoder)
    n = 4 * 3 + 2 + 5
    assert ds.batch_size == torch.Size([n])
    expect = {
        keys.POINTS: ((64, 3), torch.float32), keys.POINT_RGB: ((64, 3), torch.float32),
        keys.PROPRIO: ((18,), torch.float32), keys.LANG_EMB: ((LANG_DIM,), torch.float32),
        keys.TASK_ID: ((), torch.int64), keys.VARIATION: ((), torch.int64), keys.KEYFRAME_INDEX: ((), torch.int64),
        keys.ACTION: ((9,), torch.float32), keys.TARGET_TRANS: ((3,), torch.float32), keys.TARGET_ROT: ((3,), torch.int64),
        keys.TARGET_OPEN: ((), torch.int64), keys.TARGET_COLLISION: ((), torch.int64), keys.ACTION_SEQ: ((4, 9), torch.float32),
        keys.POINT_MAP: ((2, 16, 16, 3), torch.float32), keys.POINT_MASK: ((2, 16, 16), torch.bool), keys.RGB: ((2, 16, 16, 3), torch.uint8),
        EPISODE_INDEX: ((), torch.int64),
    }
    assert set(ds.keys()) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert tuple(ds[k].shape[1:]) == shape and ds[k].dtype == dtype, (k, ds[k].shape, ds[k].dtype)
    # the outside env gets the next free task id; same instruction -> same embedding
    assert sorted(torch.unique(ds[keys.TASK_ID]).tolist()) == [0, 1, 2]
    assert ds[keys.POINT_RGB].min() >= 0 and ds[keys.POINT_RGB].max() <= 1
    assert (ds[keys.POINTS][..., 2].abs() < 1e-4).all()  # every sampled point is on the table plane
    slim = build_keyframe_dataset(store_dir, _cfg(), hash_encoder, include_images=False)
    assert keys.RGB not in slim.keys() and torch.equal(slim[keys.POINTS], ds[keys.POINTS])


def test_points_are_deterministic_per_keyframe_whatever_the_dataset(store_dir):
    cfg = _cfg()
    full = build_keyframe_dataset(store_dir, cfg, hash_encoder)
    only_b = build_keyframe_dataset(store_dir, cfg, hash_encoder, tasks=["Synthetic-B-v0"])
    b_rows = full[keys.TASK_ID] == 1
    assert torch.equal(full[keys.POINTS][b_rows], only_b[keys.POINTS])
    other_seed = build_keyframe_dataset(store_dir, _cfg(**{"train.seed": 1}), hash_encoder, tasks=["Synthetic-B-v0"])
    assert not torch.equal(other_seed[keys.POINTS], only_b[keys.POINTS])


def test_batches_are_task_balanced(store_dir):
    cfg = _cfg()
    ds = build_keyframe_dataset(store_dir, cfg, hash_encoder, include_images=False)
    rb = make_replay_buffer(ds, cfg)
    counts = torch.zeros(3)
    for _ in range(200):
        batch = rb.sample()
        assert batch.batch_size == torch.Size([12])
        c = torch.bincount(batch[keys.TASK_ID], minlength=3)
        assert c.tolist() == [4, 4, 4]  # 12 = 3 tasks x 4, exactly, although task 0 has 12 rows and task 1 two
        counts += c
    # with a remainder, each task still gets floor or ceil and all are equally likely over batches
    sampler = TaskBalancedSampler(ds[keys.TASK_ID])
    sampler._rng = torch.Generator().manual_seed(0)
    tot = torch.zeros(3)
    for _ in range(3000):
        idx, _ = sampler.sample(rb._storage, 7)
        c = torch.bincount(ds[keys.TASK_ID][idx], minlength=3)
        assert set(c.tolist()) <= {2, 3}
        tot += c
    assert (tot / tot.sum() - 1 / 3).abs().max() < 0.02
    # uniform sampling would give task 0 its 12/19 share; the within-task draw covers every row
    assert len(set(torch.cat([rb.sample()["index"] for _ in range(100)]).tolist())) == len(ds)


def test_sampling_is_reproducible_with_the_seed(store_dir):
    cfg = _cfg()
    ds = build_keyframe_dataset(store_dir, cfg, hash_encoder, include_images=False)
    a = make_replay_buffer(ds, cfg, seed=3).sample()["index"]
    b = make_replay_buffer(ds, cfg, seed=3).sample()["index"]
    assert torch.equal(a, b)


@pytest.mark.parametrize("storage", ["memory", "memmap"])
def test_replay_buffer_save_load_round_trip(store_dir, tmp_path, storage):
    cfg = _cfg(**{"train.buffer_storage": storage})
    ds = build_keyframe_dataset(store_dir, cfg, hash_encoder, include_images=False)
    rb = make_replay_buffer(ds, cfg, path=tmp_path / "rb_scratch")
    save_replay_buffer(rb, tmp_path / "saved")
    back = load_replay_buffer(tmp_path / "saved", cfg)
    assert len(back) == len(rb) == len(ds)
    assert torch.equal(back[:][keys.POINTS], ds[keys.POINTS])
    # the generator state is saved too: both continue with the same random stream
    batch = back.sample()
    assert torch.equal(rb.sample()["index"], batch["index"])
    assert torch.bincount(batch[keys.TASK_ID], minlength=3).tolist() == [4, 4, 4]


def test_memmap_dataset_folder(store_dir, tmp_path):
    ds = build_keyframe_dataset(store_dir, _cfg(), hash_encoder, out_dir=tmp_path / "ds")
    assert ds.is_memmap() and (tmp_path / "ds").is_dir()
    with pytest.raises(FileExistsError, match="not empty"):
        build_keyframe_dataset(store_dir, _cfg(), hash_encoder, out_dir=tmp_path / "ds")


def test_corrupt_episode_is_named_or_left_out(store_dir):
    from storage.demo_store import DemoStoreError

    path = DemoStore(store_dir).path_of("Synthetic-A-v0/seed000002")
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(DemoStoreError, match="seed000002"):
        build_keyframe_dataset(store_dir, _cfg(), hash_encoder)
    ds = build_keyframe_dataset(store_dir, _cfg(), hash_encoder, skip_corrupt=True, include_images=False)
    assert ds.batch_size[0] == 3 * 3 + 2 + 5


def test_bad_inputs_are_named(store_dir, tmp_path):
    with pytest.raises(KeyError, match="no episodes of"):
        build_keyframe_dataset(store_dir, _cfg(), hash_encoder, tasks=["Nope-v0"])
    with pytest.raises(ValueError, match="no episodes"):
        build_keyframe_dataset(tmp_path / "empty", _cfg(), hash_encoder)
    with pytest.raises(ValueError, match=r"language_encoder must return a \(B, L\) tensor"):
        build_keyframe_dataset(store_dir, _cfg(), lambda texts: torch.zeros(3))
    with pytest.raises(FileNotFoundError, match="not a saved replay buffer"):
        load_replay_buffer(tmp_path, _cfg())
