"""Carried-object annotations of stored demos (``policy.carry_frame``): what the gripper carries rigidly
over a keyframe, and where that object's tip is now and at the target.

For keyframe sample ``j`` of an episode (observation at control step ``f_j = keyframes.frame[j]``, target the
TCP pose at keyframe ``t_j = meta.keyframe_frames[j]``, see :func:`dnact_rl.data.collect.keyframe_targets`), the
episode's scene is rebuilt (a :class:`envs.simulator.KeyframeSimulator` reset to its ``(seed, variation)``) and
the recorded sim states of ``f_j`` and ``t_j`` are restored with ``set_state``:

* ``CARRIED`` — exactly one dynamic actor (not an articulation link, not kinematic) is grasped
  (ManiSkill's ``agent.is_grasping``) at both frames, the same one, and its pose in the TCP frame moves by at
  most ``max_shift`` metres and ``max_angle_deg`` degrees between them. A target keyframe that releases the
  object (the gripper command opens at ``t_j``: rule 2 of :mod:`dnact_rl.data.keyframes` puts the keyframe on the
  step the command changes, when the fingers already let go) is read one step before it, the arm settled there
  and the object still in the grasp: it was carried to where it is put down (PlaceWine's and PhoneOnBase's seats);
* ``TIP_NOW`` — the vertex of that actor's collision geometry farthest from the TCP at ``f_j`` (boxes: their 8
  corners, convex / triangle meshes: their vertices, cylinders: 16 points on each rim, capsules and spheres:
  their extreme points along the local axes), world frame;
* ``TIP_TARGET`` — the same vertex (same index: the object is rigid) at ``t_j`` (one step before, at a release).

A sample that carries nothing gets ``TIP_NOW = PROPRIO[:3]`` (the TCP now) and ``TIP_TARGET = TARGET_TRANS``, so
the carry-frame composition ``TIP_TARGET − R_target R_nowᵀ (TIP_NOW − tcp_now)`` is the TCP target itself.

``is_grasping`` reads the contacts of the last physics step, which ``set_state`` does not recompute: each frame
is restored, its recorded controller command re-applied (``steps.action``), one physics step taken to measure the
contacts, and the frame restored again before any pose is read.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from dnact_rl import keys
from dnact_rl.config import EnvConfig
from dnact_rl.geometry import pose_inverse, pose_multiply, quat_to_matrix, rotation_angle, to_numpy
from storage.demo_store import FRAME

__all__ = ["CarryAnnotator", "actor_vertices", "carry_annotations"]

#: points on each rim of a cylinder collision shape
_RIM_POINTS = 16


def _shape_points(shape: Any) -> np.ndarray | None:
    """Points ``(n, 3)`` of one SAPIEN PhysX collision shape in its own frame (None: a shape without extent)."""
    import sapien.physx as px

    if isinstance(shape, px.PhysxCollisionShapeBox):
        h = np.asarray(shape.half_size, dtype=np.float64)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        return signs * h
    if isinstance(shape, (px.PhysxCollisionShapeConvexMesh, px.PhysxCollisionShapeTriangleMesh)):
        return np.asarray(shape.vertices, dtype=np.float64) * np.asarray(shape.scale, dtype=np.float64)
    if isinstance(shape, px.PhysxCollisionShapeCylinder):  # PhysX cylinders lie along local x
        r, h = float(shape.radius), float(shape.half_length)
        a = np.linspace(0.0, 2 * math.pi, _RIM_POINTS, endpoint=False)
        rim = np.stack([np.zeros_like(a), r * np.cos(a), r * np.sin(a)], -1)
        return np.concatenate([rim + [-h, 0.0, 0.0], rim + [h, 0.0, 0.0]])
    if isinstance(shape, px.PhysxCollisionShapeCapsule):  # along local x
        r, h = float(shape.radius), float(shape.half_length)
        return np.array([[-h - r, 0, 0], [h + r, 0, 0], [-h, r, 0], [-h, -r, 0], [-h, 0, r], [-h, 0, -r],
                         [h, r, 0], [h, -r, 0], [h, 0, r], [h, 0, -r]], dtype=np.float64)
    if isinstance(shape, px.PhysxCollisionShapeSphere):
        r = float(shape.radius)
        return np.concatenate([np.eye(3), -np.eye(3)]) * r
    return None


def actor_vertices(actor: Any) -> np.ndarray:
    """The points of an actor's collision geometry ``(n, 3)`` in the actor frame (see the module docstring)."""
    import sapien.physx as px

    comp = actor._objs[0].find_component_by_type(px.PhysxRigidBaseComponent)  # noqa: SLF001 - the one sub-scene's entity
    out = []
    for shape in comp.collision_shapes if comp is not None else ():
        pts = _shape_points(shape)
        if pts is None:
            continue
        lp = shape.local_pose
        out.append(pts @ quat_to_matrix(np.asarray(lp.q, dtype=np.float64)).T + np.asarray(lp.p, dtype=np.float64))
    if not out:
        raise ValueError(f"actor {actor.name!r} has no collision shape with vertices")
    return np.concatenate(out)


def _movable_actors(env: Any) -> dict[str, Any]:
    """Dynamic, non-kinematic, visible actors of the scene (articulation links are not actors)."""
    import sapien.physx as px

    hidden = {id(o) for o in getattr(env, "_hidden_objects", [])}
    out = {}
    for name, actor in env.scene.actors.items():
        if id(actor) in hidden:
            continue
        comp = actor._objs[0].find_component_by_type(px.PhysxRigidDynamicComponent)  # noqa: SLF001
        if comp is not None and not bool(comp.kinematic) and comp.collision_shapes:
            out[name] = actor
    return out


def _pose(entity: Any) -> np.ndarray:
    """World pose (7,) float64 of a ManiSkill actor or link (one sub-scene)."""
    return entity.pose.raw_pose.detach().cpu().numpy().reshape(-1, 7)[0].astype(np.float64)


def _frame(sim: Any, state: np.ndarray, command: np.ndarray, actors: dict[str, Any]) -> tuple[set[str], np.ndarray, dict[str, np.ndarray]]:
    """Restore one recorded frame: ``(names of the grasped actors, TCP pose (7,), actor poses {name: (7,)})``."""
    env = sim.unwrapped
    sim.set_state(state)
    env.agent.set_action(torch.as_tensor(np.asarray(command, dtype=np.float32)).reshape(1, -1))
    env.scene.step()  # contacts of the restored frame (set_state does not recompute them)
    held = {n for n, a in actors.items() if bool(np.asarray(env.agent.is_grasping(a).cpu()).reshape(-1)[0])}
    sim.set_state(state)
    return held, _pose(env.agent.tcp), {n: _pose(a) for n, a in actors.items()}


def carry_annotations(sim: Any, steps: dict[str, Any], sample_frames: Any, target_frames: Any, tcp_now: Any,
                      target_trans: Any, max_shift: float = 0.015, max_angle_deg: float = 10.0) -> dict[str, torch.Tensor]:
    """``CARRIED (K,) bool, TIP_NOW (K, 3), TIP_TARGET (K, 3)`` float32 of one episode's K keyframe samples.

    Args:
        sim: a :class:`envs.simulator.KeyframeSimulator` of the episode's task, reset to its ``(seed, variation)``.
        steps: the recorded control steps, ``state (S, D)``, ``action (S, A)`` and ``gripper_open (S,)`` (the demo
            store's ``steps``).
        sample_frames: ``(K,)`` control step of each sample's observation (the store's ``keyframes.frame``).
        target_frames: ``(K,)`` control step of each sample's target keyframe (``meta.keyframe_frames``).
        tcp_now: ``(K, 3)`` TCP position of each observation (``PROPRIO[:, :3]``): ``TIP_NOW`` of a sample
            that carries nothing.
        target_trans: ``(K, 3)`` ``TARGET_TRANS``: ``TIP_TARGET`` of a sample that carries nothing.
        max_shift, max_angle_deg: largest motion of the object in the TCP frame between the two frames that still
            counts as rigidly carried.
    """
    f_now, f_target = (np.asarray(to_numpy(f), dtype=np.int64).reshape(-1) for f in (sample_frames, target_frames))
    K = f_now.shape[0]
    tcp_now = np.asarray(to_numpy(tcp_now), dtype=np.float64)
    target_trans = np.asarray(to_numpy(target_trans), dtype=np.float64)
    if f_target.shape != (K,) or tcp_now.shape != (K, 3) or target_trans.shape != (K, 3):
        raise ValueError(f"expected sample_frames (K,), target_frames (K,), tcp_now (K, 3) and target_trans (K, 3), got "
                         f"{f_now.shape}, {f_target.shape}, {tcp_now.shape}, {target_trans.shape}")
    state, command = to_numpy(steps["state"]), to_numpy(steps["action"])
    opened = np.asarray(to_numpy(steps["gripper_open"])).reshape(-1) > 0.5
    actors = _movable_actors(sim.unwrapped)
    vertices: dict[str, np.ndarray] = {}
    carried = np.zeros(K, dtype=bool)
    tip_now, tip_target = tcp_now.copy(), target_trans.copy()
    frames: dict[int, tuple] = {}
    for j in range(K):
        a, b = int(f_now[j]), int(f_target[j])
        released = b > 0 and opened[b] and not opened[b - 1]
        for f in (a, b) + ((b - 1,) if released else ()):
            if f not in frames:
                frames[f] = _frame(sim, state[f], command[f], actors)
        (held_a, tcp_a, poses_a), (held_b, tcp_b, poses_b) = frames[a], frames[b - 1 if released else b]
        if len(held_a) != 1 or held_a != held_b:
            continue
        name = next(iter(held_a))
        rel_a = pose_multiply(pose_inverse(tcp_a), poses_a[name])
        rel_b = pose_multiply(pose_inverse(tcp_b), poses_b[name])
        if np.linalg.norm(rel_a[:3] - rel_b[:3]) > max_shift or math.degrees(rotation_angle(rel_a[3:], rel_b[3:])) > max_angle_deg:
            continue
        if name not in vertices:
            vertices[name] = actor_vertices(actors[name])
        v = vertices[name]
        world_a = v @ quat_to_matrix(poses_a[name][3:]).T + poses_a[name][:3]
        world_b = v @ quat_to_matrix(poses_b[name][3:]).T + poses_b[name][:3]
        i = int(np.argmax(np.linalg.norm(world_a - tcp_a[:3], axis=1)))
        carried[j], tip_now[j], tip_target[j] = True, world_a[i], world_b[i]
    return {keys.CARRIED: torch.from_numpy(carried), keys.TIP_NOW: torch.from_numpy(tip_now).to(torch.float32),
            keys.TIP_TARGET: torch.from_numpy(tip_target).to(torch.float32)}


class CarryAnnotator:
    """:func:`carry_annotations` of stored episodes: ``annotator(episode) -> {CARRIED, TIP_NOW, TIP_TARGET}`` for a
    :class:`storage.demo_store.Episode`.

    Keeps one physics-only simulator per task and stored ``env_config`` across episodes (built on first use,
    reset to each episode's ``(seed, variation)``); :meth:`close` (or leaving its ``with`` block) closes them.
    Only expert demos of the task suite have the recorded sim states to annotate; another episode is an error.
    """

    def __init__(self) -> None:
        self._sims: dict[tuple[str, str], Any] = {}

    def __call__(self, episode: Any) -> dict[str, torch.Tensor]:
        from envs.simulator import KeyframeSimulator

        meta = episode.meta
        if meta.get("source", "expert") != "expert" or "keyframe_frames" not in meta or "state" not in episode.steps.keys():
            raise ValueError(f"policy.carry_frame: episode {episode.episode_id} (source {meta.get('source')!r}) has no recorded "
                             "expert sim states to annotate (only expert demos of the task suite have)")
        env_cfg = EnvConfig.from_dict(meta["env_config"]) if "env_config" in meta else EnvConfig()
        key = (str(meta["env_id"]), env_cfg.hash())
        if key not in self._sims:
            self._sims[key] = KeyframeSimulator(meta["env_id"], env_cfg, render=False)
        sim = self._sims[key]
        sim.reset(seed=int(meta["seed"]), variation=int(meta["variation"]))
        kf = episode.keyframes
        return carry_annotations(sim, episode.steps, kf[FRAME], meta["keyframe_frames"], kf[keys.PROPRIO][:, :3],
                                 kf[keys.TARGET_TRANS])

    def close(self) -> None:
        for sim in self._sims.values():
            sim.close()
        self._sims.clear()

    def __enter__(self) -> "CarryAnnotator":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
