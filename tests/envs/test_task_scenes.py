"""Scene and success properties of each task, parametrised over the registry (TASKS + GENERALIZATION).

What the suite-wide tests (tests/envs/test_tasks.py) cannot check generically: the instruction
must name something that exists in the scene (with that colour / size / place), the target must
not be given away by its position, and the success check must accept the solved scene and reject
near misses. Each training task registers its checks in :data:`SCENE_CHECKS`; every
generalization variant runs the checks of the task it generalises (it keeps that task's language
and success), and a registered task with neither checks here nor an entry in
:data:`EXPERT_CHECKED` fails :func:`test_every_task_has_scene_checks`. Scenes are solved by
placing objects directly (no motion planning), so these tests are fast; the experts are exercised
by tests/envs/test_experts.py. The variants' own differences are checked at the end.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import envs.tasks as suite  # (registers the envs)
from dnact_rl.geometry import local_to_world, world_to_local, yaw_quat
from envs.spec import COLOR_NAMES, SIZES, color_rgba
from envs.tasks._builders import place_discs

SEEDS = (0, 1, 2, 3, 4, 5)
ALL_TASKS = {**suite.TASKS, **suite.GENERALIZATION}

#: training env id -> {check name: check(env)}; filled by :func:`scene_check`.
SCENE_CHECKS: dict[str, dict[str, Callable[[Any], None]]] = {}
#: Training tasks whose success check is exercised by their experts only (tests/envs/test_experts.py).
EXPERT_CHECKED = ("DNAct-PutInDrawer-v0", "DNAct-OpenDoor-v0", "DNAct-TurnTap-v0", "DNAct-StackBlocks-v0")


def scene_check(env_id: str):
    """Register ``check(env)`` as a scene property of the training task ``env_id`` (and of its variants)."""
    def register(check: Callable[[Any], None]) -> Callable[[Any], None]:
        SCENE_CHECKS.setdefault(env_id, {})[check.__name__] = check
        return check
    return register


def trained_task(env_id: str) -> str:
    """The training task whose language and success check ``env_id`` has (itself, or what it generalises)."""
    return ALL_TASKS[env_id].SPEC.generalization_of or env_id


@pytest.fixture(scope="module")
def make():
    """Build (once per module) a physics-only env of a task, one front camera of 32 px."""
    import gymnasium as gym

    cache: dict = {}

    def _make(env_id: str):
        if env_id not in cache:
            cache[env_id] = gym.make(env_id, obs_mode="none", camera_names=("front",), image_size=32)
        return cache[env_id].unwrapped

    yield _make
    for env in cache.values():
        env.close()


def _reset(env, seed: int, variation: int):
    env.reset(seed=seed, options={"variation": variation})
    return env


def _render_rgba(actor) -> list[float]:
    """Base colour of the first visual part of an actor or an articulation link, as the renderer holds it."""
    import sapien

    obj = actor._objs[0]
    entity = getattr(obj, "entity", obj)  # a link's objects are physx components, an actor's are entities
    body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
    return [float(c) for c in body.render_shapes[0].parts[0].material.base_color]


def _assert_named_colour_on_one(env, variation: int, objects, target: int) -> None:
    """The instruction names the colour of ``variation``, which ``objects[target]`` alone has; their colours differ."""
    named = COLOR_NAMES[variation]
    assert named in env.instruction
    rendered = [_render_rgba(o) for o in objects]
    matches = [i for i, c in enumerate(rendered) if np.allclose(c, color_rgba(named))]
    assert matches == [target], (named, rendered)
    assert len({tuple(c) for c in rendered}) == len(rendered), f"colours must differ: {rendered}"


def _success(env) -> bool:
    return bool(env.evaluate()["success"].item())


# ----------------------------------------------------------------------------- colour tasks


@scene_check("DNAct-PutInBowl-v0")
def instruction_names_the_colour_of_exactly_one_bowl(env):
    for variation in (0, 7, 19):
        for seed in SEEDS[:3]:
            _assert_named_colour_on_one(_reset(env, seed, variation), variation, env.bowls, env.target_bowl)


@scene_check("DNAct-PutInBowl-v0")
def target_is_not_given_away_by_its_place(env):
    targets = {_reset(env, seed, 3).target_bowl for seed in range(12)}
    assert len(targets) > 1  # which bowl has the named colour changes between episodes


@scene_check("DNAct-PutInBowl-v0")
def success_only_in_the_named_bowl(env):
    env = _reset(env, 2, 5)
    other = (env.target_bowl + 1) % env.num_bowls
    for index, expected in ((env.target_bowl, True), (other, False)):
        p, q = env.actor_pose(env.bowls[index])
        env.set_actor_pose(env.cube, local_to_world(p, q, [0.0, 0.0, env.bowl.floor + env.cube_half]), q)
        assert _success(env) is expected
    p, q = env.actor_pose(env.bowls[env.target_bowl])
    env.set_actor_pose(env.cube, local_to_world(p, q, [env.bowl.slot_half[0] + 0.03, 0.0, env.cube_half]), q)
    assert not _success(env)  # beside the named bowl is not in it


@scene_check("DNAct-DragStick-v0")
def instruction_names_one_target_and_success_needs_that_target(env):
    for seed in SEEDS[:3]:
        _reset(env, seed, 11)
        rendered = [_render_rgba(t) for t in env.targets]
        matches = [i for i, c in enumerate(rendered) if np.allclose(c, color_rgba(COLOR_NAMES[11]))]
        assert matches == [env.target_index]
    assert not _success(env)
    for index in range(env.num_targets):
        tp, _ = env.actor_pose(env.targets[index])
        env.set_actor_pose(env.cube, [tp[0] + 0.02, tp[1] - 0.02, env.cube_half])
        assert _success(env) is (index == env.target_index)
    # the cube starts out of easy reach, behind the targets as seen from the robot
    _reset(env, 4, 0)
    cube, _ = env.actor_pose(env.cube)
    assert all(cube[0] > env.actor_pose(t)[0][0] + 0.15 for t in env.targets)


def _press(env, depths) -> None:
    """Hold each button's cap at the given depth (m), still."""
    import torch

    for button, d in zip(env.buttons, depths):
        button.set_qpos(torch.tensor([[float(d)]]))
        button.set_qvel(torch.zeros(1, 1))


@scene_check("DNAct-PushButton-v0")
def instruction_names_the_colour_of_exactly_one_button_and_not_its_place(env):
    targets = set()
    for variation in (0, 7, 19):
        for seed in SEEDS[:4]:
            _assert_named_colour_on_one(_reset(env, seed, variation), variation, env.caps, env.target_button)
            assert env.named_button() == env.target_button  # the expert's and the success check's button
            targets.add(env.target_button)
    assert len(targets) > 1  # which button has the named colour changes between episodes


@scene_check("DNAct-PushButton-v0")
def success_needs_the_named_button_pressed_and_no_other(env):
    env = _reset(env, 3, 12)
    assert not _success(env) and np.allclose(env.press_depths().numpy(), 0.0)
    named, n = env.named_button(), env.num_buttons
    other = (named + 1) % n
    deep, shallow = env.travel, env.pressed_depth - 0.003
    for depths, expected in (
        ({named: deep}, True),
        ({named: env.pressed_depth + 0.001}, True),
        ({named: shallow}, False),  # touched, not pressed
        ({other: deep}, False),  # the wrong button
        ({named: deep, other: deep}, False),  # the named one and another
    ):
        _press(env, [depths.get(i, 0.0) for i in range(n)])
        assert _success(env) is expected, depths


@scene_check("DNAct-PushButton-v0")
def caps_rest_at_their_upper_stop_and_spring_back_when_released(env):
    env = _reset(env, 1, 4)
    for _ in range(30):  # gravity alone does not press a button
        env.scene.step()
    assert np.abs(env.press_depths().numpy()).max() < 1e-4
    _press(env, [env.travel] * env.num_buttons)
    for _ in range(100):
        env.scene.step()
    assert np.abs(env.press_depths().numpy()).max() < 1e-3 and not _success(env)


# ----------------------------------------------------------------------------- placement tasks


@scene_check("DNAct-PlaceWine-v0")
def slot_words_follow_the_robots_left_and_right(env):
    for seed in SEEDS:
        _reset(env, seed, 0)
        rp, rq = env.actor_pose(env.wine_rack)
        y = {w: local_to_world(rp, rq, env.rack.slot_center(s))[1] for w, s in (("left", 2), ("middle", 1), ("right", 0))}
        assert y["left"] > y["middle"] > y["right"]  # the robot looks along +x, its left is +y
    assert [env.instruction_for(v).split()[-4] for v in range(3)] == ["left", "middle", "right"]


@scene_check("DNAct-PlaceWine-v0")
def success_needs_the_named_slot_and_an_upright_bottle(env):
    env = _reset(env, 1, 1)  # middle
    rp, rq = env.actor_pose(env.wine_rack)
    for slot, expected in ((1, True), (0, False), (2, False)):
        centre = local_to_world(rp, rq, env.rack.slot_center(slot))
        env.set_actor_pose(env.bottle, centre + np.array([0.0, 0.0, env.bottle_half_height]))
        assert _success(env) is expected
    centre = local_to_world(rp, rq, env.rack.slot_center(1))
    tipped = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]  # 90 degrees about x
    env.set_actor_pose(env.bottle, centre + np.array([0.0, 0.0, env.bottle_radius]), tipped)
    assert not _success(env)


@scene_check("DNAct-PutInSafe-v0")
def shelf_words_are_ordered_by_height_and_success_needs_the_named_shelf(env):
    heights = []
    for v in range(3):
        _reset(env, 3, v)
        sp, sq = env.actor_pose(env.safe_unit)
        heights.append(local_to_world(sp, sq, env.safe.compartment_center(v))[2])
    assert heights[0] < heights[1] < heights[2]
    assert [env.instruction_for(v).split()[-2] for v in range(3)] == ["bottom", "middle", "top"]
    _reset(env, 3, 1)
    assert not _success(env)
    sp, sq = env.actor_pose(env.safe_unit)
    for shelf, expected in ((1, True), (0, False), (2, False)):
        c = env.safe.compartment_center(shelf)
        env.set_actor_pose(env.money, local_to_world(sp, sq, c + np.array([0.0, 0.0, env.money_half[2]])), sq)
        assert _success(env) is expected
    c = env.safe.compartment_center(1)
    env.set_actor_pose(env.money, local_to_world(sp, sq, c + np.array([-0.15, 0.0, env.money_half[2]])), sq)
    assert not _success(env)  # in front of the opening is not inside


@scene_check("DNAct-PutInSafe-v0")
def note_starts_reachable_on_its_stand_overhanging_towards_the_robot(env):
    for seed in SEEDS:
        _reset(env, seed, 0)
        mp, mq = env.actor_pose(env.money)
        tp, tq = env.actor_pose(env.stand)
        local = world_to_local(tp, tq, mp)
        assert abs(local[2] - (env.stand_half[2] + env.money_half[2])) < 1e-4  # resting on the stand
        assert local[0] - env.money_half[0] < -env.stand_half[0] - 0.02  # overhang for the fingers
        sp, _ = env.actor_pose(env.safe_unit)
        assert sp[0] - mp[0] > env.safe.outer_half[0] + 0.1  # in front of the safe


@scene_check("DNAct-PhoneOnBase-v0")
def success_needs_a_seated_aligned_phone(env):
    env = _reset(env, 0, 0)
    assert not _success(env)
    bp, bq = env.actor_pose(env.phone_base)
    seat = local_to_world(bp, bq, env.base.slot_center(0) + np.array([0.0, 0.0, env.phone_half[2]]))
    yaw = 2.0 * np.arctan2(bq[3], bq[0])
    env.set_actor_pose(env.phone, seat, yaw_quat(yaw + np.pi))  # either way round
    assert _success(env)
    env.set_actor_pose(env.phone, seat + local_to_world([0, 0, 0], bq, [0.0, env.tolerance + 0.004, 0.0]), bq)
    assert not _success(env)  # off centre beyond the tolerance
    env.set_actor_pose(env.phone, seat, yaw_quat(yaw + np.deg2rad(30)))
    assert not _success(env)  # not aligned with the pocket
    env.set_actor_pose(env.phone, seat + np.array([0.0, 0.0, 0.03]), bq)
    assert not _success(env)  # hovering above the pocket


@scene_check("DNAct-OpenFridge-v0")
def success_needs_the_door_past_one_radian_and_the_expert_grasps_the_built_handle(env):
    import torch

    from dnact_rl.geometry import quat_to_matrix
    from envs.tasks.open_door import GRASP_SETBACK

    for seed in SEEDS[:3]:
        _reset(env, seed, 0)
        assert not _success(env)
        _, sign, _, door_w = env._target_door()
        xs = []
        for angle in (0.0, 0.6, 0.95, 1.2):
            env.cabinet.set_qpos(torch.tensor([[angle]]))
            pos, quat = env.handle_grasp(angle)
            bar = pos + GRASP_SETBACK * quat_to_matrix(quat)[:, 2]
            lp, lq = env.actor_pose(env.door)
            np.testing.assert_allclose(bar, local_to_world(lp, lq, [-env.handle_out, -sign * (door_w - env.handle_inset), env.handle_z]), atol=1e-4)
            xs.append(bar[0])
            assert _success(env) is (angle > 1.0)
        assert xs == sorted(xs, reverse=True)  # the handle swings towards the robot


# ----------------------------------------------------------------------------- size / category tasks


@scene_check("DNAct-LiftCylinder-v0")
def size_words_match_the_cylinders_and_success_needs_the_named_one(env):
    assert env.half_heights[SIZES.index("short")] < env.half_heights[SIZES.index("tall")]
    for v in range(2):
        _reset(env, 5, v)
        assert SIZES[v] in env.instruction
        assert not _success(env)
        for k, (cyl, h) in enumerate(zip(env.cylinders, env.half_heights)):
            p, _ = env.actor_pose(cyl)
            env.set_actor_pose(cyl, [p[0], p[1], h + env.lift_height + 0.02])
            assert _success(env) is (k == v)
            env.set_actor_pose(cyl, [p[0], p[1], h])


@scene_check("DNAct-MeatOffGrill-v0")
def starts_with_both_pieces_on_the_grill_and_success_needs_the_named_piece(env):
    for v, word in enumerate(("steak", "chicken")):
        _reset(env, 2, v)
        assert word in env.instruction
        assert all(env._on_grill(k) == (True, True) for k in range(2))
        assert not _success(env)
        gp, gq = env.actor_pose(env.grill_body)
        beside = local_to_world(gp, gq, [0.0, env.grill.half[1] + 0.08, 0.0])
        for k, meat in enumerate(env.meats):
            p, q = env.actor_pose(meat)
            env.set_actor_pose(meat, [beside[0], beside[1], env.rest_heights[k]], q)
            assert _success(env) is (k == v)
            env.set_actor_pose(meat, p, q)


@scene_check("DNAct-SlideBlock-v0")
def success_when_the_block_rests_on_the_named_target(env):
    _reset(env, 0, 2)
    assert not _success(env)
    tp, _ = env.actor_pose(env._target())
    env.set_actor_pose(env.block, [tp[0], tp[1], env.block_half])
    assert _success(env)  # resting on the target counts, whatever the block's size


@scene_check("DNAct-SweepToDustpan-v0")
def size_words_match_the_dustpan_handles_and_the_named_pan_is_not_given_away_by_its_place(env):
    heights = [g.handle_height for g in env.pans]
    assert heights[SIZES.index("short")] + 0.05 < heights[SIZES.index("tall")]
    named_on_left = set()
    for v in range(2):
        for seed in SEEDS[:4]:
            _reset(env, seed, v)
            assert SIZES[v] in env.instruction
            assert np.allclose(_render_rgba(env.dustpans[0]), _render_rgba(env.dustpans[1]))  # the handle is the only cue
            ys = [env.actor_pose(pan)[0][1] for pan in env.dustpans]
            assert (ys[env.left_index] > ys[1 - env.left_index]) and min(abs(y) for y in ys) > 0.05
            named_on_left.add(env.left_index == v)
            dirt = np.mean([env.actor_pose(p)[0] for p in env.particles], axis=0)
            for pan in env.dustpans:  # both open towards the dirt, which lies on neither
                local = world_to_local(*env.actor_pose(pan), dirt)
                assert local[0] < -0.15 and abs(local[1]) < 0.03
            assert not _success(env) and not any(env.particles_in(0) + env.particles_in(1))
    assert named_on_left == {True, False}


@scene_check("DNAct-SweepToDustpan-v0")
def success_needs_all_the_dirt_on_the_named_dustpans_floor(env):
    env = _reset(env, 4, 1)
    spots = [(-0.04, -0.05), (-0.04, 0.05), (0.0, 0.0), (0.04, -0.05), (0.04, 0.05)]

    def put(pan_index: int, local_points) -> None:
        pp, pq = env.actor_pose(env.dustpans[pan_index])
        for particle, point in zip(env.particles, local_points):
            env.set_actor_pose(particle, local_to_world(pp, pq, point), pq)

    on_floor = [(x, y, env.pans[1].floor + env.particle_half) for x, y in spots]
    for pan_index in (1, 0):
        put(pan_index, on_floor)
        assert _success(env) is (pan_index == 1)
    g = env.pans[1]
    near_misses = [
        (0.0, g.floor_half[1] + 0.02, env.particle_half),  # on the table beside the pan
        (-g.floor_half[0] - g.ramp / 2.0, 0.0, g.floor / 2.0 + env.particle_half),  # on the ramp, not the floor
        (-g.floor_half[0] - g.ramp - 0.03, 0.0, env.particle_half),  # left in front of the pan
    ]
    for miss in near_misses:
        put(1, on_floor[:4] + [miss])
        assert env.particles_in(1) == [True] * 4 + [False]
        assert not _success(env), miss
    put(1, on_floor)
    pp, pq = env.actor_pose(env.dustpans[0])
    env.set_actor_pose(env.particles[4], local_to_world(pp, pq, on_floor[2]), pq)
    assert not _success(env)  # one particle in the other dustpan


# ----------------------------------------------------------------------------- over the registry
def test_every_task_has_scene_checks():
    missing = [e for e in sorted(ALL_TASKS) if trained_task(e) not in SCENE_CHECKS and trained_task(e) not in EXPERT_CHECKED]
    assert not missing, f"tasks with no scene checks here and not listed in EXPERT_CHECKED: {missing}"
    assert not set(SCENE_CHECKS) & set(EXPERT_CHECKED)
    assert set(SCENE_CHECKS) | set(EXPERT_CHECKED) <= set(suite.TASKS)


@pytest.mark.parametrize("env_id,check", [(e, c) for e in sorted(ALL_TASKS) for c in SCENE_CHECKS.get(trained_task(e), {})])
def test_scene_property(make, env_id, check):
    SCENE_CHECKS[trained_task(env_id)][check](make(env_id))

# ----------------------------------------------------------------------------- what the variants change


def test_generalization_variants_keep_their_tasks_language_and_variations():
    mine = [k for k in suite.GENERALIZATION if suite.GENERALIZATION[k].__module__ == "envs.tasks.generalization"]
    assert len(mine) >= 5
    for env_id in mine:
        spec = suite.GENERALIZATION[env_id].SPEC
        base = suite.TASKS[spec.generalization_of].SPEC
        assert spec.env_id != base.env_id
        assert spec.language_template == base.language_template
        assert spec.num_variations == base.num_variations
        assert spec.variation_type == base.variation_type
        assert issubclass(suite.GENERALIZATION[env_id], suite.TASKS[spec.generalization_of])


@pytest.mark.parametrize(
    "variant,base",
    [
        ("DNAct-PutInBowlDistractor-v0", "DNAct-PutInBowl-v0"),
        ("DNAct-PutInSafeDistractor-v0", "DNAct-PutInSafe-v0"),
        ("DNAct-PutInDrawerDistractor-v0", "DNAct-PutInDrawer-v0"),
    ],
)
def test_distractor_variants_add_objects_clear_of_the_task_objects(make, variant, base):
    env, ref = make(variant), make(base)
    assert len(env.scene.actors) >= len(ref.scene.actors) + 3
    for seed in SEEDS[:4]:
        _reset(env, seed, seed % env.SPEC.num_variations)
        _reset(ref, seed, seed % env.SPEC.num_variations)
        d = env.distractor_positions()
        assert np.all(d[:, 2] > 0) and np.all(np.abs(d[:, :2]) < 0.4)  # on the table, inside the workspace
        for name, actor in env.scene.actors.items():
            if name.startswith("distractor") or name in ("table-workspace", "ground"):
                continue
            p, _ = env.actor_pose(actor)
            if p[2] < -0.5:  # parked
                continue
            assert np.min(np.linalg.norm(d[:, :2] - p[:2], axis=1)) > 0.04, f"distractor on top of {name}"
    assert set(ref.scene.actors) < set(env.scene.actors)  # the training task's objects, and more


def _outside(xy: np.ndarray, region) -> bool:
    (x0, y0), (x1, y1) = region
    return not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1)


def test_new_position_variants_place_the_fixture_outside_the_training_range(make):
    wine, grill = make("DNAct-PlaceWineNewPosition-v0"), make("DNAct-MeatOffGrillNewPosition-v0")
    base_wine, base_grill = suite.TASKS["DNAct-PlaceWine-v0"], suite.TASKS["DNAct-MeatOffGrill-v0"]
    sides = set()
    for seed in range(10):
        rp, _ = _reset(wine, seed, seed % 3).actor_pose(wine.wine_rack)
        gp, _ = _reset(grill, seed, seed % 2).actor_pose(grill.grill_body)
        assert _outside(rp[:2], base_wine.rack_region), rp
        assert _outside(gp[:2], base_grill.grill_region), gp
        sides.add(np.sign(rp[1]))
    assert sides == {-1.0, 1.0}
    # and the training task itself stays inside its range
    train = make("DNAct-PlaceWine-v0")
    for seed in range(5):
        rp, _ = _reset(train, seed, 0).actor_pose(train.wine_rack)
        assert not _outside(rp[:2], base_wine.rack_region)


def test_large_slide_block_is_larger_than_the_training_block(make):
    import sapien.physx as physx

    def half_size(env) -> float:
        comp = env.block._objs[0].find_component_by_type(physx.PhysxRigidDynamicComponent)
        return float(np.max(comp.collision_shapes[0].half_size))

    large, base = make("DNAct-SlideBlockLarge-v0"), make("DNAct-SlideBlock-v0")
    assert half_size(large) >= 1.4 * half_size(base)


def test_place_discs_keeps_footprints_apart_and_reports_impossible_layouts():
    rng = np.random.default_rng(0)
    regions = [((-0.1, -0.1), (0.1, 0.1))] * 3
    xy = place_discs(rng, regions, [0.03, 0.03, 0.03], gap=0.01, avoid=[((0.0, 0.0), 0.02)])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(3)
    assert d.min() >= 0.07 and np.all(np.linalg.norm(xy, axis=1) >= 0.06)
    with pytest.raises(RuntimeError, match="could not place"):
        place_discs(rng, [((0.0, 0.0), (0.01, 0.01))] * 2, [0.05, 0.05], tries=50)
    with pytest.raises(ValueError, match="one region per radius"):
        place_discs(rng, regions, [0.03])
