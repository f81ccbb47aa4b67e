"""Primitive-built fixtures (grill, rack, safe, base, bowls, stick, dustpan ...) and scene placement shared by the tasks that import them.

Every fixture is assembled from SAPIEN boxes / cylinders (nothing to download) and is
described by a small frozen geometry dataclass, so that scene building, the scripted experts
and the success checks all read the same numbers. Fixture frames: origin at the centre of
the footprint on the table (z = 0 is the table top), local +x away from the robot, +y to the
robot's left, unless a builder says otherwise.

Quaternions are wxyz, as everywhere in dnact-rl; pose arithmetic is :mod:`dnact_rl.geometry`. Nothing here imports SAPIEN at module import
time; builders import it when called.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np


def place_discs(
    rng: np.random.Generator,
    regions: Sequence[tuple[Sequence[float], Sequence[float]]],
    radii: Sequence[float],
    gap: float = 0.01,
    tries: int = 2000,
    avoid: Sequence[tuple[Sequence[float], float]] = (),
) -> np.ndarray:
    """(n, 2) xy positions, object ``i`` uniform in the box ``regions[i] = ((x0, y0), (x1, y1))``,
    no two footprint discs (``radii``) closer than ``gap``, none within ``gap`` of the fixed
    discs ``avoid`` (``(xy, radius)`` pairs). Rejection sampling from ``rng``."""
    if len(regions) != len(radii):
        raise ValueError(f"expected one region per radius, got {len(regions)} regions and {len(radii)} radii")
    fixed = [(np.asarray(c, dtype=np.float64)[:2], float(r)) for c, r in avoid]
    for _ in range(tries):
        xy = np.zeros((len(radii), 2))
        ok = True
        for i, ((x0, y0), (x1, y1)) in enumerate(regions):
            xy[i] = rng.uniform([x0, y0], [x1, y1])
            if any(np.linalg.norm(xy[i] - xy[j]) < radii[i] + radii[j] + gap for j in range(i)) or any(
                np.linalg.norm(xy[i] - c) < radii[i] + r + gap for c, r in fixed
            ):
                ok = False
                break
        if ok:
            return xy
    raise RuntimeError(f"could not place {len(radii)} objects of radii {list(radii)} {gap} m apart in {list(regions)}")


# ----------------------------------------------------------------------------- building blocks


def _material(rgba: Sequence[float], roughness: float = 0.6):
    import sapien

    color = [float(c) for c in rgba]
    if len(color) == 3:
        color.append(1.0)
    mat = sapien.render.RenderMaterial(base_color=color)
    mat.roughness = roughness
    return mat


def _add_box(builder: Any, physical: Any, center: Sequence[float], half: Sequence[float], material: Any, collision: bool = True, density: float = 1000.0,
             quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0)) -> None:
    import sapien

    pose = sapien.Pose(p=[float(c) for c in center], q=[float(c) for c in quat])
    half = [float(h) for h in half]
    if collision:
        builder.add_box_collision(pose, half, material=physical, density=density)
    builder.add_box_visual(pose, half, material=material)


def _finish(env: Any, builder: Any, name: str, body_type: str) -> Any:
    """Park the actor below the table (apart from the others) until the task places it; build it."""
    import sapien

    builder.initial_pose = sapien.Pose(p=[0.0, 0.0, -1.0 - 0.3 * (zlib.crc32(name.encode()) % 17)])
    return env._build(builder, name, body_type)


# ----------------------------------------------------------------------------- trays (bowls, bases, racks)


@dataclass(frozen=True)
class TrayGeometry:
    """A floor plate with low walls around ``num_slots`` compartments laid out along local y.

    slot_half: (hx, hy) inner half extents of one compartment; floor: plate thickness;
    wall_height: wall height above the floor plate; wall: wall thickness. Slot 0 is at the most
    negative local y (the robot's right when the tray is not rotated). ``notch_half`` > 0 cuts a
    gap of that half width (centred at x = 0) into the two outer side walls, where fingers
    holding an object across its width can reach below the wall tops (a phone cradle).
    """

    slot_half: tuple[float, float]
    floor: float
    wall_height: float
    wall: float
    num_slots: int = 1
    notch_half: float = 0.0

    @property
    def outer_half(self) -> tuple[float, float]:
        hx, hy = self.slot_half
        return (hx + self.wall, self.num_slots * hy + (self.num_slots + 1) * self.wall / 2.0)

    @property
    def height(self) -> float:
        return self.floor + self.wall_height

    def slot_center(self, slot: int) -> np.ndarray:
        """Local (x, y, z) of the centre of compartment ``slot`` at the top of the floor plate."""
        if not 0 <= slot < self.num_slots:
            raise ValueError(f"slot must be in [0, {self.num_slots - 1}], got {slot}")
        pitch = 2.0 * self.slot_half[1] + self.wall
        y = (slot - (self.num_slots - 1) / 2.0) * pitch
        return np.array([0.0, y, self.floor])

    def inside_slot(self, local_point: Sequence[float], slot: int, margin: float = 0.0) -> bool:
        """Whether a local point lies over compartment ``slot`` (shrunk by ``margin``) below the wall tops."""
        c = self.slot_center(slot)
        d = np.asarray(local_point, dtype=np.float64) - c
        return bool(
            abs(d[0]) <= self.slot_half[0] - margin
            and abs(d[1]) <= self.slot_half[1] - margin
            and -0.01 <= d[2] <= self.wall_height + 0.01
        )


def build_tray(env: Any, name: str, geometry: TrayGeometry, rgba: Sequence[float], body_type: str = "kinematic") -> Any:
    """A tray: floor plate + outer walls + dividers between compartments (bowl, phone base, rack)."""
    g = geometry
    mat = _material(rgba)
    builder = env.scene.create_actor_builder()
    phys = env._physical_material()
    ox, oy = g.outer_half
    _add_box(builder, phys, [0.0, 0.0, g.floor / 2.0], [ox, oy, g.floor / 2.0], mat)
    zc, hz = g.floor + g.wall_height / 2.0, g.wall_height / 2.0
    # walls along x (front/back) and along y (sides and dividers)
    for sx in (-1.0, 1.0):
        _add_box(builder, phys, [sx * (ox - g.wall / 2.0), 0.0, zc], [g.wall / 2.0, oy, hz], mat)
    pitch = 2.0 * g.slot_half[1] + g.wall
    for k in range(g.num_slots + 1):
        y = -oy + g.wall / 2.0 + k * pitch
        if g.notch_half > 0 and k in (0, g.num_slots):
            half_len = (ox - g.notch_half) / 2.0
            for sx in (-1.0, 1.0):
                _add_box(builder, phys, [sx * (g.notch_half + half_len), y, zc], [half_len, g.wall / 2.0, hz], mat)
        else:
            _add_box(builder, phys, [0.0, y, zc], [ox, g.wall / 2.0, hz], mat)
    return _finish(env, builder, name, body_type)


# ----------------------------------------------------------------------------- dustpan


@dataclass(frozen=True)
class DustpanGeometry:
    """A flat pan open towards local -x, onto which objects can be pushed along the table.

    floor_half: (hx, hy) half extents of the floor plate (the pan's footprint); floor: plate
    thickness; ramp: length of the thin wedge that rises from the table (z = 0) to the plate's
    front edge; back_height / side_height: heights above the table of the back wall (behind the
    plate) and of the two side walls, which cover only the back ``side_depth`` of the plate, so
    that what a broom pushes along their front ends does not catch on them; wall: wall thickness; handle_height: top of the
    square post (half width ``handle_half``) that stands behind the back wall's middle.
    """

    floor_half: tuple[float, float]
    floor: float
    ramp: float
    back_height: float
    side_height: float
    side_depth: float
    wall: float
    handle_height: float
    handle_half: float = 0.01

    def inside(self, local_point: Sequence[float], margin: float = 0.0) -> bool:
        """Whether a local point lies over the floor plate (shrunk by ``margin``), below the back wall's top."""
        p = np.asarray(local_point, dtype=np.float64)
        hx, hy = self.floor_half
        return bool(abs(p[0]) <= hx - margin and abs(p[1]) <= hy - margin and -0.005 <= p[2] <= self.back_height)


def build_dustpan(env: Any, name: str, geometry: DustpanGeometry, rgba: Sequence[float], handle_rgba: Sequence[float] | None = None) -> Any:
    """A kinematic dustpan: floor plate, front ramp, back wall, short side walls, handle post."""
    g, mat = geometry, _material(rgba)
    builder, phys = env.scene.create_actor_builder(), env._physical_material()
    hx, hy = g.floor_half
    _add_box(builder, phys, [0.0, 0.0, g.floor / 2.0], [hx, hy, g.floor / 2.0], mat)
    # ramp: a plate of thickness ``floor`` whose top face rises from the table at x = -hx - ramp to the
    # plate's front edge (x = -hx, z = floor); it runs on 1 cm into the table, so that objects pushed
    # onto it meet its face, not an edge flush with the table
    slope = float(np.arctan2(g.floor, g.ramp))
    tangent, normal = np.array([np.cos(slope), 0.0, np.sin(slope)]), np.array([-np.sin(slope), 0.0, np.cos(slope)])
    sunk = 0.01
    centre = np.array([-hx - g.ramp / 2.0, 0.0, g.floor / 2.0]) - normal * g.floor / 2.0 - tangent * sunk / 2.0
    ramp_q = [np.cos(-slope / 2.0), 0.0, np.sin(-slope / 2.0), 0.0]
    _add_box(builder, phys, centre, [(np.hypot(g.ramp, g.floor) + sunk) / 2.0, hy, g.floor / 2.0], mat, quat=ramp_q)
    _add_box(builder, phys, [hx + g.wall / 2.0, 0.0, g.back_height / 2.0], [g.wall / 2.0, hy + g.wall, g.back_height / 2.0], mat)
    for sy in (-1.0, 1.0):
        _add_box(builder, phys, [hx - g.side_depth / 2.0, sy * (hy + g.wall / 2.0), g.side_height / 2.0],
                 [g.side_depth / 2.0, g.wall / 2.0, g.side_height / 2.0], mat)
    handle = mat if handle_rgba is None else _material(handle_rgba)
    _add_box(builder, phys, [hx + g.wall + g.handle_half, 0.0, g.handle_height / 2.0], [g.handle_half, g.handle_half, g.handle_height / 2.0], handle)
    return _finish(env, builder, name, "kinematic")


# ----------------------------------------------------------------------------- shelf unit (safe)


@dataclass(frozen=True)
class ShelfGeometry:
    """A cabinet with ``num_shelves`` compartments stacked in z, open towards local -x.

    inner_half: (hx, hy) inner half depth / half width; gap: clear height of each compartment;
    board: thickness of every board (floor, shelves, top, back, sides); lift: height of the
    bottom board's underside above the table.
    """

    inner_half: tuple[float, float]
    gap: float
    board: float
    num_shelves: int = 3
    lift: float = 0.0

    @property
    def outer_half(self) -> tuple[float, float]:
        return (self.inner_half[0] + self.board / 2.0, self.inner_half[1] + self.board)

    @property
    def height(self) -> float:
        return self.lift + self.num_shelves * (self.gap + self.board) + self.board

    def shelf_floor(self, shelf: int) -> float:
        """Local z of the top surface of the board under compartment ``shelf`` (0 = bottom)."""
        if not 0 <= shelf < self.num_shelves:
            raise ValueError(f"shelf must be in [0, {self.num_shelves - 1}], got {shelf}")
        return self.lift + self.board + shelf * (self.gap + self.board)

    def compartment_center(self, shelf: int) -> np.ndarray:
        """Local (x, y, z) of the centre of the floor of compartment ``shelf``."""
        return np.array([-self.board / 2.0, 0.0, self.shelf_floor(shelf)])

    def inside(self, local_point: Sequence[float], shelf: int) -> bool:
        """Whether a local point lies inside compartment ``shelf`` (behind the front opening)."""
        p = np.asarray(local_point, dtype=np.float64)
        c = self.compartment_center(shelf)
        return bool(
            abs(p[0] - c[0]) <= self.inner_half[0]
            and abs(p[1]) <= self.inner_half[1]
            and c[2] - 0.005 <= p[2] <= c[2] + self.gap
        )


def build_shelf_unit(env: Any, name: str, geometry: ShelfGeometry, rgba: Sequence[float], body_type: str = "kinematic") -> Any:
    """Cabinet with back, sides, top and ``num_shelves + 1`` horizontal boards, open at local -x."""
    g = geometry
    mat = _material(rgba)
    builder = env.scene.create_actor_builder()
    phys = env._physical_material()
    ox, oy = g.outer_half
    top = g.height
    b = g.board
    if g.lift > 0:  # plinth
        _add_box(builder, phys, [0.0, 0.0, g.lift / 2.0], [ox, oy, g.lift / 2.0], mat)
    for k in range(g.num_shelves + 1):
        z = g.lift + b / 2.0 + k * (g.gap + b)
        _add_box(builder, phys, [0.0, 0.0, z], [ox, oy, b / 2.0], mat)
    zc, hz = (g.lift + top) / 2.0, (top - g.lift) / 2.0
    _add_box(builder, phys, [ox - b / 2.0, 0.0, zc], [b / 2.0, oy, hz], mat)  # back
    for sy in (-1.0, 1.0):
        _add_box(builder, phys, [0.0, sy * (oy - b / 2.0), zc], [ox, b / 2.0, hz], mat)
    return _finish(env, builder, name, body_type)


# ----------------------------------------------------------------------------- tools and objects


@dataclass(frozen=True)
class LToolGeometry:
    """L-shaped stick: a handle along local +x from x = 0 to ``handle_length`` and a hook at its far
    end reaching towards local +y by ``hook_reach``. ``width`` is the bar width, ``height`` its height.
    ``hook_back`` > 0 extends the hook towards local -y by that much too (a T: a broom or a rake).
    The actor origin is the centre of the handle's near end at mid height."""

    handle_length: float
    hook_reach: float
    width: float
    height: float
    hook_back: float = 0.0

    @property
    def hook_inner_x(self) -> float:
        """Local x of the hook face that looks back along the handle (the face that drags)."""
        return self.handle_length - self.width

    @property
    def hook_mid_y(self) -> float:
        """Local y of the middle of the hook's free reach (beside the handle)."""
        return self.width / 2.0 + self.hook_reach / 2.0


def build_l_tool(env: Any, name: str, geometry: LToolGeometry, rgba: Sequence[float]) -> Any:
    """The L-shaped stick used to drag objects (dynamic, light wood density)."""
    g = geometry
    mat = _material(rgba, roughness=0.4)
    builder = env.scene.create_actor_builder()
    phys = env._physical_material()
    _add_box(builder, phys, [g.handle_length / 2.0, 0.0, 0.0], [g.handle_length / 2.0, g.width / 2.0, g.height / 2.0], mat, density=500.0)
    for side, reach in ((1.0, g.hook_reach), (-1.0, g.hook_back)):
        if reach > 0:
            _add_box(
                builder,
                phys,
                [g.handle_length - g.width / 2.0, side * (g.width / 2.0 + reach / 2.0), 0.0],
                [g.width / 2.0, reach / 2.0, g.height / 2.0],
                mat,
                density=500.0,
            )
    return _finish(env, builder, name, "dynamic")


def build_upright_cylinder(env: Any, name: str, radius: float, half_height: float, rgba: Sequence[float], body_type: str = "dynamic", neck: tuple[float, float] | None = None) -> Any:
    """A cylinder whose axis is local +z (SAPIEN cylinders lie along x; this rotates them up).

    ``neck = (radius, length)`` adds a narrower cylinder on top (a bottle neck).
    """
    import sapien

    mat = _material(rgba, roughness=0.3)
    up = sapien.Pose(q=[np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0])  # x -> z
    builder = env.scene.create_actor_builder()
    phys = env._physical_material()
    builder.add_cylinder_collision(up, radius=radius, half_length=half_height, material=phys)
    builder.add_cylinder_visual(up, radius=radius, half_length=half_height, material=mat)
    if neck is not None:
        nr, nl = neck
        pose = sapien.Pose(p=[0.0, 0.0, half_height + nl / 2.0], q=up.q)
        builder.add_cylinder_collision(pose, radius=nr, half_length=nl / 2.0, material=phys, density=300.0)
        builder.add_cylinder_visual(pose, radius=nr, half_length=nl / 2.0, material=mat)
    return _finish(env, builder, name, body_type)


def build_lying_capsule(env: Any, name: str, radius: float, half_length: float, rgba: Sequence[float]) -> Any:
    """A capsule lying along local x (a drumstick)."""
    mat = _material(rgba)
    builder = env.scene.create_actor_builder()
    phys = env._physical_material()
    builder.add_capsule_collision(radius=radius, half_length=half_length, material=phys)
    builder.add_capsule_visual(radius=radius, half_length=half_length, material=mat)
    return _finish(env, builder, name, "dynamic")


@dataclass(frozen=True)
class GrillGeometry:
    """A grill: a box body of half extents ``half`` (x, y) and ``height``, with dark bars on top."""

    half: tuple[float, float]
    height: float
    bars: int = 6


def build_grill(env: Any, name: str, geometry: GrillGeometry, body_rgba: Sequence[float] = (0.15, 0.15, 0.17, 1.0), bar_rgba: Sequence[float] = (0.55, 0.55, 0.58, 1.0)) -> Any:
    """Grill body (collision) with visual bars along local y on its top surface."""
    g = geometry
    builder = env.scene.create_actor_builder()
    phys = env._physical_material()
    _add_box(builder, phys, [0.0, 0.0, g.height / 2.0], [g.half[0], g.half[1], g.height / 2.0], _material(body_rgba))
    bar = _material(bar_rgba, roughness=0.3)
    for k in range(g.bars):
        x = -g.half[0] + (k + 0.5) * 2.0 * g.half[0] / g.bars
        _add_box(builder, phys, [x, 0.0, g.height + 0.001], [0.004, g.half[1] * 0.95, 0.001], bar, collision=False)
    return _finish(env, builder, name, "kinematic")
