"""The TorchRL composition: actor keys contract, action decoding, variants, paper-preset size."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from dnact_rl import keys as K
from dnact_rl.agent import ActionDecoder, DNActModel, make_actor, make_network
from dnact_rl.config import make_config
from dnact_rl.rotation import bins_to_quaternion
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from dnact_rl.train import parameter_counts

OBS_KEYS = {K.POINT_MAP, K.POINT_MASK, K.RGB, K.PROPRIO, K.LANG_EMB}
Q_KEYS = {K.Q_TRANS, K.Q_ROT, K.Q_OPEN, K.Q_COLLISION}


def _obs(cfg, *shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    C, H, W = 2, 8, 8
    lo, hi = torch.tensor(cfg.env.bounds)
    return TensorDict({
        K.POINT_MAP: lo + (hi - lo) * torch.rand(*shape, C, H, W, 3, generator=g),
        K.POINT_MASK: torch.rand(*shape, C, H, W, generator=g) > 0.2,
        K.RGB: torch.randint(0, 256, (*shape, C, H, W, 3), generator=g, dtype=torch.uint8),
        K.PROPRIO: torch.randn(*shape, 18, generator=g),
        K.LANG_EMB: torch.randn(*shape, cfg.features.language_embed_dim, generator=g),
    }, batch_size=shape)


def _check_action(a: torch.Tensor) -> None:
    assert a.shape[-1] == 9
    assert torch.allclose(a[..., 3:7].norm(dim=-1), torch.ones(a.shape[:-1]), atol=1e-5)
    assert set(a[..., 7:].flatten().tolist()) <= {0.0, 1.0}


HEADS = {
    "mlp": {"policy.translation": "mlp", "policy.language_film": False, "policy.pooled_heads": False},
    "point_vote": {"policy.translation": "point_vote", "policy.language_film": False, "policy.pooled_heads": False},
    "point_vote+language": {"policy.translation": "point_vote", "policy.language_film": True, "policy.pooled_heads": True},
}


@pytest.mark.parametrize("head", sorted(HEADS))
def test_actor_reads_the_env_observation_keys_and_writes_action_and_q_outputs(head):
    cfg = make_config("smoke", **HEADS[head])
    actor = make_actor(cfg, encoder=VoxelUNet3D(cfg.encoder))
    assert isinstance(actor, TensorDictSequential)
    assert set(actor.in_keys) == OBS_KEYS
    assert {K.ACTION, K.POINTS, K.POINT_RGB, K.SEMANTIC_FEATURES, K.FUSED_FEATURE} | Q_KEYS <= set(actor.out_keys)
    with torch.no_grad():
        out = actor(_obs(cfg))  # unbatched, as the TorchRL env emits it
    assert out[K.ACTION].shape == (9,) and out[K.Q_ROT].shape == (3, 72)
    assert out[K.POINTS].shape == (cfg.pointnext.num_points, 3)
    _check_action(out[K.ACTION])
    assert torch.equal(out[K.ACTION][:3], out[K.Q_TRANS])
    with torch.no_grad():
        batched = actor(_obs(cfg, 3))
    assert batched[K.ACTION].shape == (3, 9)
    _check_action(batched[K.ACTION])


def test_point_vote_actor_learning_from_scratch_votes_from_point_features_only():
    cfg = make_config("smoke", **{"policy.translation": "point_vote", "variant.use_pretrained_encoder": False})
    actor = make_actor(cfg)
    with torch.no_grad():
        out = actor(_obs(cfg, 2))
    assert out[K.Q_TRANS].shape == (2, 3) and K.SEMANTIC_FEATURES not in out.keys()
    # the vote lands within policy.vote_offset of the sampled points
    lo, hi = out[K.POINTS].amin(-2), out[K.POINTS].amax(-2)
    off = cfg.policy.vote_offset + 1e-5
    assert ((out[K.Q_TRANS] >= lo - off) & (out[K.Q_TRANS] <= hi + off)).all()


def test_action_decoder_takes_argmax_bins_and_flags():
    q_rot = torch.zeros(2, 3, 72)
    bins = torch.tensor([[10, 30, 50], [0, 36, 71]])
    q_rot.scatter_(-1, bins.unsqueeze(-1), 5.0)
    q_open = torch.tensor([[0.0, 1.0], [2.0, -1.0]])
    q_col = torch.tensor([[3.0, 1.0], [0.0, 0.5]])
    a = ActionDecoder(72)(torch.randn(2, 3), q_rot, q_open, q_col)
    assert torch.allclose(a[:, 3:7], bins_to_quaternion(bins, 72))
    assert a[:, 7].tolist() == [1.0, 0.0] and a[:, 8].tolist() == [0.0, 1.0]


def test_actor_needs_the_encoder_unless_learning_from_scratch():
    cfg = make_config("smoke")
    with pytest.raises(ValueError, match="needs the frozen 3D encoder"):
        make_actor(cfg)
    lfs = make_config("smoke", **{"variant.use_pretrained_encoder": False})
    actor = make_actor(lfs)
    assert K.SEMANTIC_FEATURES not in actor.out_keys
    with torch.no_grad():
        _check_action(actor(_obs(lfs, 2))[K.ACTION])


def test_actions_from_diffusion_variant_executes_the_first_sampled_action():
    cfg = make_config("smoke", **{"variant.actions_from_diffusion": True, "diffusion.num_inference_steps": 4})
    model = DNActModel(cfg)
    actor = make_actor(cfg, encoder=VoxelUNet3D(cfg.encoder), model=model)
    with torch.no_grad():
        out = actor(_obs(cfg, 2))
    _check_action(out[K.ACTION])
    sampler = actor.module[-1].module
    seq = sampler.sample_sequence(out[K.FUSED_FEATURE])
    assert seq.shape == (2, cfg.demos.action_seq_len, 9)
    assert seq.abs().max() <= 1.0 + 1e-6, "DDPM samples are clipped to the normalised range"
    with pytest.raises(Exception, match="use_diffusion"):
        make_config("smoke", **{"variant.actions_from_diffusion": True, "variant.use_diffusion": False})


def test_training_network_reads_cached_semantic_features():
    cfg = make_config("smoke")
    net = make_network(cfg, DNActModel(cfg))
    assert set(net.in_keys) == {K.POINTS, K.POINT_RGB, K.SEMANTIC_FEATURES, K.LANG_EMB, K.PROPRIO}
    assert Q_KEYS | {K.FUSED_FEATURE, K.POINT_FEATURES} <= set(net.out_keys)


def test_paper_preset_has_11_1M_parameters_and_runs_a_forward_pass():
    cfg = make_config("paper")
    model = DNActModel(cfg)
    counts = parameter_counts(cfg, model)
    assert counts["encoder_3d"] == 4_720_464  # the paper's 4.72M 3D UNet
    assert abs(counts["total"] - 11.1e6) <= 0.1 * 11.1e6, counts
    assert counts["total"] == sum(v for k, v in counts.items() if k not in ("total", "trainable"))
    net = make_network(cfg, model)
    n = cfg.pointnext.num_points
    assert n == 4096
    lo, hi = torch.tensor(cfg.env.bounds)
    td = TensorDict({K.POINTS: lo + (hi - lo) * torch.rand(2, n, 3), K.POINT_RGB: torch.rand(2, n, 3),
                     K.SEMANTIC_FEATURES: torch.randn(2, n, 64), K.LANG_EMB: torch.randn(2, cfg.features.language_embed_dim),
                     K.PROPRIO: torch.randn(2, 18)}, [2])
    with torch.no_grad():
        out = net(td)
    assert out[K.POINT_FEATURES].shape == (2, 4096, 32)
    assert out[K.FUSED_FEATURE].shape == (2, 1024)
    assert out[K.Q_ROT].shape == (2, 3, 72)


@pytest.mark.slow
@pytest.mark.sim
def test_actor_drives_the_torchrl_env():
    """The actor's in/out keys fit the TorchRL env: a rollout of 2 keyframes runs and its actions are valid."""
    from envs import make_env
    from envs.language import HashedBagOfWords

    from dnact_rl.config import EnvConfig

    env_cfg = EnvConfig(camera_names=("front",), image_size=32, max_keyframes=2)
    cfg = make_config("smoke", **{"features.language_embed_dim": 16, "env.camera_names": ("front",), "env.image_size": 32})
    env = make_env("DNAct-SlideBlock-v0", seed=0, config=env_cfg, language_encoder=HashedBagOfWords(16))
    try:
        actor = make_actor(cfg, encoder=VoxelUNet3D(cfg.encoder)).eval()
        with torch.no_grad():
            td = env.rollout(2, actor, break_when_any_done=False)
        assert td.batch_size[0] >= 1
        _check_action(td[K.ACTION])
        assert env.action_spec.is_in(td[K.ACTION][0])
    finally:
        env.close()


def test_semantic_features_read_the_folded_encoder_and_refold_after_new_weights():
    """On the CPU v_s comes from the encoder's folded inference form (voxel_unet3d.FoldedUNet3D) — the same v_s as the
    encoder itself up to rounding — built once and rebuilt when the encoder's weights change (load_state_dict)."""
    from dnact_rl.agent import SemanticFeatures
    from dnact_rl.modules import voxel_unet3d
    if not voxel_unet3d.ONEDNN_POINTWISE_AVAILABLE:
        pytest.skip("this torch build has no oneDNN fused convs")
    cfg = make_config("smoke")
    torch.manual_seed(0)
    encoder = VoxelUNet3D(cfg.encoder)
    sem = SemanticFeatures(encoder, cfg.env.bounds, cfg.voxel.resolution)
    obs = _obs(cfg, 2)
    points = torch.rand(2, 64, 3) * 0.3
    args = (obs[K.POINT_MAP], obs[K.POINT_MASK], obs[K.RGB], points)
    folded = sem(*args)
    first = sem._folded[1]
    assert isinstance(first, voxel_unet3d.FoldedUNet3D) and "_folded" not in dict(sem.named_modules())
    sem(*args)
    assert sem._folded[1] is first  # not refolded while the weights stay
    plain = SemanticFeatures(encoder, cfg.env.bounds, cfg.voxel.resolution, fold=False)
    torch.testing.assert_close(folded, plain(*args), atol=1e-5, rtol=1e-4)  # the encoder module's own v_s
    assert plain._folded is None
    other = VoxelUNet3D(cfg.encoder)
    with torch.no_grad():
        for m in other.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_var.fill_(4.0)
    encoder.load_state_dict(other.state_dict())
    refolded = sem(*args)
    assert sem._folded[1] is not first and not torch.allclose(refolded, folded)
    assert set(sem.state_dict()) == {f"encoder.{k}" for k in encoder.state_dict()}


def test_semantic_features_follow_train_encoder_precision():
    """semantic_features(cfg, encoder): train.encoder_precision picks the folded form's arithmetic ("bf16": v_s float32,
    within bf16's rounding of the float32 v_s; "fp32": float32), an existing SemanticFeatures passes through, and a
    dtype it cannot run is refused by name."""
    from dnact_rl.agent import SemanticFeatures, encoder_arithmetic, semantic_features
    from dnact_rl.modules import voxel_unet3d
    cfg = make_config("smoke", **{"train.encoder_precision": "fp32"})
    torch.manual_seed(0)
    encoder = VoxelUNet3D(cfg.encoder)
    fp32 = semantic_features(cfg, encoder)
    bf16 = semantic_features(cfg.replace(**{"train.encoder_precision": "bf16"}), encoder)
    assert fp32.dtype == torch.float32 and bf16.dtype == torch.bfloat16
    assert encoder_arithmetic(cfg) == (None, "fp32 (train.encoder_precision='fp32')")
    assert encoder_arithmetic(cfg.replace(**{"train.encoder_precision": "bf16"}))[1].startswith("bf16 (train.encoder_precision='bf16'")
    assert semantic_features(cfg, bf16) is bf16
    with pytest.raises(ValueError, match="float32 or bfloat16"):
        SemanticFeatures(encoder, cfg.env.bounds, cfg.voxel.resolution, dtype=torch.float16)
    with pytest.raises(ValueError, match="train.encoder_precision"):
        cfg.replace(**{"train.encoder_precision": "fp16"})
    if not voxel_unet3d.ONEDNN_POINTWISE_AVAILABLE:
        pytest.skip("this torch build has no oneDNN fused convs")
    obs = _obs(cfg, 2)
    args = (obs[K.POINT_MAP], obs[K.POINT_MASK], obs[K.RGB], torch.rand(2, 64, 3) * 0.3)
    a, b = fp32(*args), bf16(*args)
    assert b.dtype == torch.float32 and bf16._folded[1].dtype == torch.bfloat16
    assert 0 < ((a - b).norm() / a.norm()) < 0.02
