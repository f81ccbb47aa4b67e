"""DNActLoss against TorchRL's loss checklist: keys, scalars, backward, gradients, set_keys, batch layouts."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from dnact_rl import keys as K
from dnact_rl.agent import DNActModel, make_network
from dnact_rl.config import make_config
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from dnact_rl.objectives.dnact_loss import DNActLoss

LOSSES = {"loss_trans", "loss_rot", "loss_open", "loss_collision", "loss_diffusion"}


def _cfg(**over):
    # the paper's five terms; the vote-heatmap term (on at tiny / smoke) has its own tests below
    return make_config("smoke", **{"loss.vote_heatmap": 0.0, **over})


def _batch(cfg, *shape, with_obs=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    n, T = cfg.pointnext.num_points, cfg.demos.action_seq_len
    lo, hi = torch.tensor(cfg.env.bounds)
    centre = (lo + hi) / 2
    d = {  # points in a 30 cm cube: dense enough that the set-abstraction balls have neighbours
        K.POINTS: centre + 0.3 * (torch.rand(*shape, n, 3, generator=g) - 0.5),
        K.POINT_RGB: torch.rand(*shape, n, 3, generator=g),
        K.SEMANTIC_FEATURES: torch.randn(*shape, n, cfg.encoder.out_channels, generator=g),
        K.LANG_EMB: torch.randn(*shape, cfg.features.language_embed_dim, generator=g),
        K.PROPRIO: torch.randn(*shape, 18, generator=g),
        K.TARGET_TRANS: lo + (hi - lo) * torch.rand(*shape, 3, generator=g),
        K.TARGET_ROT: torch.randint(0, 72, (*shape, 3), generator=g),
        K.TARGET_OPEN: torch.randint(0, 2, shape, generator=g),
        K.TARGET_COLLISION: torch.randint(0, 2, shape, generator=g),
        K.ACTION_SEQ: torch.rand(*shape, T, 9, generator=g) * 2 - 1,
        "diffusion_noise": torch.randn(*shape, T, 9, generator=g),
        "diffusion_timestep": torch.randint(0, 100, shape, generator=g),
    }
    if with_obs:
        C, H, W = 2, 8, 8
        d[K.POINT_MAP] = lo + (hi - lo) * torch.rand(*shape, C, H, W, 3, generator=g)
        d[K.POINT_MASK] = torch.rand(*shape, C, H, W, generator=g) > 0.1
        d[K.RGB] = torch.randint(0, 256, (*shape, C, H, W, 3), generator=g, dtype=torch.uint8)
    return TensorDict(d, batch_size=shape)


def _loss(cfg, encoder=None):
    torch.manual_seed(0)
    model = DNActModel(cfg)
    net = make_network(cfg, model, encoder)
    return DNActLoss(net, model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion), model


def test_output_keys_are_scalar_losses_and_backward_runs():
    cfg = _cfg()
    loss, model = _loss(cfg)
    out = loss(_batch(cfg, 5))  # odd batch: the L1 sign gradients of the translation bias cannot cancel
    assert set(out.keys()) == LOSSES == set(loss.out_keys)
    assert out.batch_size == torch.Size([])
    for k in LOSSES:
        assert out[k].shape == () and torch.isfinite(out[k]) and out[k] > 0
    sum(out.values()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient on {name}"


def test_frozen_encoder_gets_no_gradient_on_the_recompute_path():
    cfg = _cfg()
    encoder = VoxelUNet3D(cfg.encoder)
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    loss, model = _loss(cfg, encoder)
    loss.train()
    assert not encoder.training, "the frozen encoder must stay in eval mode (BatchNorm statistics)"
    td = _batch(cfg, 2, with_obs=True)
    del td[K.SEMANTIC_FEATURES]
    assert K.POINT_MAP in loss.in_keys and K.SEMANTIC_FEATURES not in loss.in_keys
    sum(loss(td).values()).backward()
    assert all(p.grad is None and not p.requires_grad for p in encoder.parameters())
    assert all(torch.equal(before[k], v) for k, v in encoder.state_dict().items()), "encoder state changed"
    assert all(p.grad is not None for p in model.fusion.parameters())


def test_diffusion_loss_reaches_noise_predictor_fusion_and_pointnext_but_not_the_heads():
    cfg = _cfg()
    loss, model = _loss(cfg)
    loss(_batch(cfg, 3))["loss_diffusion"].backward()
    for part in (model.noise_predictor, model.fusion, model.point_encoder):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())
    assert all(p.grad is None for p in model.heads.parameters())


def test_set_keys_reads_renamed_entries():
    cfg = _cfg()
    loss, _ = _loss(cfg)
    td = _batch(cfg, 3)
    ref = loss(td.clone())
    td.rename_key_(K.TARGET_TRANS, "goal_xyz")
    td.rename_key_(K.ACTION_SEQ, ("targets", "seq"))
    with pytest.raises(KeyError, match="target_trans"):
        loss(td.clone())
    loss.set_keys(target_trans="goal_xyz", action_seq=("targets", "seq"))
    assert "goal_xyz" in loss.in_keys and ("targets", "seq") in loss.in_keys
    out = loss(td)
    for k in LOSSES:
        assert torch.allclose(out[k], ref[k], atol=1e-5), k
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(not_a_key="x")


def test_batch_layouts_flat_and_nested_give_the_same_losses():
    cfg = _cfg()
    loss, _ = _loss(cfg)
    td = _batch(cfg, 2, 3)
    nested = loss(td)
    flat = loss(td.reshape(6))
    assert set(nested.keys()) == LOSSES
    for k in LOSSES:
        assert nested[k].shape == ()
        assert torch.allclose(nested[k], flat[k], atol=1e-5), k


def test_weights_scale_each_term():
    cfg = _cfg()
    loss, _ = _loss(cfg)
    td = _batch(cfg, 3)
    base = loss(td.clone())
    cfg2 = _cfg(**{"loss.trans": 600.0, "loss.diffusion": 0.5})
    loss2 = DNActLoss(loss.network, loss.noise_predictor, weights=cfg2.loss, diffusion=cfg2.diffusion)
    out = loss2(td)
    assert torch.allclose(out["loss_trans"], 2 * base["loss_trans"], rtol=1e-5)
    assert torch.allclose(out["loss_diffusion"], 0.1 * base["loss_diffusion"], rtol=1e-5)
    assert torch.allclose(out["loss_rot"], base["loss_rot"], rtol=1e-5)


def test_without_diffusion_variant_has_no_diffusion_term():
    cfg = _cfg(**{"variant.use_diffusion": False})
    loss, model = _loss(cfg)
    assert model.noise_predictor is None
    out = loss(_batch(cfg, 2))
    assert set(out.keys()) == LOSSES - {"loss_diffusion"}
    assert K.ACTION_SEQ not in loss.in_keys


def test_learning_from_scratch_variant_reads_no_semantic_features():
    cfg = _cfg(**{"variant.use_pretrained_encoder": False})
    loss, model = _loss(cfg)
    assert K.SEMANTIC_FEATURES not in loss.in_keys
    td = _batch(cfg, 2)
    del td[K.SEMANTIC_FEATURES]
    sum(loss(td).values()).backward()
    assert model.fusion.semantic_dim == 0


def test_fixed_noise_makes_the_diffusion_loss_deterministic_and_random_noise_varies():
    cfg = _cfg()
    loss, _ = _loss(cfg)
    td = _batch(cfg, 4)
    a, b = loss(td.clone())["loss_diffusion"], loss(td.clone())["loss_diffusion"]
    assert torch.equal(a, b)
    del td["diffusion_noise"], td["diffusion_timestep"]
    c, d = loss(td.clone())["loss_diffusion"], loss(td.clone())["loss_diffusion"]
    assert not torch.equal(c, d)


def test_rotation_smoothing_targets_are_circular_gaussians_and_zero_keeps_the_bins():
    from dnact_rl.objectives.dnact_loss import rotation_targets

    bins = torch.tensor([0, 36, 71])
    assert torch.equal(rotation_targets(bins, 72, 0.0), bins)
    p = rotation_targets(bins, 72, 1.5)
    assert p.shape == (3, 72) and torch.allclose(p.sum(-1), torch.ones(3))
    assert torch.equal(p.argmax(-1), bins)
    assert torch.allclose(p[0, 1], p[0, 71]) and p[0, 1] > p[0, 2] > p[0, 36]  # wraps around 0 / 71, decays with distance
    assert torch.allclose(p[2, 0], p[2, 70])


def test_rotation_smoothing_makes_a_one_bin_miss_cheaper_than_a_far_miss():
    from dnact_rl.objectives.dnact_loss import rotation_targets

    y = torch.tensor([10])
    near, far = torch.zeros(1, 72), torch.zeros(1, 72)
    near[0, 11], far[0, 46] = 5.0, 5.0
    ce = lambda q, s: torch.nn.functional.cross_entropy(q, rotation_targets(y, 72, s))  # noqa: E731
    assert torch.allclose(ce(near, 0.0), ce(far, 0.0))  # one-hot: every miss costs the same
    assert ce(near, 1.5) < ce(far, 1.5) - 0.5


def test_vote_heatmap_loss_is_lowest_when_the_points_nearest_the_target_win():
    from dnact_rl.objectives.dnact_loss import vote_heatmap_loss

    points = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.5, 0.0, 0.0]]])
    target = torch.tensor([[0.09, 0.0, 0.0]])
    right, wrong = torch.tensor([[0.0, 5.0, 0.0]]), torch.tensor([[5.0, 0.0, 0.0]])
    assert vote_heatmap_loss(right, points, target, 0.03) < 0.1 < vote_heatmap_loss(wrong, points, target, 0.03)
    logits = torch.zeros(1, 3, requires_grad=True)
    vote_heatmap_loss(logits, points, target, 0.03).backward()
    assert logits.grad[0, 1] < 0 < logits.grad[0, 0]  # descent raises the nearest point's logit
    with pytest.raises(ValueError, match="expected vote logits"):
        vote_heatmap_loss(torch.zeros(1, 2), points, target, 0.03)


def test_vote_heatmap_term_appears_with_its_weight():
    cfg = _cfg(**{"loss.vote_heatmap": 2.0})
    batch = _batch(cfg, 4)
    loss = _loss(cfg)[0]
    out = loss(batch)
    assert "loss_vote" in out.keys() and out["loss_vote"] > 0 and "loss_vote" in loss.out_keys
    half = _loss(cfg.replace(**{"loss.vote_heatmap": 1.0}))[0]  # same seed → same weights and noise
    assert torch.allclose(half(batch)["loss_vote"] * 2, out["loss_vote"])
    assert "loss_vote" not in _loss(_cfg(**{"loss.vote_heatmap": 0.0}))[0](batch).keys()


def test_bf16_autocast_gives_float32_losses_close_to_float32_and_float32_gradients():
    cfg = _cfg()
    torch.manual_seed(0)
    model = DNActModel(cfg)
    batch = _batch(cfg, 4)
    full = DNActLoss(make_network(cfg, model), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion)
    half = DNActLoss(make_network(cfg, model), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion,
                     autocast=torch.bfloat16)
    a, b = full(batch.clone()), half(batch.clone())
    assert set(b.keys()) == set(a.keys()) == LOSSES
    for k in LOSSES:
        assert b[k].dtype == torch.float32 and torch.isfinite(b[k])
        assert torch.allclose(b[k], a[k], rtol=0.05, atol=0.02), (k, float(a[k]), float(b[k]))
    sum(b[k] for k in LOSSES).backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)
    with pytest.raises(ValueError, match="autocast"):
        DNActLoss(make_network(cfg, model), model.noise_predictor, autocast=torch.float64)
