"""Where rollouts leave the expert: the policy played with the task's scripted expert shadowing it.

The offline diagnostic scores keyframes of stored demos; a rollout also meets the states its own earlier
keyframes made. Here the policy acts, and at every keyframe the task's expert is asked, from the *same*
simulator state, which keyframe it would command (``expert_keyframes()`` is a generator that reads the
scene when advanced, so after a keyframe the policy executed it answers from where the objects are now —
the labels DAgger would collect). Per episode and keyframe: the translation distance between the two
commands (cm), their rotation angle (degrees, geodesic) and whether the gripper-open and collision flags
agree. The first keyframe where the policy is *off* — farther than ``trans_tol`` or ``rot_tol`` from the
expert, or another gripper command — is where the episode left the expert's path; after it the
expert's answers are no longer the demos' (the expert of many tasks commits to a grasp pose at its
first keyframe), so only the first one is counted.

:func:`shadow_rollouts` plays the episodes (the evaluation protocol's episode schedule and
:func:`~dnact_rl.evaluation.rollout.run_episodes`: the same seeds, variations and keyframe budget as
``dnact evaluate``); :func:`summarise_shadow` counts, per task, the successes, the episodes that stayed on
the expert's path to its last keyframe, and the first keyframe off with its kind; :func:`format_shadow`,
:func:`write_shadow_csv` and :func:`plot_shadow` present them.
"""
from __future__ import annotations

import csv
import io
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dnact_rl import keys
from dnact_rl.diagnose.data import DiagnoseError
from dnact_rl.diagnose.metrics import SELECTION_RADIUS
from dnact_rl.evaluation.results import EpisodeSpec

#: a keyframe is *off* when its rotation is farther than this from the expert's (degrees; bins are 5° wide,
#: so one bin on each of two axes is ~7°)
ROTATION_TOLERANCE_DEG = 10.0
#: the kinds of being off, in the order a keyframe is classified by (the first that applies)
OFF_KINDS = ("open", "trans", "rot", "collision")


@dataclass
class KeyframeShadow:
    """One keyframe of a shadowed episode: the policy's and the expert's 9-d actions (the expert's None once it
    has no keyframe left), and their distances."""

    index: int
    policy: np.ndarray
    expert: np.ndarray | None
    trans_cm: float = float("nan")
    rot_deg: float = float("nan")
    open_agrees: bool = True
    collision_agrees: bool = True

    def __post_init__(self) -> None:
        if self.expert is None:
            return
        self.trans_cm = float(np.linalg.norm(self.policy[:3] - self.expert[:3]) * 100.0)
        self.rot_deg = quaternion_angle_deg(self.policy[3:7], self.expert[3:7])
        self.open_agrees = bool((self.policy[7] > 0.5) == (self.expert[7] > 0.5))
        self.collision_agrees = bool((self.policy[8] > 0.5) == (self.expert[8] > 0.5))

    def off(self, trans_tol_cm: float, rot_tol_deg: float) -> str | None:
        """The first kind of :data:`OFF_KINDS` by which this keyframe is off the expert's, or None."""
        if self.expert is None:
            return None
        checks = {"open": not self.open_agrees, "trans": self.trans_cm > trans_tol_cm,
                  "rot": self.rot_deg > rot_tol_deg, "collision": not self.collision_agrees}
        return next((k for k in OFF_KINDS if checks[k]), None)


@dataclass
class ShadowEpisode:
    """A shadowed episode: its outcome (``success``, ``planner_failures``, ``truncated``) and keyframes."""

    task: str
    variation: int
    env_seed: int
    success: bool
    planner_failures: int
    truncated: bool
    keyframes: list[KeyframeShadow] = field(default_factory=list)

    def first_off(self, trans_tol_cm: float, rot_tol_deg: float) -> tuple[int, str] | None:
        """``(keyframe index, kind)`` of the first keyframe off the expert's, or None (on its path throughout)."""
        for kf in self.keyframes:
            kind = kf.off(trans_tol_cm, rot_tol_deg)
            if kind is not None:
                return kf.index, kind
        return None


def quaternion_angle_deg(q1: np.ndarray, q2: np.ndarray) -> float:
    """Geodesic angle between two quaternions (wxyz, either sign), degrees: :func:`dnact_rl.geometry.rotation_angle`,
    with a zero quaternion (no rotation at all) named instead of a NaN."""
    from dnact_rl.geometry import rotation_angle

    if not (np.linalg.norm(q1) > 0 and np.linalg.norm(q2) > 0):
        raise DiagnoseError(f"zero quaternion in a keyframe action: {q1} / {q2}")
    return float(np.degrees(rotation_angle(q1, q2)))


class ExpertShadow(TensorDictModuleBase):
    """Acts with ``policy`` and records, at every keyframe, what the bound env's scripted expert would command.

    Forward: the observation TensorDict → the policy's ``ACTION``; the expert's keyframe for the same state is
    stored in :attr:`records` ``{(episode, keyframe index): (policy action (9,), expert action (9,) or None)}``
    (``EVAL_EPISODE`` and ``KEYFRAME_INDEX`` from the observation; a repeated call at the same keyframe — the
    collector's probe — overwrites the policy's action and does not advance the expert).
    """

    def __init__(self, policy: TensorDictModuleBase) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(dict.fromkeys([*getattr(policy, "in_keys", []), keys.EVAL_EPISODE, keys.KEYFRAME_INDEX]))
        self.out_keys = list(getattr(policy, "out_keys", [keys.ACTION]))
        self.records: dict[tuple[int, int], tuple[np.ndarray, np.ndarray | None]] = {}
        self._env: Any = None
        self._expert: Any = None
        self._episode: int | None = None

    def bind_env(self, env: Any) -> None:
        """Shadow the expert of ``env`` (its task env is looked up at each episode's first call, after reset)."""
        self._env, self._expert, self._episode = env, None, None
        if hasattr(self.policy, "bind_env"):  # a policy that reads the env itself (the oracle)
            self.policy.bind_env(env)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from dnact_rl.evaluation.policies import _find_task_env

        if self._env is None:
            raise DiagnoseError("ExpertShadow is not bound to an env; call bind_env(env) first")
        for key in (keys.EVAL_EPISODE, keys.KEYFRAME_INDEX):
            if key not in tensordict.keys():
                raise DiagnoseError(f"ExpertShadow needs {key!r} in the observation (the evaluation env stamps it)")
        episode = int(tensordict.get(keys.EVAL_EPISODE).reshape(-1)[0])
        index = int(tensordict.get(keys.KEYFRAME_INDEX).reshape(-1)[0])
        out = self.policy(tensordict)
        action = out.get(keys.ACTION).detach().reshape(-1, 9)[0].float().cpu().numpy().copy()
        key = (episode, index)
        if key in self.records:
            self.records[key] = (action, self.records[key][1])
            return out
        if index == 0 or episode != self._episode or self._expert is None:
            self._expert = iter(_find_task_env(self._env).expert_keyframes())
            self._episode = episode
        try:
            expert = np.asarray(next(self._expert), dtype=np.float32).reshape(9)
        except StopIteration:
            expert = None
        self.records[key] = (action, expert)
        return out


#: ``shadow_rollouts`` split that replays the training demos' own scenes (their env seeds and variations)
TRAIN_SCENES = "train"


def demo_scene_schedule(store_root: str | Path, tasks: Sequence[str], episodes: int) -> list[EpisodeSpec]:
    """The first ``episodes`` stored demos of each task in ``store_root`` as episodes to play: each demo's env seed
    and variation (``meta``), so a rollout starts from the scene the demo started from. The ``seed`` field is -1
    (no evaluation seed)."""
    from storage.demo_store import DemoStore

    if episodes < 1:
        raise DiagnoseError(f"episodes per task must be >= 1, got {episodes}")
    store = DemoStore(store_root)
    out: list[EpisodeSpec] = []
    for task in tasks:
        ids = store.episode_ids(task)[:episodes]
        if not ids:
            raise DiagnoseError(f"the demo store {store_root} has no demos of {task}")
        for i, eid in enumerate(ids):
            meta = store.read_header(eid)["meta"]
            out.append(EpisodeSpec(task=task, variation=int(meta["variation"]), seed=-1, episode=i, env_seed=int(meta["seed"])))
    return out


def shadow_rollouts(actor: TensorDictModuleBase, cfg: Any, tasks: Sequence[str], split: str = "validation",
                    episodes: int | None = None, seeds: Sequence[int] | None = None, env_factory: Any = None,
                    num_variations: Mapping[str, int] | None = None, progress: bool = False,
                    demos: str | Path | None = None) -> list[ShadowEpisode]:
    """Play the protocol's episodes of ``tasks`` (``split``, ``episodes`` per task and seed) with ``actor``,
    the expert shadowing it (:class:`ExpertShadow`): one :class:`ShadowEpisode` per episode, in play order.
    ``split=TRAIN_SCENES`` plays the scenes of the first ``episodes`` training demos of each task in the store
    ``demos`` instead (:func:`demo_scene_schedule`: does the closed loop reproduce what the policy was trained on?).
    ``env_factory`` / ``num_variations`` as in :func:`~dnact_rl.evaluation.rollout.evaluate_policy` (default: the suite's)."""
    from dnact_rl.evaluation.protocol import episode_schedule, keyframe_budget
    from dnact_rl.evaluation.rollout import make_env_factory, run_episodes

    if not tasks:
        raise DiagnoseError("shadow_rollouts needs at least one task")
    if split == TRAIN_SCENES:
        if demos is None:
            raise DiagnoseError(f"split {TRAIN_SCENES!r} replays the training demos' scenes: give their demo store")
        schedule = demo_scene_schedule(demos, list(tasks), int(episodes or cfg.eval.validation_episodes))
    else:
        schedule = episode_schedule(cfg, list(tasks), split, seeds, episodes, num_variations)
    factory = env_factory if env_factory is not None else make_env_factory(cfg)
    if hasattr(actor, "eval"):
        actor.eval()
    out: list[ShadowEpisode] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(schedule), desc=f"shadowed rollouts ({split})", unit="episode")
    try:
        for task in dict.fromkeys(s.task for s in schedule):
            specs = [s for s in schedule if s.task == task]
            shadow = ExpertShadow(actor)
            env = factory(task)
            for i, (outcome, _) in enumerate(run_episodes(shadow, env, specs, keyframe_budget(cfg, task))):
                kfs = [KeyframeShadow(k, *shadow.records[(i, k)]) for k in sorted(k for e, k in shadow.records if e == i)]
                out.append(ShadowEpisode(task, outcome.variation, outcome.env_seed, outcome.success,
                                         outcome.planner_failures, outcome.truncated, kfs[:outcome.keyframes]))
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return out


def summarise_shadow(episodes: Sequence[ShadowEpisode], trans_tol_cm: float = SELECTION_RADIUS * 100.0,
                     rot_tol_deg: float = ROTATION_TOLERANCE_DEG) -> list[dict[str, Any]]:
    """One row per task (in first-played order) and an ``all`` row: ``episodes``, ``successes``, ``on_path`` (never
    off the expert's keyframes) and ``on_path_successes``, ``first_off`` ``{keyframe: {kind: count}}`` (the first
    keyframe off, :meth:`ShadowEpisode.first_off`), ``off_successes`` (episodes that left the path and still
    succeeded), and per keyframe reached on the path ``trans_cm`` / ``rot_deg`` medians (``{keyframe: value}``)."""
    if trans_tol_cm <= 0 or rot_tol_deg <= 0:
        raise DiagnoseError(f"tolerances must be > 0, got {trans_tol_cm} cm and {rot_tol_deg} degrees")
    groups: dict[str, list[ShadowEpisode]] = {}
    for ep in episodes:
        groups.setdefault(ep.task, []).append(ep)
    rows = [_summary_row(task, eps, trans_tol_cm, rot_tol_deg) for task, eps in groups.items()]
    if len(groups) > 1:
        rows.append(_summary_row("all", list(episodes), trans_tol_cm, rot_tol_deg))
    return rows


def _summary_row(task: str, eps: Sequence[ShadowEpisode], trans_tol: float, rot_tol: float) -> dict[str, Any]:
    first_off: dict[int, Counter] = {}
    on_path = on_path_ok = off_ok = 0
    trans: dict[int, list[float]] = {}
    rot: dict[int, list[float]] = {}
    for ep in eps:
        off = ep.first_off(trans_tol, rot_tol)
        for kf in ep.keyframes:
            if kf.expert is None or (off is not None and kf.index > off[0]):
                break
            trans.setdefault(kf.index, []).append(kf.trans_cm)
            rot.setdefault(kf.index, []).append(kf.rot_deg)
        if off is None:
            on_path += 1
            on_path_ok += ep.success
        else:
            first_off.setdefault(off[0], Counter())[off[1]] += 1
            off_ok += ep.success
    return {"task": task, "episodes": len(eps), "successes": sum(e.success for e in eps),
            "planner_failures": sum(e.planner_failures > 0 for e in eps), "on_path": on_path,
            "on_path_successes": on_path_ok, "off_successes": off_ok,
            "first_off": {k: dict(first_off[k]) for k in sorted(first_off)},
            "trans_cm": {k: float(np.median(v)) for k, v in sorted(trans.items())},
            "rot_deg": {k: float(np.median(v)) for k, v in sorted(rot.items())}}


def _short(task: str) -> str:
    return task.removeprefix("DNAct-").removesuffix("-v0")


def _first_off_text(first_off: Mapping[int, Mapping[str, int]]) -> str:
    parts = []
    for k, kinds in first_off.items():
        n = sum(kinds.values())
        detail = ", ".join(f"{kind} {c}" for kind, c in sorted(kinds.items(), key=lambda kv: -kv[1]))
        parts.append(f"k{k}: {n} ({detail})")
    return "; ".join(parts) or "—"


def format_shadow(rows: Sequence[Mapping[str, Any]]) -> str:
    """The summary rows as a markdown table: task | success | on the expert's path (its successes) | first
    keyframe off (count by kind) | left the path and succeeded | on-path median translation error per keyframe."""
    lines = ["| task | success | on the expert's path (succeeded) | first keyframe off: episodes (by kind) "
             "| off the path, succeeded | on the path: median error per keyframe (cm / °) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        errs = " · ".join(f"k{k} {r['trans_cm'][k]:.1f} / {r['rot_deg'][k]:.0f}" for k in r["trans_cm"])
        lines.append(f"| {_short(r['task'])} | {r['successes']}/{r['episodes']} | {r['on_path']} ({r['on_path_successes']}) "
                     f"| {_first_off_text(r['first_off'])} | {r['off_successes']} | {errs or '—'} |")
    return "\n".join(lines)


def write_shadow_csv(episodes: Sequence[ShadowEpisode], path: str | Path) -> Path:
    """Every shadowed keyframe as a CSV row (task, variation, env seed, outcome, keyframe, both actions, distances)."""
    from storage.atomic import atomic_write_text

    cols = ["task", "variation", "env_seed", "success", "planner_failures", "truncated", "keyframe", "trans_cm", "rot_deg",
            "open_agrees", "collision_agrees", *(f"policy_{i}" for i in range(9)), *(f"expert_{i}" for i in range(9))]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for ep in episodes:
        for kf in ep.keyframes:
            expert = kf.expert if kf.expert is not None else np.full(9, np.nan)
            w.writerow([ep.task, ep.variation, ep.env_seed, int(ep.success), ep.planner_failures, int(ep.truncated), kf.index,
                        f"{kf.trans_cm:.3f}", f"{kf.rot_deg:.2f}", int(kf.open_agrees), int(kf.collision_agrees),
                        *(f"{x:.5f}" for x in kf.policy), *(f"{x:.5f}" for x in expert)])
    path = Path(path)
    atomic_write_text(path, buf.getvalue())
    return path


def plot_shadow(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Per task, a stacked bar of its episodes: on the expert's path (succeeded / failed) and the first keyframe off."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r["task"] != "all"]
    if not rows:
        raise DiagnoseError("no task rows to plot")
    max_k = max([k for r in rows for k in r["first_off"]] + [0])
    cmap = plt.get_cmap("viridis", max_k + 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(rows) + 2.0), 4.0))
    x = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for label, values, colour in (("on path, success", [r["on_path_successes"] for r in rows], "#2ca02c"),
                                  ("on path, failed", [r["on_path"] - r["on_path_successes"] for r in rows], "#98df8a")):
        ax.bar(x, values, bottom=bottom, color=colour, label=label)
        bottom += np.asarray(values, dtype=float)
    for k in range(max_k + 1):
        values = np.asarray([sum(r["first_off"].get(k, {}).values()) for r in rows], dtype=float)
        if values.any():
            ax.bar(x, values, bottom=bottom, color=cmap(k), label=f"first off at k{k}", edgecolor="white", linewidth=0.5)
            bottom += values
    ax.set_xticks(x, [_short(r["task"]) for r in rows], rotation=30, ha="right")
    ax.set_ylabel("episodes")
    ax.set_title(title or "where the rollouts leave the expert's keyframes")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = ["ExpertShadow", "KeyframeShadow", "OFF_KINDS", "ROTATION_TOLERANCE_DEG", "ShadowEpisode", "format_shadow",
           "plot_shadow", "quaternion_angle_deg", "shadow_rollouts", "summarise_shadow", "write_shadow_csv"]
