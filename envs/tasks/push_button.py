"""PushButton: press the button of the named colour (one of three spring-loaded push buttons)."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import top_down_quat, yaw_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import COLOR_NAMES, TaskSpec, color_rgba, distinct_colors
from envs.tasks._builders import place_discs


@register_env("DNAct-PushButton-v0", max_episode_steps=2000)
class PushButtonEnv(DNActTaskEnv):
    """
    **Task Description:**
    Three push buttons stand on the table, each a grey square housing with a round cap of its
    own colour on a spring-loaded prismatic joint (SAPIEN's articulation builder). The robot must
    close its gripper and press down the button whose colour the instruction names:
    "push the {color} button".

    **Randomizations:**
    - the buttons' xy positions in x in [-0.12, 0.14], y in [-0.22, 0.22], the housings' circumscribed
      discs at least 4 cm apart (room for the fingers); their yaws in [-45, 45] degrees
    - which of the three buttons has the named colour is random; the other two caps get two
      other colours of the paper's set (a random rotation of the set)
    - the variation (0..19) decides the named colour (the paper's 20 colours, in order)

    **Success Conditions:**
    - the named button's cap is pressed at least 8 mm down (of its 12 mm travel)
    - no other button is pressed that far
    """

    SPEC = TaskSpec(
        env_id="DNAct-PushButton-v0",
        name="push_button",
        variation_type="color",
        num_variations=len(COLOR_NAMES),
        language_template="push the {color} button",
        description="press down the button of the named colour",
        expected_keyframes=2,
    )
    num_buttons = 3
    housing_half = (0.035, 0.035, 0.01)  # (hx, hy, hz) of the housing box, on the table
    cap_radius = 0.022
    cap_rise = 0.022  # how far the cap's top stands above the housing's top, released
    #: the cap's joint range (m, downwards): pressed fully, its top is still 10 mm above the housing, so a press a few
    #: mm too low stops on the cap's lower stop and not with the fingers in the housing (an IK collision)
    travel = 0.012
    pressed_depth = 0.008  # a button counts as pressed this far down
    #: the spring: stiffness (N/m) and damping of the cap's drive, whose target lies ``preload`` above the released
    #: cap, so the cap rests against its upper stop (at joint position 0) until pushed
    spring = (300.0, 5.0)
    preload = 0.005
    region = ((-0.12, -0.22), (0.14, 0.22))
    gap = 0.04
    max_yaw = np.deg2rad(45)
    #: the expert's TCP height above the cap before pressing, and how far its press aims below the travel's end
    #: (held against the lower stop); the closed Panda fingertips are ``fingertip_below_tcp`` below the TCP
    approach_height = 0.08
    over_press = 0.002
    fingertip_below_tcp = 0.0095

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"color": COLOR_NAMES[cls.SPEC.check_variation(variation)]}

    @property
    def cap_top(self) -> float:
        """Height of a released cap's top above the table."""
        return 2 * self.housing_half[2] + self.cap_rise

    # ------------------------------------------------------------------ scene
    def _load_task(self, options: dict) -> None:
        self.buttons = [self._build_button(f"button_{i}") for i in range(self.num_buttons)]
        self.caps = [b.links_map["cap"] for b in self.buttons]

    def _build_button(self, name: str):
        """A fixed-base articulation: root link ``housing`` (a box on the table), child ``cap`` (a cylinder) on a
        prismatic joint whose positive direction is world -z (0 = released, ``travel`` = pressed fully)."""
        import sapien

        grey = sapien.render.RenderMaterial(base_color=[0.35, 0.35, 0.38, 1.0], metallic=0.5, roughness=0.4)
        builder = self.scene.create_articulation_builder()
        housing = builder.create_link_builder()
        housing.set_name("housing")
        hx, hy, hz = self.housing_half
        housing.add_box_collision(sapien.Pose([0, 0, hz]), half_size=[hx, hy, hz])
        housing.add_box_visual(sapien.Pose([0, 0, hz]), half_size=[hx, hy, hz], material=grey)
        cap = builder.create_link_builder(housing)
        cap.set_name("cap")
        # cap frame at the released cap's top centre; the cylinder (along local x in SAPIEN) turned upright
        up = [np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0]
        # collision: the part above the housing (the housing and its own cap do not collide, but pressed, a longer
        # cap would reach the table); visual: reaching ``travel`` into the housing, so no gap shows when pressed
        colour = sapien.render.RenderMaterial(base_color=color_rgba("white"), roughness=0.5)
        half = self.cap_rise / 2
        cap.add_cylinder_collision(sapien.Pose([0, 0, -half], up), radius=self.cap_radius, half_length=half,
                                   material=self._physical_material(1.0, 1.0), density=300.0)
        half = (self.cap_rise + self.travel) / 2
        cap.add_cylinder_visual(sapien.Pose([0, 0, -half], up), radius=self.cap_radius, half_length=half, material=colour)
        cap.set_joint_name("press")
        down = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]  # joint x axis = world -z
        cap.set_joint_properties(
            "prismatic",
            limits=[[0.0, self.travel]],
            pose_in_parent=sapien.Pose([0, 0, self.cap_top], down),
            pose_in_child=sapien.Pose([0, 0, 0], down),
            friction=0.0,
            damping=0.0,
        )
        builder.initial_pose = sapien.Pose([0.3, 0, -0.5])
        button = builder.build(name=name, fix_root_link=True)
        joint = button.active_joints[0]
        joint.set_drive_properties(*self.spring)
        joint.set_drive_target(torch.tensor([-self.preload]))
        return button

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        color = COLOR_NAMES[variation]
        self.target_button = int(rng.integers(self.num_buttons))
        others = distinct_colors(color, self.num_buttons - 1, offset=int(rng.integers(len(COLOR_NAMES))))
        self.button_colors = others[: self.target_button] + [color] + others[self.target_button:]
        radius = float(np.hypot(*self.housing_half[:2]))
        xy = place_discs(rng, [self.region] * self.num_buttons, [radius] * self.num_buttons, gap=self.gap)
        for button, cap, c, (x, y) in zip(self.buttons, self.caps, self.button_colors, xy):
            self.set_actor_pose(button, [x, y, 0.0], yaw_quat(rng.uniform(-self.max_yaw, self.max_yaw)))
            button.set_qpos(torch.zeros(1, 1))
            button.set_qvel(torch.zeros(1, 1))
            self.set_actor_color(cap, c)

    # ------------------------------------------------------------------ success and expert
    def press_depths(self) -> torch.Tensor:
        """(1, num_buttons) how far each cap is pressed down (m; 0 = released)."""
        return torch.cat([b.get_qpos() for b in self.buttons], dim=-1)

    def named_button(self) -> int:
        """Index of the button whose cap has the colour the instruction names (``ValueError`` when none has)."""
        color = COLOR_NAMES[self.variation]
        if color not in self.button_colors:
            raise ValueError(f"{self.SPEC.env_id}: no {color} button in this scene; buttons: {self.button_colors}")
        return self.button_colors.index(color)

    def evaluate(self) -> dict:
        i = self.named_button()
        pressed = self.press_depths() > self.pressed_depth
        others = torch.cat([pressed[:, :i], pressed[:, i + 1:]], dim=-1).any(dim=-1)
        return {"success": pressed[:, i] & ~others, "depth": self.press_depths()[:, i]}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Above the named cap, close the gripper there; press the cap down to its lower stop (contact allowed)."""
        yield from self.press_keyframes(self.named_button())

    def press_keyframes(self, index: int) -> Iterator[np.ndarray]:
        """The expert's two keyframes for button ``index``, from its housing's pose (a released cap's top is fixed to
        it): top-down above the cap (the gripper closes on arrival), then the closed fingertips ``over_press`` below
        the cap's travel."""
        p, _ = self.actor_pose(self.buttons[index])
        quat = top_down_quat(0.0)  # the cap is round: any yaw presses it
        top = p + np.array([0.0, 0.0, self.cap_top])
        yield keyframe(top + np.array([0.0, 0.0, self.approach_height]), quat, 0, 0)
        yield keyframe(top - np.array([0.0, 0.0, self.travel + self.over_press - self.fingertip_below_tcp]), quat, 0, 1)
