"""Generalization variants of the suite (the paper's generalization table), one env id each.

Each variant subclasses a training task, keeps its language template and variations, and
changes one thing the policy never saw in training:

* **distractors** — extra objects of other shapes and colours on the table
  (``PutInBowl``, ``PutInSafe``, ``PutInDrawer``);
* **new positions** — the task's fixture is placed outside the training range
  (``PlaceWine``, ``MeatOffGrill``);
* **larger object** — the manipulated object is 1.5 times as large (``SlideBlock``).

``SPEC.generalization_of`` names the training task, so ``envs.tasks.GENERALIZATION`` lists
these separately from ``envs.tasks.TASKS``.
"""
from __future__ import annotations

import re
from dataclasses import replace
from typing import Any, Sequence

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import local_to_world, yaw_quat
from envs.spec import COLOR_NAMES, distinct_colors
from envs.tasks._builders import build_upright_cylinder, place_discs
from envs.tasks.meat_off_grill import MeatOffGrillEnv
from envs.tasks.pick_and_place import PutInBowlEnv
from envs.tasks.place_wine import PlaceWineEnv
from envs.tasks.put_in_drawer import PutInDrawerEnv
from envs.tasks.put_in_safe import PutInSafeEnv
from envs.tasks.slide_block import SlideBlockEnv

#: Footprint radius (m) every distractor is placed with.
DISTRACTOR_RADIUS = 0.035


def _variant_spec(base: type, suffix: str, what: str) -> Any:
    """The base task's spec under the id ``DNAct-<Name><Suffix>-v0`` (``envs.spec`` ids have no
    inner hyphen), marked as its generalization."""
    spec = base.SPEC
    name = spec.env_id[len("DNAct-") : spec.env_id.rindex("-v")]
    return replace(
        spec,
        env_id=f"DNAct-{name}{suffix}-v0",
        name=f"{spec.name}_{re.sub(r'(?<!^)(?=[A-Z])', '_', suffix).lower()}",
        description=f"{spec.description} ({what})",
        generalization_of=spec.env_id,
    )


class _Distractors:
    """Mixin: ``num_distractors`` objects (alternately upright cylinders and flat boxes — never
    cubes, bowls or the task's objects) in colours of the paper's set."""

    num_distractors = 3

    def _load_distractors(self) -> None:
        self.distractors = []
        for i in range(self.num_distractors):
            if i % 2 == 0:
                actor = build_upright_cylinder(self, f"distractor_{i}", 0.02, 0.03, (0.5, 0.5, 0.5, 1.0))
            else:
                actor = self._build_box(f"distractor_{i}", [0.03, 0.018, 0.012], "gray", density=500.0)
            self.distractors.append(actor)

    def _distractor_rest_z(self, i: int) -> float:
        return 0.03 if i % 2 == 0 else 0.012

    def _place_distractors(self, rng: np.random.Generator, regions: Sequence, avoid: Sequence, avoid_color: str | None = None) -> None:
        """Place the distractors in ``regions`` (one box per distractor) away from the ``avoid`` discs."""
        xy = place_discs(rng, regions, [DISTRACTOR_RADIUS] * self.num_distractors, gap=0.015, avoid=avoid)
        colors = distinct_colors(avoid_color or "", self.num_distractors, offset=int(rng.integers(1000))) if avoid_color else [
            COLOR_NAMES[int(k)] for k in rng.choice(len(COLOR_NAMES), size=self.num_distractors, replace=False)
        ]
        for i, (actor, (x, y), color) in enumerate(zip(self.distractors, xy, colors)):
            self.set_actor_pose(actor, [x, y, self._distractor_rest_z(i)], yaw_quat(rng.uniform(-np.pi, np.pi)))
            self.set_actor_color(actor, color)

    def distractor_positions(self) -> np.ndarray:
        """(num_distractors, 3) world positions of the distractors."""
        return np.stack([self.actor_pose(a)[0] for a in self.distractors])


# ----------------------------------------------------------------------------- distractors


@register_env("DNAct-PutInBowlDistractor-v0", max_episode_steps=2000)
class PutInBowlDistractorEnv(_Distractors, PutInBowlEnv):
    """
    **Task Description:**
    PutInBowl ("put the cube in the {color} bowl") with three distractor objects — upright
    cylinders and flat boxes in other colours of the paper's set — on the table among the
    cube and the bowls.

    **Randomizations:**
    - as DNAct-PutInBowl-v0, plus the distractors' positions (x in [-0.2, 0.2], y in
      [-0.3, 0.3], clear of the cube and the bowls), yaws and colours (never the named colour)

    **Success Conditions:**
    - as DNAct-PutInBowl-v0: the cube inside the named bowl, not grasped
    """

    SPEC = _variant_spec(PutInBowlEnv, "Distractor", "with distractor objects")

    def _load_extra(self, options: dict) -> None:
        self._load_distractors()

    def _place_extra(self, rng: np.random.Generator, occupied: np.ndarray) -> None:
        _, radii = self._footprints()
        region = ((-0.2, -0.3), (0.2, 0.3))
        self._place_distractors(rng, [region] * self.num_distractors, list(zip(occupied, radii)), avoid_color=COLOR_NAMES[self.variation])


@register_env("DNAct-PutInSafeDistractor-v0", max_episode_steps=2000)
class PutInSafeDistractorEnv(_Distractors, PutInSafeEnv):
    """
    **Task Description:**
    PutInSafe ("put the money away in the safe on the {shelf} shelf") with three distractor
    objects (upright cylinders and flat boxes of the paper's colours) on the table beside the
    safe and the note's stand.

    **Randomizations:**
    - as DNAct-PutInSafe-v0, plus the distractors' positions (x in [-0.2, 0.2], y in [-0.32, 0.32],
      clear of the safe, the stand and the corridor the note travels along), yaws and colours

    **Success Conditions:**
    - as DNAct-PutInSafe-v0: the note inside the named shelf's compartment, flat, not grasped
    """

    SPEC = _variant_spec(PutInSafeEnv, "Distractor", "with distractor objects")

    def _load_extra(self, options: dict) -> None:
        self._load_distractors()

    def _place_extra(self, rng: np.random.Generator) -> None:
        sp, sq = self.actor_pose(self.safe_unit)
        safe_r = float(np.hypot(*self.safe.outer_half))
        # the corridor from behind the stand (where the hand approaches) to the safe's opening,
        # as wide as the hand (0.1 m either side of the note's path)
        corridor = [(local_to_world(sp, sq, [x, 0.0, 0.0]), 0.12) for x in np.arange(-0.55, 0.0, 0.05)]
        region = ((-0.2, -0.32), (0.2, 0.32))
        self._place_distractors(rng, [region] * self.num_distractors, [(sp, safe_r), *corridor])


@register_env("DNAct-PutInDrawerDistractor-v0", max_episode_steps=4000)
class PutInDrawerDistractorEnv(_Distractors, PutInDrawerEnv):
    """
    **Task Description:**
    PutInDrawer ("put the item in the {level} drawer") with three distractor objects
    (upright cylinders and flat boxes of the paper's colours, never cubes like the item) on
    the table on the item's side, beyond the item.

    **Randomizations:**
    - as DNAct-PutInDrawer-v0, plus the distractors' positions (x in [0.06, 0.22], |y| in
      [0.14, 0.3] on the item's side of the table), yaws and colours

    **Success Conditions:**
    - as DNAct-PutInDrawer-v0: the item inside the named drawer, not grasped
    """

    SPEC = _variant_spec(PutInDrawerEnv, "Distractor", "with distractor objects")

    def _load_task(self, options: dict) -> None:
        super()._load_task(options)
        self._load_distractors()

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        super()._init_task(rng, variation)
        item, _ = self.actor_pose(self.item)
        side = 1.0 if item[1] >= 0 else -1.0  # the item's side of the table (the chest is on the other)
        y0, y1 = sorted((side * 0.14, side * 0.3))
        region = ((0.06, y0), (0.22, y1))
        self._place_distractors(rng, [region] * self.num_distractors, [(item, 0.04)])


# ----------------------------------------------------------------------------- new positions


@register_env("DNAct-PlaceWineNewPosition-v0", max_episode_steps=2000)
class PlaceWineNewPositionEnv(PlaceWineEnv):
    """
    **Task Description:**
    PlaceWine ("stack the wine bottle to the {slot} of the rack") with the rack placed to one
    side of the table, outside the training range of its position.

    **Randomizations:**
    - the rack's centre in x in [0.0, 0.1], |y| in [0.13, 0.19] on a random side (training:
      x in [0.06, 0.14], |y| <= 0.08), yaw in [-15, 15] degrees
    - the bottle on the other side: x in [-0.15, -0.02], |y| in [0.0, 0.22]
    - the variation (0: left, 1: middle, 2: right) decides the slot

    **Success Conditions:**
    - as DNAct-PlaceWine-v0: the bottle upright in the named slot, not grasped
    """

    SPEC = _variant_spec(PlaceWineEnv, "NewPosition", "rack outside the training positions")

    def _regions(self, rng: np.random.Generator) -> list:
        side = float(rng.choice([-1.0, 1.0]))
        ry = sorted((side * 0.13, side * 0.19))
        by = sorted((-side * 0.0, -side * 0.22))
        return [((0.0, ry[0]), (0.1, ry[1])), ((-0.15, by[0]), (-0.02, by[1]))]


@register_env("DNAct-MeatOffGrillNewPosition-v0", max_episode_steps=2000)
class MeatOffGrillNewPositionEnv(MeatOffGrillEnv):
    """
    **Task Description:**
    MeatOffGrill ("take the {meat} off the grill") with the grill placed nearer the robot and
    to one side, outside the training range of its position.

    **Randomizations:**
    - the grill's centre in x in [-0.1, -0.02], |y| in [0.1, 0.16] on a random side (training:
      x in [0.0, 0.1], |y| <= 0.06), yaw in [-15, 15] degrees
    - the pieces on the grill and the variation as in DNAct-MeatOffGrill-v0

    **Success Conditions:**
    - as DNAct-MeatOffGrill-v0: the named piece on the table beside the grill, the other on it
    """

    SPEC = _variant_spec(MeatOffGrillEnv, "NewPosition", "grill outside the training positions")

    def _grill_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        side = float(rng.choice([-1.0, 1.0]))
        xy = np.array([rng.uniform(-0.1, -0.02), side * rng.uniform(0.1, 0.16)])
        return xy, float(rng.uniform(-1, 1) * self.max_grill_yaw)


# ----------------------------------------------------------------------------- larger object


@register_env("DNAct-SlideBlockLarge-v0", max_episode_steps=2000)
class SlideBlockLargeEnv(SlideBlockEnv):
    """
    **Task Description:**
    SlideBlock ("slide the block to the {color} target") with a block 1.5 times as large
    (6 cm instead of 4 cm edges).

    **Randomizations:**
    - as DNAct-SlideBlock-v0

    **Success Conditions:**
    - the block's centre within 0.035 m (per axis) of the named target's centre, the block
      still flat on the table (centre below its half size + 1 cm)
    """

    SPEC = _variant_spec(SlideBlockEnv, "Large", "larger block")
    block_half = 0.03

    def evaluate(self) -> dict:
        block = self.block.pose.p
        target = self._target().pose.p
        inside = (torch.abs(block[..., :2] - target[..., :2]) < 0.035).all(dim=-1)
        flat = block[..., 2] < self.block_half + 0.01
        return {"success": inside & flat, "distance": torch.linalg.norm(block[..., :2] - target[..., :2], dim=-1)}
