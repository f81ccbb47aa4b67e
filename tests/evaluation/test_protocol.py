"""The protocol's decisions: seeds and their separation, the episode schedule, the generalization
set, which policy plays which seed."""
from __future__ import annotations

import numpy as np
import pytest

from dnact_rl.config import make_config
from dnact_rl.evaluation.protocol import assign_seeds, episode_schedule, generalization_tasks, seed_config, train_seeds
from dnact_rl.evaluation.results import EvaluationError


def test_evaluation_seeds_avoid_demo_seeds_and_validation_seeds():
    cfg = make_config("paper")
    test = episode_schedule(cfg, ["A"], "test", num_variations={"A": 4})
    val = episode_schedule(cfg, ["A"], "validation", num_variations={"A": 4})
    n = cfg.demos.demos_per_task
    demo_seeds = set(range(cfg.demos.seed_offset, cfg.demos.seed_offset + n + n * cfg.demos.max_attempts_factor))
    test_seeds = {e.env_seed for e in test}
    val_seeds = {e.env_seed for e in val}
    assert len(test) == 25 * 3 and len(test_seeds) == 75 and min(test_seeds) >= 10_000
    assert not test_seeds & demo_seeds and not val_seeds & demo_seeds and not test_seeds & val_seeds
    counts = np.bincount([e.variation for e in test if e.seed == 0], minlength=4)
    assert counts.max() - counts.min() <= 1  # every variation equally often


def test_overlapping_demo_seeds_are_rejected():
    cfg = make_config("smoke", **{"demos.seed_offset": 9_999, "demos.holdout_per_task": 0})
    with pytest.raises(EvaluationError, match="overlap"):
        episode_schedule(cfg, ["A"], num_variations={"A": 1})
    with pytest.raises(EvaluationError, match="overlap the validation"):
        episode_schedule(make_config("smoke", **{"demos.seed_offset": 50_500, "demos.holdout_per_task": 0}), ["A"],
                         num_variations={"A": 1})
    with pytest.raises(EvaluationError, match="split"):
        episode_schedule(make_config("smoke"), ["A"], split="train", num_variations={"A": 1})


def test_generalization_tasks_are_the_variants_of_the_trained_tasks():
    import envs

    variants = generalization_tasks(["DNAct-SlideBlock-v0"])
    assert variants and all(envs.task_spec(v).generalization_of == "DNAct-SlideBlock-v0" for v in variants)
    assert generalization_tasks(["DNAct-TurnTap-v0"]) == [v for v in generalization_tasks()
                                                          if envs.task_spec(v).generalization_of == "DNAct-TurnTap-v0"]


def test_train_seeds_follow_the_protocol():
    paper, tiny = make_config("paper"), make_config("tiny")
    assert train_seeds(paper) == list(paper.eval.seeds)  # one policy per evaluation seed
    assert train_seeds(tiny) == [tiny.train.seed]
    assert all(seed_config(paper, s).train.seed == s for s in train_seeds(paper))


def test_every_evaluation_seed_is_played_by_exactly_one_policy():
    paper, tiny = make_config("paper"), make_config("tiny")
    per_seed = assign_seeds(paper, {s: f"run{s}" for s in train_seeds(paper)})
    assert per_seed == {f"run{s}": [s] for s in paper.eval.seeds}
    assert assign_seeds(tiny, "only") == {"only": list(tiny.eval.seeds)}  # one policy plays every seed
    assert assign_seeds(tiny, {tiny.train.seed: "only"}) == {"only": list(tiny.eval.seeds)}
    with pytest.raises(EvaluationError, match="no trained policy for evaluation seed"):
        assign_seeds(paper, {paper.eval.seeds[0]: "run0"})


@pytest.mark.parametrize("n, size", [(25, 0), (25, 5), (25, 7), (3, 10), (1, 1)])
def test_episode_chunks_cover_every_episode_once(n, size):
    from dnact_rl.evaluation.protocol import episode_chunks

    cfg = make_config("smoke", **{"eval.episodes_per_task": n, "eval.unit_episodes": size, "eval.seeds": (0, 1)})
    chunks = episode_chunks(cfg, "test")
    assert [e for a, b in chunks for e in range(a, b)] == list(range(n))
    assert all(b - a == (size or n) for a, b in chunks[:-1])
    whole = episode_schedule(cfg, ["A"], "test", num_variations={"A": 3})
    cut = [s for a, b in chunks for s in episode_schedule(cfg, ["A"], "test", num_variations={"A": 3}, episode_range=(a, b))]
    key = lambda s: (s.seed, s.episode)  # noqa: E731
    assert sorted(cut, key=key) == whole and len(cut) == 2 * n
    with pytest.raises(EvaluationError, match="episode_range"):
        episode_schedule(cfg, ["A"], "test", num_variations={"A": 3}, episode_range=(0, n + 1))
