"""Carried-object annotations (``policy.carry_frame``) of a real expert demo: which keyframes carry the stick,
where its tip is, and that the carry-frame composition gives the stored TCP target back."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from dnact_rl import keys
from dnact_rl.config import make_config
from dnact_rl.geometry import carried_tcp_position
from dnact_rl.rotation import bins_to_quaternion

TASK = "DNAct-DragStick-v0"  # grasp the L-stick (samples 0-2), carry it over the cube, lower it, drag (3-5)


@pytest.fixture(scope="module")
def drag_stick_store(tmp_path_factory):
    from dnact_rl.data.collect import collect_demos

    out = tmp_path_factory.mktemp("carry") / "demos"
    collect_demos(make_config("smoke", **{"demos.demos_per_task": 1}), out, tasks=[TASK], progress=False)
    return out


def test_the_carried_keyframes_of_a_drag_stick_demo_compose_back_to_their_targets(drag_stick_store):
    from dnact_rl.data.carry import CarryAnnotator
    from storage.demo_store import DemoStore

    store = DemoStore(drag_stick_store)
    ep = store.load_episode(store.episode_ids()[0])
    with CarryAnnotator() as annotate:
        ann = annotate(ep)
    kf = ep.keyframes
    carried = ann[keys.CARRIED]
    assert carried.dtype == torch.bool and carried.tolist() == [False, False, False, True, True, True]
    assert ann[keys.TIP_NOW].shape == ann[keys.TIP_TARGET].shape == (6, 3)
    # nothing carried: the tip is the TCP, its target the TCP target (the composition is the vote itself)
    assert torch.equal(ann[keys.TIP_NOW][~carried], kf[keys.PROPRIO][~carried, :3])
    assert torch.equal(ann[keys.TIP_TARGET][~carried], kf[keys.TARGET_TRANS][~carried])
    # carried: the tip is the hook's far corner, ~22 cm from the TCP, and the same everywhere on the carry
    lever = (ann[keys.TIP_NOW] - kf[keys.PROPRIO][:, :3]).norm(dim=-1)[carried]
    assert (lever > 0.2).all() and (lever - lever[0]).abs().max() < 0.01
    # the TCP target composed from the tip's target and the rotations is the stored target, within 5 mm with the
    # target's own orientation and within 1 cm with its 5° bins (what the loss teacher-forces)
    prop = kf[keys.PROPRIO]
    for q_target, tol in ((kf[keys.ACTION][:, 3:7], 0.005), (bins_to_quaternion(kf[keys.TARGET_ROT], 72), 0.01)):
        tcp = carried_tcp_position(ann[keys.TIP_TARGET], ann[keys.TIP_NOW], prop[:, :3], prop[:, 3:7], q_target)
        assert (tcp - kf[keys.TARGET_TRANS]).norm(dim=-1).max() < tol


def test_the_dataset_has_the_annotations_only_with_the_carry_frame(drag_stick_store):
    from dnact_rl.data.replay import build_keyframe_dataset

    encoder = lambda texts: torch.ones(len(texts), 4)  # noqa: E731
    off = build_keyframe_dataset(drag_stick_store, make_config("smoke"), encoder, include_images=False)
    on = build_keyframe_dataset(drag_stick_store, make_config("smoke", **{"policy.carry_frame": True}), encoder, include_images=False)
    assert not set(keys.CARRY_KEYS) & set(off.keys())
    assert set(on.keys()) == set(off.keys()) | set(keys.CARRY_KEYS)
    assert all(torch.equal(on[k], off[k]) for k in off.keys())
    assert on[keys.CARRIED].dtype == torch.bool and on[keys.TIP_TARGET].dtype == torch.float32
    assert on[keys.CARRIED].tolist() == [False, False, False, True, True, True]


def test_an_episode_without_expert_sim_states_is_refused(tmp_path):
    from dnact_rl.data.carry import CarryAnnotator
    from storage.demo_store import DemoStore

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "storage"))
    from synthetic_demos import synthetic_episode

    store = DemoStore(tmp_path / "demos")
    store.write_episode(**synthetic_episode("Synthetic-A-v0", seed=0, num_keyframes=2))
    with CarryAnnotator() as annotate, pytest.raises(ValueError, match="policy.carry_frame: episode Synthetic-A-v0/seed000000"):
        annotate(store.load_episode("Synthetic-A-v0/seed000000"))
