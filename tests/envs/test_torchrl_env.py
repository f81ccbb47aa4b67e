"""The TorchRL env: specs, reset arguments, success/done/truncation, multi-task mixing, errors."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from dnact_rl import keys
from dnact_rl.config import EnvConfig
from envs.language import HASHED_LANGUAGE_DIM, HashedBagOfWords

pytestmark = pytest.mark.sim

SLIDE_BLOCK = "DNAct-SlideBlock-v0"
CONFIG = EnvConfig(camera_names=("front",), image_size=32, max_keyframes=6)
#: a small stand-in language encoder (16-d) the tests pass explicitly
hashing_encoder = HashedBagOfWords(16)


@pytest.fixture(scope="module")
def env():
    from envs import make_env

    e = make_env(SLIDE_BLOCK, seed=0, config=CONFIG, language_encoder=hashing_encoder)
    yield e
    e.close()


def test_check_env_specs_passes(env):
    from torchrl.envs.utils import check_env_specs

    check_env_specs(env, seed=0)


def test_expert_episode_sets_success_reward_and_done(env):
    td = env.reset(TensorDict({keys.VARIATION: torch.tensor(1), "seed": torch.tensor(11)}, batch_size=[]))
    assert td[keys.VARIATION].item() == 1 and td[keys.KEYFRAME_INDEX].item() == 0
    assert td[keys.TASK_ID].item() == env.suite.index(SLIDE_BLOCK)
    torch.testing.assert_close(td[keys.LANG_EMB], hashing_encoder(["slide the block to the lime target"])[0])
    assert td[keys.POINT_MAP].shape == (1, 32, 32, 3) and td[keys.PROPRIO].shape == (18,)
    sim = env.simulator(SLIDE_BLOCK)
    dones = []
    for action in sim.unwrapped.expert_keyframes():
        td[keys.ACTION] = torch.as_tensor(action)
        td = env.step(td)
        dones.append(td["next", keys.DONE].item())
        assert not td["next", keys.PLANNER_FAILED].item()
        assert td["next", keys.SUCCESS].item() == dones[-1]  # the episode ends exactly when it succeeds
        td = td["next"]
        if dones[-1]:
            break
    assert td[keys.SUCCESS].item() and td[keys.TERMINATED].item() and td[keys.REWARD].item() == 1.0
    assert dones[-1] and not any(dones[:-1])
    assert td[keys.KEYFRAME_INDEX].item() == len(dones)


def test_unreachable_action_terminates_with_planner_failed(env):
    td = env.reset()
    td[keys.ACTION] = torch.tensor([1.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    out = env.step(td)["next"]
    assert out[keys.PLANNER_FAILED].item() and out[keys.TERMINATED].item() and out[keys.DONE].item()
    assert not out[keys.SUCCESS].item() and out[keys.REWARD].item() == 0.0


def test_step_budget_truncates(env):
    td = env.reset()
    tcp = env.simulator(SLIDE_BLOCK).robot_state()["tcp_pose"]
    hover = torch.tensor([*tcp[:3], *tcp[3:], 1.0, 0.0], dtype=torch.float32)
    for k in range(CONFIG.max_keyframes):
        td[keys.ACTION] = hover
        td = env.step(td)["next"]
        assert td[keys.TRUNCATED].item() == (k == CONFIG.max_keyframes - 1)
    assert td[keys.DONE].item() and not td[keys.TERMINATED].item()


def test_seeded_resets_are_reproducible(env):
    a = env.reset(TensorDict({"seed": torch.tensor(3), keys.VARIATION: torch.tensor(2)}, batch_size=[]))
    b = env.reset(TensorDict({"seed": torch.tensor(3), keys.VARIATION: torch.tensor(2)}, batch_size=[]))
    torch.testing.assert_close(a[keys.POINT_MAP], b[keys.POINT_MAP])
    c = env.reset(TensorDict({"seed": torch.tensor(4), keys.VARIATION: torch.tensor(2)}, batch_size=[]))
    assert not torch.equal(a[keys.POINT_MAP], c[keys.POINT_MAP])


def test_multi_task_env_samples_and_selects_tasks():
    from envs import list_tasks, make_env

    tasks = list_tasks()[:2]
    assert len(tasks) == 2, "needs two tasks in the suite"
    env = make_env(tasks, seed=0, config=CONFIG, language_encoder=hashing_encoder)
    try:
        env.set_seed(0)
        seen = {env.reset()[keys.TASK_ID].item() for _ in range(6)}
        assert seen == {list_tasks().index(t) for t in tasks}
        chosen = list_tasks().index(tasks[1])
        td = env.reset(TensorDict({keys.TASK_ID: torch.tensor(chosen)}, batch_size=[]))
        assert td[keys.TASK_ID].item() == chosen
    finally:
        env.close()


def test_the_default_env_runs_on_its_own():
    """``make_env(task, seed=0)`` and nothing else: the specs hold and a random-policy rollout runs.

    The README's first-rollout snippet, read from README.md and run as written (default cameras and image size,
    the hashed-words ``LANG_EMB``).
    """
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    found = re.search(r"An env in one call[^\n]*\n\n```python\n(.*?)```", readme, re.S)
    assert found, "README.md lost its 'An env in one call' snippet"
    snippet = found.group(1)
    assert 'envs.make_env("DNAct-TurnTap-v0", seed=0)' in snippet and "check_env_specs(env)" in snippet
    namespace: dict = {}
    exec(compile(snippet, "README.md", "exec"), namespace)  # noqa: S102 - the documented snippet itself
    td = namespace["td"]

    assert 1 <= td.batch_size[0] <= 3 and td["lang_emb"].shape[-1] == HASHED_LANGUAGE_DIM
    assert td["rgb"].shape[1:] == (len(EnvConfig().camera_names), EnvConfig().image_size, EnvConfig().image_size, 3)


def test_language_encoder_must_be_callable():
    from envs import make_env

    with pytest.raises(TypeError, match="language_encoder"):
        make_env(SLIDE_BLOCK, config=CONFIG, language_encoder="minilm")


def test_hashed_bag_of_words_is_a_deterministic_unit_embedding():
    enc = HashedBagOfWords()
    a = enc(["turn the left tap", "turn the right tap", "Turn the LEFT tap!", ""])
    assert a.shape == (4, HASHED_LANGUAGE_DIM) and a.dtype == torch.float32
    torch.testing.assert_close(a[:3].norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(a[0], a[2])  # case and punctuation do not matter
    assert not torch.allclose(a[0], a[1]) and torch.equal(a[3], torch.zeros(HASHED_LANGUAGE_DIM))
    # the same buckets on every machine (BLAKE2b, not Python's salted hash): "turn", "tap" and the pair "turn tap"
    v = enc(["turn tap"])[0]
    assert v.nonzero().flatten().tolist() == [21, 40, 51] and torch.sign(v[[21, 40, 51]]).tolist() == [-1.0, 1.0, 1.0]
    with pytest.raises(TypeError, match="list of strings"):
        enc("turn the left tap")


def test_unknown_task_and_variation_errors_list_what_exists():
    from envs import make_env

    with pytest.raises(KeyError, match=SLIDE_BLOCK):
        make_env("DNAct-Nope-v0", config=CONFIG, language_encoder=hashing_encoder)
    with pytest.raises(ValueError, match=r"variation\(s\): 0\.\.3"):
        make_env(SLIDE_BLOCK, variation=9, config=CONFIG, language_encoder=hashing_encoder)


def test_tasks_cli_lists_every_task_with_its_template(capsys):
    from dnact_rl.cli import main
    from envs import list_generalization_tasks, list_tasks, task_spec

    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    for task in list_tasks() + list_generalization_tasks():
        spec = task_spec(task)
        line = next(ln for ln in out.splitlines() if ln.startswith(task))
        assert spec.variation_type in line and f'"{spec.language_template}"' in line
        assert (" *" in line) == (spec.generalization_of is not None)
    assert f"{len(list_tasks())} training task(s)" in out
    with pytest.raises(KeyError, match=SLIDE_BLOCK):
        task_spec("DNAct-Nope-v0")


@pytest.mark.slow
def test_minilm_language_encoder_embeds_the_instruction():
    from dnact_rl.config import FeatureConfig
    from dnact_rl.features.language import make_language_encoder
    from envs import make_env

    env = make_env(SLIDE_BLOCK, seed=0, variation=0, config=CONFIG, language_encoder=make_language_encoder(FeatureConfig()))
    try:
        td = env.reset()
        emb = td[keys.LANG_EMB]
        assert emb.shape == env.observation_spec[keys.LANG_EMB].shape and torch.isfinite(emb).all()
        assert emb.norm().item() == pytest.approx(1.0, abs=1e-4)  # MiniLM embeddings are L2-normalised
    finally:
        env.close()
