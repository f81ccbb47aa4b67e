"""Import ManiSkill trajectory files (``.h5`` + ``.json``) into the demo store.

ManiSkill's tools (``mani_skill/examples/motionplanning/panda/run.py``,
``mani_skill.utils.wrappers.RecordEpisode``) write

* ``<name>.json``: ``env_info`` (``env_id``, ``env_kwargs``, ``max_episode_steps``) and
  ``episodes`` (``episode_id``, ``episode_seed``, ``reset_kwargs``, ``control_mode``,
  ``elapsed_steps``, ``success``);
* ``<name>.h5``: one group ``traj_<episode_id>`` per episode with ``actions (T, A)``,
  ``env_states`` (nested ``actors/<name>`` and ``articulations/<name>`` arrays of ``T + 1``
  states), ``success``/``terminated``/``truncated (T,)`` and optionally ``obs``.

:func:`import_maniskill_trajectories` rebuilds the env (same id and kwargs, CPU physics,
``obs_mode="none"``) with **our** cameras added (``envs.cameras.camera_configs`` of
``cfg.env``: the same names, poses and image size as the task suite; the wrist camera on
``panda_hand``), resets it to the episode's reset kwargs, and **replays the recorded states**
(``set_state_dict``) — not the actions — so the imported episode is exactly the recorded one.
At every state it reads the robot (qpos, qvel, TCP pose); the gripper state is the sign of the
gripper command in effect (the last action entry, > 0 = open, as for ManiSkill's Panda
controllers). Keyframes are extracted with the same rule as for our experts
(:func:`dnact_rl.data.collect.keyframe_targets`), the cameras are rendered only at the sample
frames, and the episode is written as ``<env_id>/maniskill-<file stem>-<episode_id>``.

Differences from our expert demos (stored in ``meta``): ``source = "maniskill"``; the
trajectories carry no collision flag, so ``ignore_collisions`` is 0 everywhere, and no keyframe
commands, so target poses are the measured TCP poses (``target_pose = "measured"``); ``task_id`` is
the suite index when the env is a suite task, else ``-1`` (the keyframe dataset then assigns
it an id after the suite's); the instruction is the given one or the env id's words
(``"PickCube-v1"`` → ``"pick cube"``); ``steps.state`` is our env's flat state at each recorded
state. Only successful episodes are imported (like our collection); existing ids are skipped,
so an interrupted import resumes.
"""
from __future__ import annotations

import json
import logging
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dnact_rl import keys
from dnact_rl.errors import DNActError
from dnact_rl.geometry import to_numpy

log = logging.getLogger(__name__)

__all__ = ["ImportReport", "import_maniskill_trajectories", "read_trajectory_json"]


class ManiSkillImportError(DNActError, RuntimeError):
    """A trajectory file is missing, unreadable or inconsistent with its JSON; names the file."""


@dataclass
class ImportReport:
    out_dir: Path
    imported: list[str] = field(default_factory=list)
    existing: list[str] = field(default_factory=list)
    skipped_unsuccessful: list[int] = field(default_factory=list)
    seconds: float = 0.0


def read_trajectory_json(traj_h5: str | Path, json_path: str | Path | None = None) -> dict[str, Any]:
    """The JSON document beside a ManiSkill ``.h5`` trajectory file (checked for the needed fields)."""
    h5 = Path(traj_h5)
    jp = Path(json_path) if json_path is not None else h5.with_suffix(".json")
    if not jp.is_file():
        raise ManiSkillImportError(f"trajectory metadata {jp} not found (ManiSkill writes it beside {h5.name})")
    try:
        doc = json.loads(jp.read_text())
        env_id = doc["env_info"]["env_id"]
        episodes = doc["episodes"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ManiSkillImportError(f"trajectory metadata {jp} is not ManiSkill's format (env_info.env_id, episodes): {e}") from e
    if not isinstance(env_id, str) or not isinstance(episodes, list):
        raise ManiSkillImportError(f"trajectory metadata {jp}: env_info.env_id must be a string and episodes a list")
    return doc


def _default_instruction(env_id: str) -> str:
    name = env_id.split("-v")[0]
    return " ".join(w.lower() for w in re.findall(r"[A-Z][a-z0-9]*|[a-z0-9]+", name))


def _make_env(env_id: str, env_kwargs: dict[str, Any], cfg: Any):
    import gymnasium as gym  # noqa: F401  (registers nothing, but ManiSkill needs it importable)
    import mani_skill.envs  # noqa: F401  (registers the ManiSkill envs)
    from mani_skill.utils.registration import REGISTERED_ENVS

    from envs.cameras import WRIST_MOUNT_LINK, camera_configs

    if env_id not in REGISTERED_ENVS:
        raise ManiSkillImportError(f"env {env_id!r} of the trajectory is not a registered ManiSkill env")
    base = REGISTERED_ENVS[env_id].cls
    names = tuple(cfg.env.camera_names)
    size = int(cfg.env.image_size)

    class _WithSuiteCameras(base):  # type: ignore[misc, valid-type]
        @property
        def _default_sensor_configs(self):
            mount = self.agent.robot.links_map[WRIST_MOUNT_LINK] if "wrist" in names else None
            return camera_configs(names, size, wrist_mount=mount)

    _WithSuiteCameras.__name__ = f"{base.__name__}WithSuiteCameras"
    kwargs = {k: v for k, v in env_kwargs.items() if k not in ("sensor_configs", "human_render_camera_configs",
                                                                 "viewer_camera_configs", "render_mode", "num_envs")}
    kwargs.update(obs_mode="none", sim_backend="physx_cpu", num_envs=1)
    return _WithSuiteCameras(**kwargs)


def _batched_state(state: dict) -> dict:
    import torch

    return {k: _batched_state(v) if isinstance(v, dict) else torch.as_tensor(np.asarray(v))[None] for k, v in state.items()}


def import_maniskill_trajectories(
    traj_h5: str | Path,
    out_dir: str | Path,
    cfg: Any,
    *,
    json_path: str | Path | None = None,
    episodes: Sequence[int] | None = None,
    task_id: int | None = None,
    instruction: str | None = None,
    progress: bool = True,
) -> ImportReport:
    """Import the (successful) episodes of a ManiSkill trajectory file into the store ``out_dir``.

    ``cfg`` is a ``DNActConfig`` (cameras, image size, bounds, ``demos`` keyframe rule and
    horizon); ``episodes`` restricts to those episode ids; ``task_id`` / ``instruction``
    override the defaults described in the module docstring.
    """
    import h5py

    import envs
    from dnact_rl.data.collect import keyframe_targets
    from envs.observation import camera_observation, proprio_vector, render_cameras
    from storage.demo_store import DemoStore, episode_id_for

    t_start = time.perf_counter()
    h5_path = Path(traj_h5)
    if not h5_path.is_file():
        raise ManiSkillImportError(f"trajectory file {h5_path} not found")
    doc = read_trajectory_json(h5_path, json_path)
    env_id = doc["env_info"]["env_id"]
    env_kwargs = dict(doc["env_info"].get("env_kwargs") or {})
    suite = envs.list_tasks()
    tid = int(task_id) if task_id is not None else (suite.index(env_id) if env_id in suite else -1)
    text = instruction if instruction is not None else _default_instruction(env_id)
    store = DemoStore(out_dir)
    report = ImportReport(Path(out_dir))
    wanted = None if episodes is None else {int(e) for e in episodes}
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", h5_path.stem)
    env = None
    try:
        f = h5py.File(h5_path, "r")
    except OSError as e:
        raise ManiSkillImportError(f"trajectory file {h5_path} is not a readable HDF5 file: {e}") from e
    try:
        eps = [e for e in doc["episodes"] if wanted is None or int(e["episode_id"]) in wanted]
        it = eps
        if progress:
            from tqdm.auto import tqdm

            it = tqdm(eps, desc=f"import {env_id}", unit="episode")
        for e in it:
            epi = int(e["episode_id"])
            if not e.get("success", True):
                report.skipped_unsuccessful.append(epi)
                continue
            eid = episode_id_for(env_id, f"maniskill-{stem}-{epi}")
            if eid in store:
                report.existing.append(eid)
                continue
            group = f"traj_{epi}"
            if group not in f:
                raise ManiSkillImportError(f"trajectory file {h5_path} has no group {group} for episode {epi} of its JSON")
            try:
                actions = np.asarray(f[group]["actions"], dtype=np.float32)
                from mani_skill.trajectory.utils import dict_to_list_of_dicts

                states = dict_to_list_of_dicts(f[group]["env_states"])
            except (KeyError, OSError) as ex:
                raise ManiSkillImportError(f"trajectory file {h5_path}, {group}: missing or unreadable actions/env_states: {ex}") from ex
            if len(states) != len(actions) + 1:
                raise ManiSkillImportError(f"trajectory file {h5_path}, {group}: {len(states)} env states for {len(actions)} actions "
                                           "(expected one more state than actions)")
            if env is None:
                env = _make_env(env_id, env_kwargs, cfg)
            reset_kwargs = dict(e.get("reset_kwargs") or {})
            seed = reset_kwargs.pop("seed", e.get("episode_seed"))
            seed = int(seed[0] if isinstance(seed, (list, tuple)) else seed) if seed is not None else None
            env.reset(seed=seed, **reset_kwargs)
            base = env.unwrapped
            rows: dict[str, list[np.ndarray]] = {k: [] for k in ("qpos", "qvel", "gripper_open", "tcp_pose", "action", "state", "keyframe_action")}
            for t, st in enumerate(states):
                base.set_state_dict(_batched_state(st))
                robot = base.agent.robot
                cmd = actions[max(t - 1, 0)]
                rows["qpos"].append(to_numpy(robot.get_qpos())[0].astype(np.float32))
                rows["qvel"].append(to_numpy(robot.get_qvel())[0].astype(np.float32))
                rows["tcp_pose"].append(to_numpy(base.agent.tcp.pose.raw_pose)[0].astype(np.float32))
                rows["gripper_open"].append(np.float32(1.0 if cmd[-1] > 0 else 0.0))
                rows["action"].append(actions[t] if t < len(actions) else actions[-1])
                rows["state"].append(to_numpy(base.get_state())[0].astype(np.float32))
                rows["keyframe_action"].append(np.zeros(9, np.float32))
            steps = {k: np.stack(v).astype(np.float32) for k, v in rows.items()}
            samples, kfs, targets = keyframe_targets(steps, cfg.demos.velocity_threshold, cfg.demos.stopped_buffer, "measured")
            obs_rows: dict[str, list[np.ndarray]] = {k: [] for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS)}
            proprio = []
            for j, fr in enumerate(samples):
                base.set_state_dict(_batched_state(states[fr]))
                images, params = render_cameras(base, tuple(cfg.env.camera_names))
                obs = camera_observation(images, params, tuple(cfg.env.camera_names), cfg.env.bounds)
                for k in obs_rows:
                    obs_rows[k].append(obs[k])
                proprio.append(proprio_vector(steps["tcp_pose"][fr], float(steps["gripper_open"][fr]), steps["qpos"][fr], j,
                                              int(cfg.env.max_keyframes)))
            kf = {k: np.stack(v) for k, v in obs_rows.items()}
            kf[keys.PROPRIO] = np.stack(proprio).astype(np.float32)
            kf[keys.KEYFRAME_INDEX] = np.arange(len(samples), dtype=np.int64)
            kf[keys.ACTION] = targets
            kf["frame"] = np.asarray(samples, dtype=np.int64)
            meta = {
                "env_id": env_id, "task": env_id, "task_id": tid, "env_kwargs": env_kwargs, "seed": seed, "variation": 0,
                "instruction": text, "control_mode": e.get("control_mode", env_kwargs.get("control_mode")), "source": "maniskill",
                "source_file": str(h5_path), "source_episode_id": epi, "reset_kwargs": e.get("reset_kwargs"),
                "camera_names": list(cfg.env.camera_names), "image_size": int(cfg.env.image_size),
                "bounds": [list(b) for b in cfg.env.bounds], "max_keyframes": int(cfg.env.max_keyframes),
                "action_seq_len": int(cfg.demos.action_seq_len), "env_config": cfg.env.to_dict(),
                "keyframe_rule": {"velocity_threshold": cfg.demos.velocity_threshold, "stopped_buffer": cfg.demos.stopped_buffer},
                "keyframe_frames": [int(k) for k in kfs], "target_pose": "measured",
            }
            store.write_episode(eid, meta, steps, kf)
            report.imported.append(eid)
    finally:
        f.close()
        if env is not None:
            env.close()
    report.seconds = time.perf_counter() - t_start
    return report
