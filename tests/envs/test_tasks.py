"""Properties every task of the suite must have (parametrised over envs.tasks.TASKS + GENERALIZATION)."""
from __future__ import annotations

import re
import string

import numpy as np
import pytest

from envs.cameras import CAMERA_NAMES, FIXED_CAMERAS, camera_configs, check_camera_names
from envs.spec import COLOR_NAMES, COLORS, TaskSpec, color_rgba, distinct_colors
from envs.tasks import GENERALIZATION, TASKS, get_task_class

ALL_TASKS = {**TASKS, **GENERALIZATION}
IMAGE_SIZE = 32


def _state(env) -> np.ndarray:
    return env.get_state().detach().cpu().numpy().reshape(-1)


@pytest.fixture(scope="module", autouse=True)
def _render_device():
    """Keep one SAPIEN render system alive for the module.

    While one exists, later envs reuse its compiled (lavapipe) pipelines; without it every
    env's first render recompiles them (~8 s of CPU each).
    """
    import sapien

    system = sapien.render.RenderSystem(sapien.Device("cpu"))
    yield system


@pytest.fixture(scope="module", params=sorted(ALL_TASKS))
def task_env(request):
    """One env per task (all four cameras, tiny images, rendered only on demand), shared by this module's tests."""
    cls = ALL_TASKS[request.param]
    env = cls(obs_mode="none", image_size=IMAGE_SIZE, camera_names=CAMERA_NAMES)
    yield env
    env.close()


# ----------------------------------------------------------------------------- registry
def test_registry_holds_every_task_module_and_splits_generalization():
    """Every module of ``envs/tasks`` (but the shared builders and the generalization variants) registers a task."""
    import importlib
    import pkgutil

    import envs.tasks

    modules = [m.name for m in pkgutil.iter_modules(envs.tasks.__path__) if not m.name.startswith("_") and m.name != "generalization"]
    assert len(modules) >= 10
    for name in modules:
        module = importlib.import_module(f"envs.tasks.{name}")
        assert any(cls.__module__ == module.__name__ for cls in TASKS.values()), f"envs.tasks.{name} registers no task"
    assert list(TASKS) == sorted(TASKS) and list(GENERALIZATION) == sorted(GENERALIZATION)
    for env_id, cls in TASKS.items():
        assert cls.SPEC.env_id == env_id and cls.SPEC.generalization_of is None
    for env_id, cls in GENERALIZATION.items():
        assert cls.SPEC.env_id == env_id and cls.SPEC.generalization_of in TASKS


def test_tasks_are_registered_with_maniskill():
    from mani_skill.utils.registration import REGISTERED_ENVS

    for env_id, cls in ALL_TASKS.items():
        assert env_id in REGISTERED_ENVS and REGISTERED_ENVS[env_id].cls is cls


def test_unknown_task_id_error_lists_ids():
    with pytest.raises(KeyError, match="DNAct-SlideBlock-v0"):
        get_task_class("DNAct-NoSuchTask-v0")


def test_suite_mixes_short_and_long_tasks_and_variation_types():
    keyframes = [cls.SPEC.expected_keyframes for cls in TASKS.values()]
    assert min(keyframes) <= 3 and max(keyframes) >= 6
    assert {cls.SPEC.variation_type for cls in TASKS.values()} >= {"placement", "color"}


# ----------------------------------------------------------------------------- spec
def test_colors_are_the_papers_twenty_in_order():
    assert COLOR_NAMES == ("red", "maroon", "lime", "green", "blue", "navy", "yellow", "cyan", "magenta", "silver",
                           "gray", "orange", "olive", "purple", "teal", "azure", "violet", "rose", "black", "white")
    assert all(len(rgb) == 3 and all(0.0 <= c <= 1.0 for c in rgb) for rgb in COLORS.values())
    assert len({tuple(rgb) for rgb in COLORS.values()}) == 20
    with pytest.raises(KeyError, match="known colours"):
        color_rgba("chartreuse")


def test_distinct_colors_exclude_target_and_are_deterministic():
    a = distinct_colors("red", 5, offset=7)
    assert a == distinct_colors("red", 5, offset=7) and "red" not in a and len(set(a)) == 5
    with pytest.raises(ValueError):
        distinct_colors("red", 20)


def test_task_spec_rejects_bad_values():
    good = dict(env_id="DNAct-X-v0", name="x", variation_type="color", num_variations=2,
                language_template="do {a}", description="d", expected_keyframes=2)
    TaskSpec(**good)
    for field, bad in [("env_id", "X-v0"), ("variation_type", "shape"), ("num_variations", 0), ("expected_keyframes", 0),
                       ("language_template", " "), ("generalization_of", "nope")]:
        with pytest.raises(ValueError, match=field):
            TaskSpec(**{**good, field: bad})
    spec = TaskSpec(**good)
    with pytest.raises(ValueError, match="0..1"):
        spec.check_variation(2)
    with pytest.raises(ValueError, match="needs words"):
        spec.instruction({"b": "x"})


# ----------------------------------------------------------------------------- per task, no simulation
@pytest.mark.parametrize("env_id", sorted(ALL_TASKS))
def test_docstring_has_the_three_sections(env_id):
    doc = ALL_TASKS[env_id].__doc__ or ""
    for section in ("**Task Description:**", "**Randomizations:**", "**Success Conditions:**"):
        assert section in doc, f"{env_id} docstring lacks {section}"


@pytest.mark.parametrize("env_id", sorted(ALL_TASKS))
def test_instruction_fills_the_template_and_names_the_variation(env_id):
    cls = ALL_TASKS[env_id]
    spec = cls.SPEC
    literal = [re.escape(text) for text, _, _, _ in string.Formatter().parse(spec.language_template)]
    pattern = "^" + "(.+?)".join(literal) + ("(.+?)" if spec.language_template.endswith("}") else "") + "$"
    instructions = []
    for v in range(spec.num_variations):
        text = cls.instruction_for(v)
        assert re.match(pattern, text), f"{env_id} variation {v}: {text!r} does not fit {spec.language_template!r}"
        assert "{" not in text
        instructions.append(text)
    if spec.fields:
        # the words differ between variations, so the policy must read the language
        assert len(set(instructions)) == spec.num_variations, f"{env_id}: variations share instructions"


# ----------------------------------------------------------------------------- per task, simulated
def test_reset_renders_every_camera_and_is_not_solved(task_env):
    from envs.observation import render_cameras

    task_env.reset(seed=0, options={"variation": 0})
    images, params = render_cameras(task_env, CAMERA_NAMES)
    for name in CAMERA_NAMES:
        assert images[name]["rgb"].shape == (IMAGE_SIZE, IMAGE_SIZE, 3)
        assert images[name]["depth"].shape == (IMAGE_SIZE, IMAGE_SIZE, 1)
        assert params[name]["intrinsic_cv"].shape == (3, 3)
        assert images[name]["rgb"].std() > 0, f"{name} renders a blank image"
    info = task_env.evaluate()
    assert info["success"].shape == (1,) and info["success"].dtype.is_floating_point is False
    assert not bool(info["success"][0]), f"{task_env.SPEC.env_id} is solved at reset"
    assert task_env.variation == 0
    assert task_env.instruction == type(task_env).instruction_for(0)


def test_same_seed_and_variation_give_the_same_scene(task_env):
    last = task_env.SPEC.num_variations - 1
    task_env.reset(seed=5, options={"variation": last})
    first = _state(task_env)
    task_env.reset(seed=6, options={"variation": 0})
    other = _state(task_env)
    task_env.reset(seed=5, options={"variation": last})
    again = _state(task_env)
    np.testing.assert_allclose(first, again, atol=1e-6)
    assert task_env.variation == last
    assert not np.allclose(first, other, atol=1e-4), "different seeds gave the same scene: nothing is randomised"


def test_robot_starts_clear_of_scene_objects(task_env):
    """At reset no robot link penetrates a task object (the table under the base aside)."""
    robot = {link.name for link in task_env.agent.robot.get_links()}
    for seed in range(4):
        task_env.reset(seed=seed)
        task_env.scene.px.step()
        for contact in task_env.scene.px.get_contacts():
            a, b = (body.entity.name for body in contact.bodies)
            if (a in robot) == (b in robot) or not contact.points:
                continue
            other = b if a in robot else a
            depth = min(p.separation for p in contact.points)
            assert other in ("table-workspace", "ground") or depth > -1e-3, (
                f"{task_env.SPEC.env_id} seed {seed}: robot link touches {other!r} at reset (separation {depth:.4f} m)")


def test_variation_without_option_is_a_function_of_the_seed(task_env):
    n = task_env.SPEC.num_variations
    from envs.base import variation_from_seed

    task_env.reset(seed=11)
    v = task_env.variation
    assert 0 <= v < n and v == variation_from_seed(11, n)
    task_env.reset(seed=11, options={"variation": None})
    assert task_env.variation == v
    if n > 1:
        assert len({variation_from_seed(s, n) for s in range(16)}) > 1


def test_unknown_variation_raises_listing_the_range(task_env):
    n = task_env.SPEC.num_variations
    for bad in (n, -1):
        with pytest.raises(ValueError, match=rf"0\.\.{n - 1}"):
            task_env.reset(seed=0, options={"variation": bad})


def test_expert_yields_valid_keyframe_actions(task_env):
    task_env.reset(seed=1, options={"variation": 0})
    action = next(iter(task_env.expert_keyframes()))
    assert action.shape == (9,) and action.dtype == np.float32 and np.all(np.isfinite(action))
    assert abs(np.linalg.norm(action[3:7]) - 1.0) < 1e-4
    assert action[7] in (0.0, 1.0) and action[8] in (0.0, 1.0)


def test_wrist_camera_moves_with_the_hand_and_fixed_cameras_do_not(task_env):
    from envs.observation import render_cameras

    task_env.reset(seed=0, options={"variation": 0})
    _, before = render_cameras(task_env, ("front", "wrist"))
    qpos = task_env.agent.robot.get_qpos().clone()
    qpos[0, 0] += 0.3
    task_env.agent.robot.set_qpos(qpos)
    _, after = render_cameras(task_env, ("front", "wrist"))
    np.testing.assert_allclose(after["front"]["cam2world_gl"], before["front"]["cam2world_gl"], atol=1e-6)
    assert not np.allclose(after["wrist"]["cam2world_gl"], before["wrist"]["cam2world_gl"], atol=1e-3)


# ----------------------------------------------------------------------------- cameras
def test_unknown_camera_name_error_lists_valid_ones():
    with pytest.raises(ValueError, match="left_shoulder"):
        check_camera_names(("front", "ceiling"))
    with pytest.raises(ValueError, match="wrist_mount"):
        camera_configs(("wrist",), 32)
    with pytest.raises(ValueError, match="image_size"):
        camera_configs(("front",), 0)
    with pytest.raises(ValueError, match="unknown camera"):
        TASKS["DNAct-SlideBlock-v0"](obs_mode="none", camera_names=("front", "top"))


def test_fixed_cameras_together_see_the_whole_workspace():
    """Every point of the table region (two heights) projects inside at least two fixed cameras."""
    import sapien
    from mani_skill.utils import sapien_utils

    xs, ys = np.linspace(-0.3, 0.3, 7), np.linspace(-0.35, 0.35, 8)
    points = np.array([[x, y, z] for x in xs for y in ys for z in (0.0, 0.25)])
    seen = np.zeros(len(points), dtype=int)
    for eye, target, fov in FIXED_CAMERAS.values():
        pose = sapien_utils.look_at(eye=list(eye), target=list(target))
        m = sapien.Pose(p=pose.p[0].numpy(), q=pose.q[0].numpy()).to_transformation_matrix()
        cam = (points - m[:3, 3]) @ m[:3, :3]  # SAPIEN camera frame: x forward, y left, z up
        f = 0.5 / np.tan(fov / 2)
        u, v = 0.5 - f * cam[:, 1] / cam[:, 0], 0.5 - f * cam[:, 2] / cam[:, 0]
        seen += (cam[:, 0] > 0) & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    assert seen.min() >= 2, f"{int((seen < 2).sum())} workspace points are seen by fewer than two cameras"


def test_fixed_camera_rendering_shows_the_table_in_front_of_the_robot():
    """The front camera's lower image centre sees the table about a metre away, not the background."""
    env = TASKS["DNAct-SlideBlock-v0"](obs_mode="depth", image_size=IMAGE_SIZE, camera_names=("front",))
    try:
        obs, _ = env.reset(seed=0)
        depth = obs["sensor_data"]["front"]["depth"][0, ..., 0].numpy()
        centre = depth[IMAGE_SIZE // 2: 7 * IMAGE_SIZE // 8, IMAGE_SIZE // 4: 3 * IMAGE_SIZE // 4]
        assert (centre > 300).all() and centre.max() < 1600  # millimetres
    finally:
        env.close()
