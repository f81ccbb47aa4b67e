"""PhoneOnBase: put a phone into the pocket of its base (insertion with a few mm of clearance)."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import carried_tcp_target, local_to_world, quat_yaw, tilt_angle, top_down_quat, world_to_local, wrap_angle, yaw_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec
from envs.tasks._builders import TrayGeometry, build_tray, place_discs


@register_env("DNAct-PhoneOnBase-v0", max_episode_steps=2000)
class PhoneOnBaseEnv(DNActTaskEnv):
    """
    **Task Description:**
    A phone (a thin 12 x 5 x 2 cm box) lies on the table next to its base, a plate with a
    pocket 8 mm wider than the phone on every side and notches in its long walls for the
    fingers. The robot must pick the phone up and seat it in the pocket, aligned with it:
    "put the phone on the base".

    **Randomizations:**
    - the base's xy position in x in [0.0, 0.14], y in [-0.2, 0.2], yaw in [-30, 30] degrees
    - the phone's xy position in x in [-0.15, 0.05], y in [-0.2, 0.2], yaw in [-60, 60] degrees,
      at least 3 cm from the base
    - one variation (placement task)

    **Success Conditions:**
    - the phone's centre is within 1.2 cm of the pocket centre along both pocket axes
    - the phone lies flat in the pocket (tilt below 10 degrees, resting on the pocket floor) and
      is aligned with it (yaw within 10 degrees, either way round)
    - the phone is not grasped
    """

    SPEC = TaskSpec(
        env_id="DNAct-PhoneOnBase-v0",
        name="phone_on_base",
        variation_type="placement",
        num_variations=1,
        language_template="put the phone on the base",
        description="pick up a phone and seat it in the pocket of its base",
        expected_keyframes=6,
    )
    phone_half = (0.06, 0.025, 0.01)
    phone_color = (0.08, 0.08, 0.1, 1.0)
    base = TrayGeometry(slot_half=(0.068, 0.033), floor=0.01, wall_height=0.012, wall=0.01, notch_half=0.025)
    base_color = (0.85, 0.85, 0.82, 1.0)
    base_region = ((0.0, -0.2), (0.14, 0.2))
    phone_region = ((-0.15, -0.2), (0.05, 0.2))
    tolerance = 0.012
    yaw_tolerance = np.deg2rad(10)

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        cls.SPEC.check_variation(variation)
        return {}

    def _load_task(self, options: dict) -> None:
        self.phone = self._build_box("phone", self.phone_half, self.phone_color, density=600.0, friction=1.0)
        self.phone_base = build_tray(self, "phone_base", self.base, self.base_color)

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        radii = [float(np.hypot(*self.base.outer_half)), float(np.hypot(*self.phone_half[:2]))]
        (bx, by), (px, py) = place_discs(rng, [self.base_region, self.phone_region], radii, gap=0.03)
        self.set_actor_pose(self.phone_base, [bx, by, 0.0], yaw_quat(rng.uniform(-1, 1) * np.deg2rad(30)))
        self.set_actor_pose(self.phone, [px, py, self.phone_half[2]], yaw_quat(rng.uniform(-1, 1) * np.deg2rad(60)))

    # ------------------------------------------------------------------ success
    def _seated(self) -> dict[str, bool]:
        pp, pq = self.actor_pose(self.phone)
        bp, bq = self.actor_pose(self.phone_base)
        local = world_to_local(bp, bq, pp) - self.base.slot_center(0)
        centred = bool(abs(local[0]) <= self.tolerance and abs(local[1]) <= self.tolerance)
        resting = bool(-0.004 <= local[2] - self.phone_half[2] <= 0.006)
        dyaw = abs(wrap_angle(2.0 * (quat_yaw(pq) - quat_yaw(bq)))) / 2.0  # modulo a half turn
        aligned = bool(dyaw <= self.yaw_tolerance and tilt_angle(pq) <= np.deg2rad(10))
        return {"centred": centred, "resting": resting, "aligned": aligned}

    def evaluate(self) -> dict:
        seated = self._seated()
        grasped = self.agent.is_grasping(self.phone)
        ok = torch.tensor([all(seated.values())], device=grasped.device) & ~grasped
        return {"success": ok, **{k: torch.tensor([v]) for k, v in seated.items()}}

    # ------------------------------------------------------------------ expert
    def _pocket_pose(self, phone_yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """Phone pose seated in the pocket, the half turn closest to ``phone_yaw``."""
        bp, bq = self.actor_pose(self.phone_base)
        center = local_to_world(bp, bq, self.base.slot_center(0))
        yaw = quat_yaw(bq)
        if abs(wrap_angle(yaw - phone_yaw)) > np.pi / 2:
            yaw += np.pi
        return center, yaw_quat(yaw)

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Grasp the phone across its width, carry it above the pocket aligned, lower, release, retreat."""
        pp, pq = self.actor_pose(self.phone)
        grasp = pp + np.array([0.0, 0.0, 0.002])
        yield from self.grasp_keyframes(grasp, top_down_quat(quat_yaw(pq)), lift_height=0.10)
        pp, pq = self.actor_pose(self.phone)
        center, q = self._pocket_pose(quat_yaw(pq))
        rest_z = center[2] + self.phone_half[2] + 0.003
        above = carried_tcp_target((pp, pq), self.tcp_pose(), (center + np.array([0.0, 0.0, rest_z - center[2] + 0.04]), q))
        yield keyframe(*above, 0, 0)
        pp, pq = self.actor_pose(self.phone)
        seat = carried_tcp_target((pp, pq), self.tcp_pose(), (np.array([center[0], center[1], rest_z]), q))
        yield keyframe(*seat, 1, 1)
        yield keyframe(seat[0] + np.array([0.0, 0.0, 0.08]), seat[1], 1, 1)
