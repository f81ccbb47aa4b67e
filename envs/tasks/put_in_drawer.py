"""PutInDrawer: open the named drawer of a three-drawer chest and put the item in it."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import axes_quat, quat_to_matrix, quat_yaw, top_down_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec

#: drawer names, bottom to top (variation v: the v-th name in LEVEL_WORDS order below)
LEVEL_WORDS: tuple[str, ...] = ("top", "middle", "bottom")
#: downward pitch of the approach to a drawer handle (radians; see open_door.APPROACH_PITCH)
APPROACH_PITCH = 1.1
#: how far the expert pulls the drawer open (m)
PULL_DISTANCE = 0.15
#: where the item is dropped: this far in front of the chest's front face (m), clear of the
#: handles of the drawers above (they stick out 0.047 m)
PLACE_SETBACK = 0.10
GRASP_SETBACK = 0.012
#: TCP position of the neutral keyframe between opening the drawer and picking the item
NEUTRAL_POSITION = (-0.12, 0.0, 0.30)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@register_env("DNAct-PutInDrawer-v0", max_episode_steps=4000)
class PutInDrawerEnv(DNActTaskEnv):
    """
    **Task Description:**
    A chest of three drawers (built with SAPIEN's articulation builder: one prismatic joint
    and a vertical bar handle per drawer) stands on the table to one side, facing the robot;
    a small item (a block) lies on the table on the other side. The robot must open the drawer the instruction names and
    put the item inside: "put the item in the {top|middle|bottom} drawer".

    **Randomizations:**
    - the side of the chest (left / right, the item on the other side)
    - the chest's front-centre position: x in [0.07, 0.11], |y| in [0.09, 0.13]; yaw in [-10, 10] degrees
    - the item's position: x in [-0.16, -0.04], |y| in [0.14, 0.22]; its yaw in [-20, 20] degrees
    - the variation (0 = top, 1 = middle, 2 = bottom) decides the drawer

    **Success Conditions:**
    - the item's centre lies inside the named drawer's tray (in the drawer's frame: within the
      floor's x / y extent, less than 0.06 m above the floor) and the gripper does not hold it
    """

    SPEC = TaskSpec(
        env_id="DNAct-PutInDrawer-v0",
        name="put_in_drawer",
        variation_type="placement",
        num_variations=len(LEVEL_WORDS),
        language_template="put the item in the {level} drawer",
        description="open the named drawer and put the item inside",
        expected_keyframes=11,
    )
    depth = 0.20
    width = 0.22
    plinth = 0.015
    bay = 0.075
    wall = 0.01
    handle_out = 0.04
    item_half = 0.02

    @property
    def top_z(self) -> float:
        return self.plinth + 3 * self.bay + self.wall

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"level": LEVEL_WORDS[cls.SPEC.check_variation(variation)]}

    @staticmethod
    def drawer_index(variation: int) -> int:
        """Index of the named drawer counted from the bottom (0 = bottom)."""
        return 2 - variation

    def _load_task(self, options: dict) -> None:
        import sapien

        wood = sapien.render.RenderMaterial(base_color=[0.55, 0.38, 0.22, 1.0], roughness=0.7)
        front_mat = sapien.render.RenderMaterial(base_color=[0.85, 0.8, 0.7, 1.0], roughness=0.6)
        metal = sapien.render.RenderMaterial(base_color=[0.3, 0.3, 0.32, 1.0], metallic=0.7, roughness=0.3)
        d, w, t = self.depth, self.width, self.wall
        builder = self.scene.create_articulation_builder()
        body = builder.create_link_builder()
        body.set_name("body")
        h = self.top_z

        def box(link, center, half, mat, collision=True, material=None):
            if collision:
                link.add_box_collision(sapien.Pose(center), half_size=half, material=material)
            link.add_box_visual(sapien.Pose(center), half_size=half, material=mat)

        # local frame: origin at the front-bottom-centre, x into the chest, z up
        box(body, [d / 2, 0, self.plinth / 2], [d / 2, w / 2, self.plinth / 2], wood)
        box(body, [d / 2, 0, h - t / 2], [d / 2, w / 2, t / 2], wood, material=self._physical_material(1.0, 1.0))
        box(body, [d - t / 2, 0, h / 2], [t / 2, w / 2, h / 2], wood)
        for sign in (1.0, -1.0):
            box(body, [d / 2 + 0.001, sign * (w / 2 - t / 2), h / 2], [d / 2 - 0.001, t / 2, h / 2], wood)
        for k in (1, 2):
            box(body, [d / 2 + 0.001, 0, self.plinth + k * self.bay], [d / 2 - 0.001, w / 2 - t, 0.003], wood)
        inner = w / 2 - t - 0.004  # drawer half width
        tray_depth = d - t - 0.01
        for k in range(3):
            z0 = self.plinth + k * self.bay
            drawer = builder.create_link_builder(body)
            name = LEVEL_WORDS[2 - k]
            drawer.set_name(f"{name}_drawer")
            # drawer frame = chest frame at q = 0 (translated by -q along x when opened)
            box(drawer, [tray_depth / 2, 0, z0 + 0.01], [tray_depth / 2, inner, 0.004], wood)  # floor
            box(drawer, [-0.006, 0, z0 + self.bay / 2], [0.006, w / 2 - 0.003, self.bay / 2 - 0.006], front_mat)  # front panel
            box(drawer, [tray_depth - 0.004, 0, z0 + 0.035], [0.004, inner, 0.025], wood)  # back
            for sign in (1.0, -1.0):
                box(drawer, [tray_depth / 2, sign * (inner - 0.004), z0 + 0.035], [tray_depth / 2, 0.004, 0.025], wood)
            zc = z0 + self.bay / 2
            box(drawer, [-self.handle_out, 0, zc], [0.007, 0.007, 0.025], metal, material=self._physical_material(1.5, 1.5))
            for dz in (-0.019, 0.019):
                box(drawer, [-(self.handle_out + 0.012) / 2, 0, zc + dz], [(self.handle_out - 0.012) / 2, 0.005, 0.005], metal)
            drawer.set_joint_name(f"{name}_slide")
            drawer.set_joint_properties(
                "prismatic",
                limits=[[0.0, 0.2]],
                pose_in_parent=sapien.Pose([0, 0, 0], [0, 0, 0, 1]),  # joint x axis = chest -x (towards the robot)
                pose_in_child=sapien.Pose([0, 0, 0], [0, 0, 0, 1]),
                friction=0.1,
                damping=5.0,
            )
        builder.initial_pose = sapien.Pose([0.3, 0, 0])
        self.chest = builder.build(name="chest", fix_root_link=True)
        # joint order of the articulation follows link creation: bottom, middle, top
        self.drawers = [self.chest.links_map[f"{LEVEL_WORDS[2 - k]}_drawer"] for k in range(3)]
        self.tray_depth, self.tray_inner = tray_depth, inner - 0.008
        self.item = self._build_box("item", self.item_half, [0.1, 0.45, 0.85, 1.0], density=300.0, friction=1.0)

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        side = rng.choice([-1.0, 1.0])
        x, y = rng.uniform([0.07, 0.09], [0.11, 0.13])
        y *= side
        yaw = rng.uniform(-np.deg2rad(10), np.deg2rad(10))
        self.set_actor_pose(self.chest, [x, y, 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        self.chest.set_qpos(torch.zeros(1, 3))
        self.chest.set_qvel(torch.zeros(1, 3))
        ix, iy = rng.uniform([-0.16, 0.14], [-0.04, 0.22])
        item_yaw = rng.uniform(-np.deg2rad(20), np.deg2rad(20))
        self.set_actor_pose(self.item, [ix, -side * iy, self.item_half], [np.cos(item_yaw / 2), 0, 0, np.sin(item_yaw / 2)])

    def drawer_openings(self) -> torch.Tensor:
        """(1, 3) how far each drawer (bottom, middle, top) is pulled out, metres."""
        return self.chest.get_qpos()

    def evaluate(self) -> dict:
        k = self.drawer_index(self.variation)
        drawer = self.drawers[k]
        dp, dq = self.actor_pose(drawer)
        ip, _ = self.actor_pose(self.item)
        local = quat_to_matrix(dq).T @ (ip - dp)  # item in the drawer frame
        floor_z = self.plinth + k * self.bay + 0.014
        inside = (0.0 < local[0] < self.tray_depth) and abs(local[1]) < self.tray_inner and floor_z < local[2] < floor_z + 0.06
        held = bool(self.agent.is_grasping(self.item)[0])
        success = torch.tensor([inside and not held])
        return {"success": success, "opening": self.drawer_openings()[:, k]}

    def _chest_frame(self) -> tuple[np.ndarray, np.ndarray, float]:
        p, q = self.actor_pose(self.chest)
        return p, quat_to_matrix(q), quat_yaw(q)

    def handle_grasp(self, opening: float) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose grasping the named drawer's handle when the drawer is pulled out by ``opening``."""
        p, rc, _ = self._chest_frame()
        k = self.drawer_index(self.variation)
        local = np.array([-self.handle_out - opening, 0.0, self.plinth + k * self.bay + self.bay / 2])
        approach = rc @ np.array([np.cos(APPROACH_PITCH), 0.0, -np.sin(APPROACH_PITCH)])
        closing = rc @ np.array([0.0, -1.0, 0.0])
        return p + rc @ local - GRASP_SETBACK * approach, axes_quat(approach, closing)

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Open the drawer by its handle, let go, pick the item beside the chest, drop it in."""
        k = self.drawer_index(self.variation)
        opening = float(self.drawer_openings()[0, k])
        pos, quat = self.handle_grasp(opening)
        approach = quat_to_matrix(quat)[:, 2]
        yield keyframe(pos - 0.10 * approach, quat, 1, 0)
        yield keyframe(pos, quat, 0, 1)
        pos, quat = self.handle_grasp(opening + PULL_DISTANCE)
        yield keyframe(pos, quat, 1, 1)
        yield keyframe(pos - 0.08 * approach, quat, 1, 1)
        # back to a neutral top-down pose in front of the robot, so that the reach to the item
        # starts from a natural arm configuration (elbow up, clear of the open drawer)
        yield keyframe(NEUTRAL_POSITION, top_down_quat(0.0), 1, 0)
        # pick the item from the table
        ip, iq = self.actor_pose(self.item)
        _, _, chest_yaw = self._chest_frame()
        grasp_yaw = chest_yaw + ((quat_yaw(iq) - chest_yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)
        gq = top_down_quat(grasp_yaw, symmetry=2 * np.pi)
        grasp = ip + np.array([0.0, 0.0, 0.005])
        carry_z = self.plinth + 3 * self.bay + 0.05
        yield keyframe(grasp + [0, 0, 0.10], gq, 1, 0)
        yield keyframe(grasp, gq, 0, 1)
        yield keyframe([grasp[0], grasp[1], carry_z], gq, 0, 1)
        # above the exposed part of the open drawer, then down into it
        p, rc, _ = self._chest_frame()
        opening = float(self.drawer_openings()[0, k])
        floor_z = self.plinth + k * self.bay + 0.014
        target = p + rc @ np.array([-PLACE_SETBACK, 0.0, 0.0])
        place_q = top_down_quat(chest_yaw, symmetry=2 * np.pi)
        yield keyframe([target[0], target[1], carry_z], place_q, 0, 0)
        place_z = floor_z + self.item_half + 0.005 + 0.008
        yield keyframe([target[0], target[1], place_z], place_q, 1, 1)
        yield keyframe([target[0], target[1], place_z + 0.10], place_q, 1, 1)
