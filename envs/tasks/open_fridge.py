"""OpenFridge: open the door of a tall one-door fridge (the paper's "open fridge")."""
from __future__ import annotations

import numpy as np

from mani_skill.utils.registration import register_env

from envs.spec import TaskSpec
from envs.tasks.open_door import HingedDoorEnv


@register_env("DNAct-OpenFridge-v0", max_episode_steps=2000)
class OpenFridgeEnv(HingedDoorEnv):
    """
    **Task Description:**
    A fridge (built from boxes with SAPIEN's articulation builder, taller than wide) stands on
    the table with its front towards the robot: a fridge compartment below with one door on a
    vertical revolute hinge at the robot's right side, a vertical bar handle near the door's
    free (left) edge, and a freezer compartment above behind a fixed panel. The robot must open
    the fridge door by its handle: "open the fridge door".

    **Randomizations:**
    - the fridge's front-centre position: x in [0.12, 0.18], y in [-0.05, 0.05]; yaw in [-10, 10] degrees

    **Success Conditions:**
    - the door's hinge angle exceeds 1.0 rad (about 57 degrees)
    """

    SPEC = TaskSpec(
        env_id="DNAct-OpenFridge-v0",
        name="open_fridge",
        variation_type="placement",
        num_variations=1,
        language_template="open the fridge door",
        description="open the door of a fridge by its handle",
        expected_keyframes=5,
    )
    depth = 0.26
    width = 0.26
    height = 0.48
    wall = 0.01
    #: height of the fridge door (from 5 mm above the bottom); the freezer panel fills the rest of the front
    door_height = 0.33
    handle_z = 0.20
    #: steeper than OpenDoor's: the wider door swings the handle closer to the robot, and the Panda's wrist
    #: (joint 6) nearer its limit on the last pull (with the fridge 4 cm nearer, OpenDoor's 0.95 reached it)
    approach_pitch = 1.1

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        cls.SPEC.check_variation(variation)
        return {}

    def _load_task(self, options: dict) -> None:
        builder, body, white, grey = self._start_cabinet()
        d, w, h, t = self.depth, self.width, self.height, self.wall
        top = self.door_height + 0.01  # underside of the freezer panel
        inside = [
            ([d / 2, 0, top - t / 2], [d / 2 - t, w / 2 - t, t / 2]),  # floor of the freezer
            # the freezer's fixed front panel, flush with the fridge door
            ([-self.door_thickness / 2, 0, (top + h - 0.005) / 2], [self.door_thickness / 2, w / 2 - 0.002, (h - 0.005 - top) / 2]),
        ]
        self._add_box_walls(body, [*self._shell_walls(d, w, h, t), *inside], white)
        self._add_door(builder, body, "fridge", -1.0, -w / 2, w - 0.002, self.door_height, white, grey)
        self.cabinet = self._finish_cabinet(builder, "fridge")
        self.door = self.cabinet.links_map["fridge_door"]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        # farther than OpenDoor's cabinet: nearer, the handle at this height can touch the Panda's hand at rest
        self._place_cabinet(rng, [0.12, -0.05], [0.18, 0.05], 10)

    def _target_door(self) -> tuple[int, float, float, float]:
        return 0, -1.0, -self.width / 2, self.width - 0.002
