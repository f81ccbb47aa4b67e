"""Expert demonstrations: scripted keyframes executed by the planner, kept when successful.

For every task, attempt ``i = 0, 1, …`` uses env seed ``cfg.demos.seed_offset + i`` and
variation ``i % num_variations`` (so demos are spread evenly over the variations) and runs

1. **physics only** (``KeyframeSimulator(render=False)``): reset, then pull the task's
   ``expert_keyframes()`` generator one action at a time (each computed from the current
   state) and execute it with ``execute_keyframe(record=True)``, at most
   ``max(cfg.env.max_keyframes, 2 * SPEC.expected_keyframes)`` actions (a small evaluation
   budget such as the smoke preset's must not starve the expert). Every control step is recorded: joint positions and
   velocities, commanded gripper state, TCP pose, the ``pd_joint_pos`` command sent, the flat
   sim state and the executed 9-d keyframe action. Frame 0 is the state after reset.
2. keep the episode only if ``success()``; otherwise record a failed-attempt marker (so a
   resumed collection does not retry it) and move on, giving up on a task after
   ``demos_per_task * max_attempts_factor`` failed attempts;
3. **keyframes** by :func:`dnact_rl.data.keyframes.extract_keyframes` on the arm joint
   velocities (7) and gripper states; the training samples are the observations at frame 0
   and at every keyframe but the last, each with the next keyframe as target;
4. **render only the kept frames**: restore each sample frame's recorded sim state with
   ``set_state`` and ``observe(render=True)`` (RGB, depth, intrinsics, extrinsics);
5. **candidate targets** for the offline diagnostic (``dnact diagnose``): in each sample frame's
   restored state, the translation of the keyframe the task's expert would command for *every*
   variation (:func:`expert_candidates`; stored as ``extra.candidate_trans``);
6. write the episode atomically to the :class:`storage.demo_store.DemoStore`.

A target action is ``(pose (wxyz, w ≥ 0), commanded gripper state at the keyframe,
ignore_collisions of the executed keyframe action that brought the arm there)``; the pose is
the one that action commanded (``cfg.demos.target_pose = "commanded"``, default) or the TCP
pose measured at the keyframe (``"measured"``, PerAct's rule) — see :func:`keyframe_targets`.
``PROPRIO`` of sample ``j`` is built from the recorded step with keyframe index ``j``
(``envs.observation.proprio_vector``), as the TorchRL env builds it after ``j`` keyframe actions.

Resuming: an attempt whose episode (or failed marker) already exists is skipped, so re-running
the same command continues where an interrupted run stopped, never duplicating an episode;
each episode file is written atomically, so an interruption leaves no partial episode.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dnact_rl import keys
from dnact_rl.data.keyframes import arrival_frames, extract_keyframes

log = logging.getLogger(__name__)

__all__ = ["CANDIDATES_EXTRA", "CollectReport", "ExpertRun", "TaskCollectStats", "build_episode", "collect_demos",
           "expert_candidates", "keyframe_targets", "run_expert_episode"]

ARM_JOINTS = 7
_STEP_FIELDS = ("qpos", "qvel", "gripper_open", "tcp_pose", "action", "state")
#: ``extra.<name>`` of an episode holding :func:`expert_candidates` ``(K, V, 3)`` float32.
CANDIDATES_EXTRA = "candidate_trans"


@dataclass
class ExpertRun:
    """One physics-only expert episode (``steps``: arrays with a leading step dim ``S``)."""

    success: bool
    error: str | None
    steps: dict[str, np.ndarray]
    expert_actions: np.ndarray  # (E, 9) the executed keyframe actions
    seconds: float = 0.0


@dataclass
class TaskCollectStats:
    """Per task: ``collected`` new episodes, ``existing`` ones found, ``failed`` new failed
    attempts, ``failed_before`` skipped known failures, wall seconds, new keyframe samples."""

    env_id: str
    collected: int = 0
    existing: int = 0
    failed: int = 0
    failed_before: int = 0
    seconds: float = 0.0
    physics_seconds: float = 0.0
    render_seconds: float = 0.0
    keyframe_samples: int = 0
    errors: dict[str, int] = field(default_factory=dict)

    @property
    def attempts(self) -> int:
        return self.collected + self.failed

    @property
    def success_rate(self) -> float:
        return self.collected / self.attempts if self.attempts else float("nan")

    @property
    def demos_per_minute(self) -> float:
        return 60.0 * self.collected / self.seconds if self.seconds > 0 else float("nan")


@dataclass
class CollectReport:
    out_dir: Path
    tasks: dict[str, TaskCollectStats]

    def to_dict(self) -> dict[str, Any]:
        return {"out_dir": str(self.out_dir), "tasks": {k: {**asdict(v), "success_rate": v.success_rate,
                                                            "demos_per_minute": v.demos_per_minute} for k, v in self.tasks.items()}}


# ----------------------------------------------------------------------------- physics
def _robot_record(sim: Any, gripper_open: float, keyframe_action: np.ndarray) -> dict[str, np.ndarray]:
    s = sim.robot_state()
    grip = 1.0 if gripper_open > 0.5 else -1.0
    hold = np.concatenate([s["qpos"][:ARM_JOINTS], [grip]]).astype(np.float32)
    return {"qpos": s["qpos"], "qvel": s["qvel"], "tcp_pose": s["tcp_pose"], "gripper_open": np.float32(gripper_open),
            "action": hold, "state": sim.get_state(), "keyframe_action": np.asarray(keyframe_action, np.float32)}


def run_expert_episode(sim: Any, seed: int, variation: int, max_keyframes: int) -> ExpertRun:
    """Reset ``sim`` to ``(seed, variation)`` and execute the task's scripted expert, recording every step."""
    t0 = time.perf_counter()
    sim.reset(seed=seed, variation=variation)
    first = _robot_record(sim, sim.gripper_open, np.full(9, np.nan, np.float32))
    records = [first]
    executed: list[np.ndarray] = []
    error = None
    try:
        expert = sim.unwrapped.expert_keyframes()
        for _ in range(int(max_keyframes)):
            try:
                a = np.asarray(next(expert), dtype=np.float32).reshape(-1)
            except StopIteration:
                break
            res = sim.execute_keyframe(a, record=True)
            executed.append(a)
            for st in res.steps:
                records.append({**{k: np.asarray(st[k]) for k in _STEP_FIELDS}, "keyframe_action": a})
            if res.planner_failed:
                error = f"planner failed on expert keyframe {len(executed)}: {res.error}"
                break
        else:
            if not sim.success():
                error = f"not solved within env.max_keyframes={max_keyframes} keyframe actions"
    except Exception as e:  # noqa: BLE001 - a task's expert failing is a failed attempt, not a crash
        error = f"expert raised {type(e).__name__}: {e}"
    success = error is None and sim.success()
    if error is None and not success:
        error = "expert finished but the task is not solved"
    if executed:
        first["keyframe_action"] = executed[0]
    steps = {k: np.stack([np.asarray(r[k], dtype=np.float32) for r in records]) for k in (*_STEP_FIELDS, "keyframe_action")}
    acts = np.stack(executed) if executed else np.zeros((0, 9), np.float32)
    return ExpertRun(success, error, steps, acts, time.perf_counter() - t0)


# ----------------------------------------------------------------------------- keyframes
def keyframe_targets(steps: dict[str, np.ndarray], velocity_threshold: float = 0.1, stopped_buffer: int = 4,
                     target_pose: str = "measured") -> tuple[list[int], list[int], np.ndarray]:
    """``(sample_frames, target_frames, targets (K, 9))`` of a recorded episode.

    Samples are frame 0 and every keyframe but the last; sample ``j``'s target is keyframe
    ``j``: a pose, the commanded gripper state there and the ignore_collisions flag of the
    keyframe action that brought the arm there (read at the keyframe's arrival frame: the
    stillest frame of a stop may already be a step of the next action). The pose is the TCP
    pose at the keyframe (``target_pose="measured"``, PerAct's rule) or the pose that action
    commanded (``"commanded"``: where contact held the hand back, e.g. on a door handle, the
    measured pose is millimetres off and replaying it can fail). Quaternions are stored with
    ``w ≥ 0``.
    """
    from dnact_rl.geometry import canonical_quaternion

    if target_pose not in ("measured", "commanded"):
        raise ValueError(f"target_pose must be 'measured' or 'commanded', got {target_pose!r}")
    arm_qvel = steps["qvel"][:, :ARM_JOINTS]
    kfs = extract_keyframes(arm_qvel, steps["gripper_open"], velocity_threshold, stopped_buffer)
    arrived = arrival_frames(arm_qvel, kfs, velocity_threshold, stopped_buffer)
    samples = [0] + kfs[:-1]
    if target_pose == "commanded":
        pose = steps["keyframe_action"][arrived, :7].astype(np.float32)
        if not np.isfinite(pose).all() or (np.linalg.norm(pose[:, 3:7], axis=1) < 0.5).any():
            raise ValueError("target_pose='commanded' needs the executed keyframe action of every step (steps.keyframe_action)")
    else:
        pose = steps["tcp_pose"][kfs].astype(np.float32)
    quat = canonical_quaternion(pose[:, 3:7].astype(np.float64)).astype(np.float32)
    grip = (steps["gripper_open"][kfs] > 0.5).astype(np.float32)
    ignore = (steps["keyframe_action"][arrived, 8] > 0.5).astype(np.float32)
    targets = np.concatenate([pose[:, :3], quat, grip[:, None], ignore[:, None]], axis=1)
    return samples, kfs, targets


def _render_rows(sim: Any, run: ExpertRun, cfg: Any, frames: Sequence[int], index: Sequence[int]) -> dict[str, np.ndarray]:
    """Observation rows (``write_episode``'s stored keys but ``action``) of the recorded ``frames``;
    ``index[i]`` is the keyframe sample row ``i`` belongs to (its proprio keyframe index)."""
    from envs.observation import proprio_vector

    obs_rows: dict[str, list[np.ndarray]] = {k: [] for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS)}
    proprio = []
    for f, j in zip(frames, index):
        sim.set_state(run.steps["state"][f])
        obs = sim.observe(render=True)
        for k in obs_rows:
            obs_rows[k].append(np.asarray(obs[k]))
        proprio.append(proprio_vector(run.steps["tcp_pose"][f], float(run.steps["gripper_open"][f]), run.steps["qpos"][f], int(j),
                                      int(cfg.env.max_keyframes)))
    rows = {k: np.stack(v) for k, v in obs_rows.items()}
    rows[keys.RGB] = rows[keys.RGB].astype(np.uint8)
    rows[keys.DEPTH] = rows[keys.DEPTH].astype(np.float32)
    rows[keys.PROPRIO] = np.stack(proprio).astype(np.float32)
    rows[keys.KEYFRAME_INDEX] = np.asarray(index, dtype=np.int64)
    rows["frame"] = np.asarray(frames, dtype=np.int64)
    return rows


def build_episode(sim: Any, run: ExpertRun, cfg: Any, meta: dict[str, Any]) -> tuple[dict[str, Any], float]:
    """Render the sample frames of ``run`` and assemble ``write_episode``'s keyframes dict.

    Returns ``(keyframes, render_seconds)``; ``sim`` is left at the last rendered state.
    """
    samples, kfs, targets = keyframe_targets(run.steps, cfg.demos.velocity_threshold, cfg.demos.stopped_buffer, cfg.demos.target_pose)
    t0 = time.perf_counter()
    keyframes = _render_rows(sim, run, cfg, samples, range(len(samples)))
    keyframes[keys.ACTION] = targets
    render_s = time.perf_counter() - t0
    meta["keyframe_frames"] = [int(k) for k in kfs]
    return keyframes, render_s


# ----------------------------------------------------------------------------- candidate targets
def expert_candidates(sim: Any, states: np.ndarray, num_variations: int) -> np.ndarray:
    """Where the expert would go next for every variation of the task, in the same scene.

    For sample ``j`` (``states[j]``, the flat sim state of its observation frame) and variation
    ``v``: restore the state, let the task's scripted expert act as if the instruction named
    variation ``v`` (the scene's geometry does not depend on the variation; only which object
    the expert targets does) and take the translation of its ``j``-th keyframe action — each
    action of ``expert_keyframes()`` is computed from the current state, so keyframes before
    ``j`` need not be executed. The env's own variation is restored afterwards.

    Args:
        sim: a :class:`envs.simulator.KeyframeSimulator` reset to the episode's ``(seed, variation)``.
        states: ``(K, D)`` flat sim states of the K keyframe samples' observation frames.
        num_variations: V, the task's number of variations.

    Returns:
        ``(K, V, 3)`` float32 translations; NaN where the expert has no ``j``-th keyframe or raises.
    """
    env = sim.unwrapped
    states = np.asarray(states)
    if states.ndim != 2:
        raise ValueError(f"expected states of shape (K, D), got {states.shape}")
    own = env.variation
    out = np.full((states.shape[0], int(num_variations), 3), np.nan, np.float32)
    try:
        for j, state in enumerate(states):
            for v in range(int(num_variations)):
                sim.set_state(state)
                env._variation = v  # noqa: SLF001 - the instruction's variation, nothing else changes (see docstring)
                try:
                    expert = env.expert_keyframes()
                    for _ in range(j + 1):
                        a = np.asarray(next(expert), dtype=np.float32).reshape(-1)
                except Exception as e:  # noqa: BLE001 - an expert that cannot act here has no candidate
                    log.debug("%s: no candidate for sample %d, variation %d: %s", type(env).__name__, j, v, e)
                    continue
                out[j, v] = a[:3]
    finally:
        env._variation = own  # noqa: SLF001
    return out


# ----------------------------------------------------------------------------- collection
def collect_demos(cfg: Any, out_dir: str | Path, tasks: Sequence[str] | None = None, progress: bool = True,
                  retry_failed: bool = False, seed_offset: int | None = None, demos_per_task: int | None = None) -> CollectReport:
    """Collect ``cfg.demos.demos_per_task`` successful expert demos of every task into ``out_dir``.

    ``tasks`` defaults to ``cfg.demos.tasks`` or, when that is empty, ``envs.list_tasks()``.
    ``seed_offset`` / ``demos_per_task`` override ``cfg.demos``'s (the held-out demos use
    ``demos.holdout_seed_offset`` / ``demos.holdout_per_task``).
    Resumes: existing episodes and known failed attempts are skipped (see the module docstring);
    ``retry_failed=True`` attempts the known failures again (e.g. after fixing a task's expert).
    """
    import envs
    from envs.simulator import KeyframeSimulator
    from storage.atomic import atomic_write_text
    from storage.demo_store import DemoStore, expert_episode_id

    suite = envs.list_tasks()
    task_list = list(tasks) if tasks else (list(cfg.demos.tasks) or suite)
    envs.check_tasks(task_list)
    store = DemoStore(out_dir)
    N = int(cfg.demos.demos_per_task if demos_per_task is None else demos_per_task)
    first_seed = int(cfg.demos.seed_offset if seed_offset is None else seed_offset)
    if N < 1 or first_seed < 0:
        raise ValueError(f"collect_demos needs demos_per_task >= 1 and seed_offset >= 0, got {N} and {first_seed}")
    max_failed = N * int(cfg.demos.max_attempts_factor)
    report = CollectReport(Path(out_dir), {})
    for env_id in task_list:
        spec = envs.task_spec(env_id)
        base = spec.generalization_of or env_id
        task_id = suite.index(base) if base in suite else -1
        stats = TaskCollectStats(env_id)
        report.tasks[env_id] = stats
        expert_budget = max(int(cfg.env.max_keyframes), 2 * int(spec.expected_keyframes))
        t_task = time.perf_counter()
        sim = None
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=N, desc=spec.name, unit="demo")
        try:
            i = 0
            while stats.collected + stats.existing < N and stats.failed + stats.failed_before < max_failed:
                seed = first_seed + i
                variation = i % spec.num_variations
                i += 1
                eid = expert_episode_id(env_id, seed)
                if eid in store:
                    stats.existing += 1
                    if bar is not None:
                        bar.update(1)
                    continue
                if store.is_failed(eid) and not retry_failed:
                    stats.failed_before += 1
                    continue
                if sim is None:
                    sim = KeyframeSimulator(env_id, cfg.env, render=False)
                run = run_expert_episode(sim, seed, variation, expert_budget)
                stats.physics_seconds += run.seconds
                if not run.success:
                    stats.failed += 1
                    reason = (run.error or "unknown").split(":")[0]
                    stats.errors[reason] = stats.errors.get(reason, 0) + 1
                    store.mark_failed(eid, {"env_id": env_id, "seed": seed, "variation": variation, "error": run.error})
                    log.info("%s seed %d variation %d failed: %s", env_id, seed, variation, run.error)
                else:
                    meta = {
                        "env_id": env_id, "task": spec.name, "task_id": task_id, "env_kwargs": dict(sim.env_kwargs),
                        "env_config": cfg.env.to_dict(), "seed": seed, "variation": variation, "instruction": sim.instruction,
                        "control_mode": sim.env_kwargs.get("control_mode", "pd_joint_pos"), "source": "expert",
                        "camera_names": list(cfg.env.camera_names), "image_size": int(cfg.env.image_size),
                        "bounds": [list(b) for b in cfg.env.bounds], "max_keyframes": int(cfg.env.max_keyframes),
                        "action_seq_len": int(cfg.demos.action_seq_len),
                        "keyframe_rule": {"velocity_threshold": cfg.demos.velocity_threshold, "stopped_buffer": cfg.demos.stopped_buffer},
                        "target_pose": cfg.demos.target_pose,
                        "num_expert_keyframes": int(len(run.expert_actions)),
                    }
                    keyframes, render_s = build_episode(sim, run, cfg, meta)
                    stats.render_seconds += render_s
                    candidates = expert_candidates(sim, run.steps["state"][keyframes["frame"]], spec.num_variations)
                    store.write_episode(eid, meta, run.steps, keyframes,
                                        extra={"expert_actions": run.expert_actions, CANDIDATES_EXTRA: candidates})
                    stats.collected += 1
                    stats.keyframe_samples += int(keyframes[keys.ACTION].shape[0])
                    if bar is not None:
                        bar.update(1)
                if bar is not None:
                    bar.set_postfix(success=f"{stats.success_rate:.0%}", failed=stats.failed + stats.failed_before, refresh=False)
            if stats.collected + stats.existing < N:
                log.warning("%s: only %d of %d demos after %d failed attempts (limit demos_per_task * max_attempts_factor = %d)",
                            env_id, stats.collected + stats.existing, N, stats.failed + stats.failed_before, max_failed)
        finally:
            stats.seconds = time.perf_counter() - t_task
            if bar is not None:
                bar.close()
            if sim is not None:
                sim.close()
    atomic_write_text(Path(out_dir) / "collect_report.json", json.dumps(report.to_dict(), indent=1) + "\n")
    return report
