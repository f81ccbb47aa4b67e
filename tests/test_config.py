from __future__ import annotations

import json
import subprocess
import sys

import pytest

from dnact_rl.config import PAPER_TASKS, ConfigError, DNActConfig, make_config


@pytest.mark.parametrize("preset", ["tiny", "paper-tasks", "paper", "smoke"])
def test_preset_json_round_trip(preset):
    cfg = make_config(preset)
    again = DNActConfig.from_json(cfg.to_json())
    assert again == cfg
    assert again.to_json() == cfg.to_json()


def test_paper_preset_has_paper_sizes():
    c = make_config("paper")
    assert c.voxel.resolution == 100 and c.voxel.in_channels == 10
    assert c.encoder.out_channels == 64
    assert c.pointnext.num_points == 4096 and c.pointnext.width == 32
    assert (c.fusion.language_proj_dim, c.fusion.proprio_dim, c.fusion.fused_dim) == (64, 32, 1024)
    assert c.features.feature_dim == 512 and c.policy.rotation_bins == 72
    assert c.diffusion.num_train_timesteps == 100
    assert (c.train.batch_size, c.train.lr, c.train.weight_decay, c.train.iterations) == (32, 5e-4, 1e-6, 50000)
    assert (c.loss.trans, c.loss.rot, c.loss.open, c.loss.collision, c.loss.diffusion) == (300, 1, 1, 1, 5)
    assert c.render.feature_weight == 0.01 and c.render.ray_batch == 512


def test_paper_presets_train_the_papers_ten_tasks():
    from envs.tasks import TASKS

    assert len(PAPER_TASKS) == 10 and len(set(PAPER_TASKS)) == 10
    assert set(PAPER_TASKS) <= set(TASKS), sorted(set(PAPER_TASKS) - set(TASKS))
    for preset in ("paper", "paper-tasks"):
        assert make_config(preset).demos.tasks == PAPER_TASKS
    c = make_config("paper-tasks")
    assert (c.eval.episodes_per_task, c.eval.generalization) == (25, True)
    assert c.env.max_keyframes > TASKS["DNAct-PutInDrawer-v0"].SPEC.expected_keyframes


def test_paper_tasks_has_the_tiny_sizes_and_more_steps():
    t, p = make_config("tiny"), make_config("paper-tasks")
    assert (p.voxel, p.encoder, p.policy, p.loss) == (t.voxel, t.encoder, t.policy, t.loss)
    # the same sizes; the balls' norm where PointNeXt has it, as the issue-26 units trained (their stage keys hold)
    assert (p.pointnext.pool_norm, p.fusion.pool_norm, t.pointnext.pool_norm, t.fusion.pool_norm) == ("before", "before", "after", "after")
    assert p.pointnext.hashed_dict() == {k: v for k, v in t.pointnext.hashed_dict().items() if k != "pool_norm"}
    assert p.fusion.hashed_dict() == {k: v for k, v in t.fusion.hashed_dict().items() if k != "pool_norm"}
    assert p.train.iterations > t.train.iterations and p.pretrain.iterations > t.pretrain.iterations


def test_tiny_is_smaller_than_paper():
    t, p = make_config("tiny"), make_config("paper")
    assert t.voxel.resolution < p.voxel.resolution
    assert t.pointnext.num_points < p.pointnext.num_points
    assert t.train.iterations < p.train.iterations


def test_negative_batch_size_names_field():
    with pytest.raises(ConfigError, match=r"train\.batch_size.*-1"):
        make_config("tiny", **{"train.batch_size": -1})


def test_unknown_preset_is_rejected():
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        make_config("huge")


def test_unknown_field_is_rejected():
    with pytest.raises(ConfigError, match="train.batch"):
        make_config("tiny", **{"train.batch": 3})
    data = json.loads(make_config("tiny").to_json())
    data["train"]["bogus"] = 1
    with pytest.raises(ConfigError, match="bogus"):
        DNActConfig.from_dict(data)


def test_bad_enum_value_names_field():
    with pytest.raises(ConfigError, match="features.extractor.*'resnet'"):
        make_config("tiny", **{"features.extractor": "resnet"})


def test_section_hash_changes_only_with_section():
    a = make_config("tiny")
    b = a.replace(**{"train.lr": a.train.lr * 2})
    assert a.section_hash("demos", "env") == b.section_hash("demos", "env")
    assert a.section_hash("train") != b.section_hash("train")


def test_cli_version_and_config_show():
    out = subprocess.run([sys.executable, "-m", "dnact_rl.cli", "--version"], capture_output=True, text=True, check=True)
    assert "dnact-rl" in out.stdout
    out = subprocess.run([sys.executable, "-m", "dnact_rl.cli", "config", "show", "--preset", "paper"],
                         capture_output=True, text=True, check=True)
    assert DNActConfig.from_json(out.stdout) == make_config("paper")


@pytest.mark.parametrize("section, field, off, on", [("policy", "relational_vote", False, True), ("policy", "scene_tokens", 0, 16),
                                                     ("policy", "rotation_harmonics", 0, 3), ("policy", "rotation_patch", 0, 8),
                                                     ("pointnext", "salient_colour", 0.0, 0.4), ("pointnext", "absolute_xy", True, False),
                                                     ("render", "extra_views", 0, 21),
                                                     ("train", "augment_recompute", True, False), ("demos", "intermediate_every", 0, 10),
                                                     ("pretrain", "lr_schedule", "constant", "cosine"), ("pretrain", "lr_min_ratio", 0.05, 0.1)])
def test_a_retired_switch_loads_from_a_saved_config_only_when_off(section, field, off, on):
    """Switches measured and not kept left the code; a checkpoint's config that still lists one (off) loads."""
    data = make_config("tiny").to_dict()
    data[section][field] = off
    assert DNActConfig.from_dict(data) == make_config("tiny")
    data[section][field] = on
    with pytest.raises(ConfigError, match=rf"{section}\.{field} was removed.*{on!r}"):
        DNActConfig.from_dict(data)
    with pytest.raises(ConfigError, match="unknown config field"):
        make_config("tiny", **{f"{section}.{field}": off})


@pytest.mark.parametrize("section, old, new", [("features", "language_dim", "language_embed_dim"),
                                               ("fusion", "language_dim", "language_proj_dim")])
def test_a_renamed_field_loads_from_a_saved_config_under_its_new_name(section, old, new):
    """Checkpoints and stage configs written before the rename carry the old name; their value lands in the new field."""
    data = make_config("tiny").to_dict()
    data[section][old] = data[section].pop(new) * 2
    loaded = DNActConfig.from_dict(data)
    assert getattr(getattr(loaded, section), new) == 2 * getattr(getattr(make_config("tiny"), section), new)
    data[section][new] = 8
    with pytest.raises(ConfigError, match=rf"{section}\.{old} was renamed {section}\.{new}; got both"):
        DNActConfig.from_dict(data)
    with pytest.raises(ConfigError, match=rf"unknown config field '{section}\.{old}' \(renamed {section}\.{new}\)"):
        make_config("tiny", **{f"{section}.{old}": 8})


def test_the_three_language_sizes_have_three_names():
    c = make_config("paper")
    assert (c.features.language_embed_dim, c.fusion.language_proj_dim) == (512, 64)
    from dnact_rl.agent import DNActModel

    model = DNActModel(make_config("smoke"))
    smoke = make_config("smoke")
    assert model.fusion.language_proj.in_features == smoke.features.language_embed_dim
    assert model.fusion.language_proj.out_features == smoke.fusion.language_proj_dim
    assert model.heads.translation.film_dim == (smoke.features.language_embed_dim if smoke.policy.language_film else 0)


def test_fields_added_later_keep_stored_stage_keys_at_their_old_value():
    """A field in a section's ``_added`` at its old-behaviour value is left out of the hashes (stored stages keep their
    keys and are reused); any other value changes them; the precision is validated."""
    from dnact_rl.config import TrainConfig

    cfg = make_config("paper")  # train.precision at its old-behaviour value "fp32"
    assert "precision" not in cfg.train.hashed_dict() and "precision" in cfg.train.to_dict()  # saved, not hashed
    moved = cfg.replace(**{"train.precision": "bf16"})
    assert moved.section_hash("train") != cfg.section_hash("train") and moved.hash() != cfg.hash()
    assert cfg.hashed_dict()["train"] == cfg.train.hashed_dict()  # nested sections filtered too
    with pytest.raises(ConfigError, match="train.precision"):
        TrainConfig(precision="fp16")


@pytest.mark.parametrize("section", ["pointnext", "fusion"])
def test_pool_norm_is_validated_and_its_old_value_keeps_stage_keys(section):
    cfg = make_config("paper")
    assert getattr(cfg, section).pool_norm == "before" and "pool_norm" not in getattr(cfg, section).hashed_dict()
    assert cfg.replace(**{f"{section}.pool_norm": "after"}).section_hash(section) != cfg.section_hash(section)
    with pytest.raises(ConfigError, match=f"{section}.pool_norm"):
        make_config("tiny", **{f"{section}.pool_norm": "middle"})


@pytest.mark.parametrize("value", [-1, 2.5, True])
def test_pretrain_demos_per_task_must_be_a_non_negative_int(value):
    with pytest.raises(ConfigError, match="pretrain.demos_per_task"):
        make_config("tiny", **{"pretrain.demos_per_task": value})


def test_the_retired_demo_perturbation_loads_only_at_zero():
    """``demos.perturb_trans`` / ``perturb_rot`` (DART-style demos, measured and not kept: docs/experiments.md): a saved
    config holding them at 0 loads, any other value names the field."""
    d = json.loads(make_config("paper-tasks").to_json())
    d["demos"] |= {"perturb_trans": 0.0, "perturb_rot": 0.0}
    assert DNActConfig.from_json(json.dumps(d)) == make_config("paper-tasks")
    d["demos"]["perturb_trans"] = 0.005
    with pytest.raises(ConfigError, match="demos.perturb_trans was removed"):
        DNActConfig.from_json(json.dumps(d))


def test_the_retired_noise_predictor_precision_loads_only_at_auto():
    """``diffusion.precision`` (the noise predictor in float32 under a bf16 step, measured and not kept)."""
    d = json.loads(make_config("tiny").to_json())
    d["diffusion"]["precision"] = "auto"
    assert DNActConfig.from_json(json.dumps(d)) == make_config("tiny")
    d["diffusion"]["precision"] = "fp32"
    with pytest.raises(ConfigError, match="diffusion.precision was removed"):
        DNActConfig.from_json(json.dumps(d))
