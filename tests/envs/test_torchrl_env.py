"""The TorchRL env: specs, reset arguments, success/done/truncation, multi-task mixing, errors."""
from __future__ import annotations

import hashlib

import pytest
import torch
from tensordict import TensorDict

from dnact_rl import keys
from dnact_rl.config import EnvConfig

pytestmark = pytest.mark.sim

SLIDE_BLOCK = "DNAct-SlideBlock-v0"
CONFIG = EnvConfig(camera_names=("front",), image_size=32, max_keyframes=6)


def hashing_encoder(texts: list[str]) -> torch.Tensor:
    """Deterministic bag-of-words hashing into 16 dims (a stand-in language encoder for tests)."""
    out = torch.zeros(len(texts), 16)
    for i, text in enumerate(texts):
        for word in text.split():
            out[i, int(hashlib.md5(word.encode()).hexdigest(), 16) % 16] += 1.0
    return out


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


def test_the_language_encoder_is_required():
    from envs import make_env

    with pytest.raises(TypeError, match="language_encoder"):
        make_env(SLIDE_BLOCK, config=CONFIG)
    with pytest.raises(TypeError, match="language_encoder"):
        make_env(SLIDE_BLOCK, config=CONFIG, language_encoder=None)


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
