"""The speed-ups of the point modules change nothing numerically: the optimised PointNeXt, fusion
decoder and point-vote head give the outputs and gradients of the reference computation (the
straightforward ops they replaced: torch FPS loop, one distance matrix per kNN call, ``topk``,
advanced indexing, ``amax``, FiLM as two passes over the hidden features, a product-and-sum pool),
and N training steps on a fixed batch (fused Adam against torch's for-loop Adam) reach the same
losses and parameters."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnact_rl import keys as K
from dnact_rl.agent import DNActModel, make_network
from dnact_rl.config import make_config
from dnact_rl.modules import pointnext as pn
from dnact_rl.modules.fusion import FusionDecoder
from dnact_rl.modules.q_heads import PointVoteTranslationHead
from dnact_rl.objectives.dnact_loss import DNActLoss
from dnact_rl.train import make_optimizer, train_step


# ----------------------------------------------------------------------------- reference computation
def _ref_fps(xyz, m):
    B, N, _ = xyz.shape
    idx = torch.zeros(B, m, dtype=torch.long)
    dist = torch.full((B, N), float("inf"))
    far = torch.zeros(B, dtype=torch.long)
    coords = xyz.detach().float().permute(2, 0, 1)
    for i in range(m):
        idx[:, i] = far
        d = coords - coords[:, torch.arange(B), far].unsqueeze(-1)
        dist = torch.minimum(dist, (d * d).sum(0))
        far = dist.argmax(-1)
    return idx


def _ref_group(features, idx):
    return features[torch.arange(features.shape[0]).view(-1, 1, 1), idx]


@torch.no_grad()
def _ref_knn(xyz, query, k):
    q, x = query.float(), xyz.float()
    d = q.square().sum(-1, keepdim=True) + x.square().sum(-1).unsqueeze(1) - 2.0 * q @ x.transpose(1, 2)
    return d.clamp_min(0.0).topk(min(k, x.shape[1]), dim=-1, largest=False, sorted=True)


def _ref_ball(xyz, centres, radius, k):
    d, idx = _ref_knn(xyz, centres, k)
    return torch.where(d > radius * radius, idx[..., :1], idx)


def _ref_grouped(first, rest, pooled, features, xyz, centres, idx, radius):
    rel = (_ref_group(xyz, idx) - centres.unsqueeze(2)) / radius
    return pooled(rest(_ref_group(first.feature(features), idx) + first.offset(rel)).amax(dim=2))


def _ref_set_abstraction(sa, xyz, features, constant=None, neighbours=None):  # searches its own neighbours
    N = xyz.shape[1]
    if constant is not None:  # the per-sample channels as N copies, concatenated (the fusion's way before ``constant``)
        features = torch.cat([features, constant.unsqueeze(1).expand(-1, N, -1)], dim=-1)
    m = min(sa.num_centroids if sa.num_centroids is not None else max(1, N // sa.stride), N)
    new_xyz = _ref_group(xyz, _ref_fps(xyz, m).unsqueeze(-1)).squeeze(2)
    idx = _ref_ball(xyz, new_xyz, sa.radius, sa.num_neighbors)
    return new_xyz, _ref_grouped(sa.first, sa.mlp, sa.pooled, features, xyz, new_xyz, idx, sa.radius)


def _ref_inv_res(block, xyz, features):
    idx = _ref_ball(xyz, xyz, block.radius, block.num_neighbors)
    h = _ref_grouped(block.first, block.local, block.pooled, features, xyz, xyz, idx, block.radius)
    return block.act(features + block.pointwise(h))


def _ref_feature_propagation(fp, fine_xyz, fine_features, coarse_xyz, coarse_features):
    d, idx = _ref_knn(coarse_xyz, fine_xyz, fp.k)
    w = 1.0 / (d.sqrt() + 1e-8)
    w = w / w.sum(-1, keepdim=True)
    interp = (_ref_group(coarse_features, idx) * w.unsqueeze(-1)).sum(2)
    return fp.mlp(torch.cat([interp, fine_features], dim=-1))


def _ref_pointnext(net, xyz, features, plan=None):  # searches its own neighbours
    lead, N = xyz.shape[:-2], xyz.shape[-2]
    xyz = xyz.reshape(-1, N, 3)
    levels = [(xyz, net.stem(features.reshape(-1, N, net.in_dim)))]
    for sa, blocks in zip(net.down, net.blocks):
        p, f = _ref_set_abstraction(sa, *levels[-1])
        for block in blocks:
            f = _ref_inv_res(block, p, f)
        levels.append((p, f))
    p, f = levels[-1]
    for fp, (fine_p, fine_f) in zip(net.up, reversed(levels[:-1])):
        f = _ref_feature_propagation(fp, fine_p, fine_f, p, f)
        p = fine_p
    return net.head(f).reshape(*lead, N, -1)


def _ref_point_vote(head, fused, xyz, point_features, lang=None):
    h = head.point_proj(point_features.to(fused.dtype)) + head.fused_proj(fused).unsqueeze(-2)
    if head.film is not None:
        gamma, beta = head.film(lang.to(fused.dtype)).unsqueeze(-2).chunk(2, dim=-1)
        h = h * (1 + gamma) + beta
    out = head.mlp(h)
    weights = torch.softmax(out[..., 0], dim=-1).unsqueeze(-1)
    votes = xyz.to(fused.dtype) + head.max_offset * torch.tanh(out[..., 1:])
    pooled = (weights * torch.relu(h)).sum(dim=-2)
    return (weights * votes).sum(dim=-2), pooled, out[..., 0]


def _use_reference(monkeypatch):
    """Route PointNeXt, every SetAbstraction (also the fusion decoder's) and the point vote through the reference ops."""
    monkeypatch.setattr(pn.PointNeXt, "forward", _ref_pointnext)
    monkeypatch.setattr(pn.SetAbstraction, "forward", _ref_set_abstraction)
    monkeypatch.setattr(PointVoteTranslationHead, "forward", _ref_point_vote)


# ----------------------------------------------------------------------------- inputs
def _clouds(kind: str, B: int = 4, N: int = 256, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = 0.4 * torch.rand(B, N, 3, generator=g) - 0.2
    if kind == "grid":  # coordinates on a 1 cm grid: many equal distances (ties in FPS and kNN)
        xyz = (xyz * 100).round() / 100
    elif kind == "duplicates":  # the point sampler repeats pixels when a mask has fewer valid pixels than N
        xyz[:, N // 2:] = xyz[:, : N - N // 2]
    return xyz


# ----------------------------------------------------------------------------- properties
@pytest.mark.parametrize("kind", ["uniform", "grid", "duplicates"])
def test_fps_picks_the_reference_indices(kind):
    xyz = _clouds(kind, B=3, N=300)
    for m in (1, 75, 300):
        assert torch.equal(pn.farthest_point_sample(xyz, m), _ref_fps(xyz, m))
        assert torch.equal(pn._fps_torch(xyz, m), _ref_fps(xyz, m))


@pytest.mark.parametrize("kind", ["uniform", "grid", "duplicates"])
def test_smallest_k_equals_topk_including_ties(kind):
    xyz = _clouds(kind, B=4, N=256)
    d = pn._square_distances(xyz[:, :64], xyz)  # (4, 64, 256); transposed: the feature propagation's strided rows
    for values in (d, d.transpose(1, 2), d[:, :, :48], d[:, :, :48].transpose(1, 2)):
        for k in (1, 2, 3, 4, 8):
            v, i = pn.smallest_k(values, k)
            rv, ri = values.topk(k, dim=-1, largest=False, sorted=True)
            assert torch.equal(i, ri) and torch.equal(v, rv), (kind, tuple(values.shape), k)


def test_square_distances_are_the_reference_formula_bit_for_bit():
    xyz = _clouds("uniform", B=4, N=256)
    a, b = xyz[:, :64], xyz
    ref = (a.square().sum(-1, keepdim=True) + b.square().sum(-1).unsqueeze(1) - 2.0 * a @ b.transpose(1, 2)).clamp_min(0.0)
    assert torch.equal(pn._square_distances(a, b), ref)


@pytest.mark.parametrize("film_dim", [0, 6])
def test_point_vote_outputs_and_gradients_match_the_reference(film_dim, monkeypatch):
    torch.manual_seed(0)
    head = PointVoteTranslationHead(16, 8, 32, 0.05, film_dim)
    if head.film is not None:  # FiLM starts at zero: give it a non-trivial γ, β
        torch.nn.init.normal_(head.film.weight, std=0.3)
        torch.nn.init.normal_(head.film.bias, std=0.3)
    g = torch.Generator().manual_seed(4)
    inputs = (torch.randn(2, 3, 16, generator=g), torch.rand(2, 3, 40, 3, generator=g), torch.randn(2, 3, 40, 8, generator=g),
              torch.randn(2, 3, film_dim, generator=g) if film_dim else None)

    def run(dtype):
        head.to(dtype).zero_grad()
        xs = [x.detach().to(dtype).requires_grad_() if x is not None else None for x in inputs]
        outs = head(*xs)
        sum(o.square().sum() for o in outs).backward()
        grads = [p.grad.clone() for p in head.parameters()] + [x.grad for x in xs[:3]]
        assert all(g is not None for g in grads)
        return [o.detach() for o in outs], grads

    out32, _ = run(torch.float32)
    out64, grads64 = run(torch.float64)
    _use_reference(monkeypatch)
    ref32, _ = run(torch.float32)
    ref64, ref_grads64 = run(torch.float64)
    for a, b in zip(out32, ref32):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    for a, b in zip(out64 + grads64, ref64 + ref_grads64):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_square_distances_are_symmetric_bit_for_bit():
    xyz = _clouds("uniform", B=4, N=256)
    for a, b in [(xyz[:, :64], xyz), (xyz, xyz[:, :17]), (xyz, xyz)]:
        assert torch.equal(pn._square_distances(a, b), pn._square_distances(b, a).transpose(1, 2))


@pytest.mark.parametrize("pool_norm", ["before", "after"])
@pytest.mark.parametrize("kind", ["uniform", "grid", "duplicates"])
def test_pointnext_outputs_and_gradients_match_the_reference(kind, pool_norm, monkeypatch):
    cfg = make_config("tiny", **{"pointnext.pool_norm": pool_norm}).pointnext
    torch.manual_seed(0)
    net = pn.PointNeXt(cfg)
    xyz = _clouds(kind, B=4, N=256)
    feats = torch.cat([torch.rand(4, 256, 3, generator=torch.Generator().manual_seed(1)), xyz], -1)
    if kind == "duplicates":
        feats[:, 128:] = feats[:, :128]
    grad = torch.randn(4, 256, cfg.width, generator=torch.Generator().manual_seed(2))

    def run(dtype):
        net.to(dtype).zero_grad()
        out = net(xyz.to(dtype), feats.to(dtype))
        out.backward(grad.to(dtype))
        return out.detach(), [p.grad.clone() for p in net.parameters()]

    out, _ = run(torch.float32)
    out64, grads64 = run(torch.float64)
    _use_reference(monkeypatch)
    ref_out, _ = run(torch.float32)
    ref_out64, ref_grads64 = run(torch.float64)
    assert torch.equal(out, ref_out)  # same neighbours, same arithmetic in the forward
    assert torch.equal(out64, ref_out64)
    # backward: the scatter order and max's tie rule differ only in rounding (float32: ~1e-5 of the
    # gradient's scale, as large as float32's own error; float64 shows they are the same function)
    for g, r in zip(grads64, ref_grads64):
        torch.testing.assert_close(g, r, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("pool_norm", ["before", "after"])
def test_fusion_outputs_and_gradients_match_the_reference(pool_norm, monkeypatch):
    cfg = make_config("tiny", **{"fusion.pool_norm": pool_norm})
    torch.manual_seed(0)
    fusion = FusionDecoder(cfg.fusion, 24, cfg.pointnext.width, 32, 18)
    g = torch.Generator().manual_seed(3)
    xyz = _clouds("uniform", B=4, N=256)
    inputs = (xyz, torch.randn(4, 256, cfg.pointnext.width, generator=g), torch.randn(4, 32, generator=g),
              torch.randn(4, 18, generator=g), torch.randn(4, 256, 24, generator=g))

    def run(dtype):
        fusion.to(dtype).zero_grad()
        out = fusion(*(x.to(dtype) for x in inputs))
        out.square().sum().backward()
        return out.detach(), [p.grad.clone() for p in fusion.parameters()]

    out, _ = run(torch.float32)
    out64, grads64 = run(torch.float64)
    _use_reference(monkeypatch)
    ref_out, _ = run(torch.float32)
    ref_out64, ref_grads64 = run(torch.float64)
    # the language / proprio channels enter the first layer once per sample instead of as N concatenated copies:
    # the same neighbours and function, summed in another order (float32 within rounding, float64 to 1e-12)
    torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out64, ref_out64, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads64, ref_grads64):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


def _fixed_batch(cfg, B: int, seed: int = 0):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(cfg.env.bounds)
    n, T = cfg.pointnext.num_points, cfg.demos.action_seq_len
    centre = (lo + hi) / 2
    return TensorDict({
        K.POINTS: centre + 0.3 * (torch.rand(B, n, 3, generator=g) - 0.5), K.POINT_RGB: torch.rand(B, n, 3, generator=g),
        K.SEMANTIC_FEATURES: torch.randn(B, n, cfg.encoder.out_channels, generator=g),
        K.PROPRIO: torch.randn(B, 18, generator=g), K.LANG_EMB: torch.randn(B, cfg.features.language_embed_dim, generator=g),
        K.TARGET_TRANS: centre + 0.1 * torch.randn(B, 3, generator=g), K.TARGET_ROT: torch.randint(0, 72, (B, 3), generator=g),
        K.TARGET_OPEN: torch.randint(0, 2, (B,), generator=g), K.TARGET_COLLISION: torch.randint(0, 2, (B,), generator=g),
        K.ACTION_SEQ: torch.rand(B, T, 9, generator=g) * 2 - 1,
        "diffusion_noise": torch.randn(B, T, 9, generator=g), "diffusion_timestep": torch.randint(0, 100, (B,), generator=g),
    }, batch_size=[B])


@pytest.mark.parametrize("pool_norm", ["before", "after"])
def test_training_steps_reach_the_reference_losses_and_parameters(pool_norm, monkeypatch):
    cfg = make_config("tiny", **{"pointnext.num_points": 256, "fusion.sa_points": (32, 8), "pointnext.pool_norm": pool_norm,
                                 "fusion.pool_norm": pool_norm})
    batch = _fixed_batch(cfg, B=4)

    def train(dtype, steps: int = 4, reference: bool = False):
        torch.manual_seed(0)
        model = DNActModel(cfg)
        model.instruction_whitening.fit(batch[K.LANG_EMB])
        model.to(dtype)
        loss = DNActLoss(make_network(cfg, model), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion)
        # the reference: torch's for-loop Adam; training's own: make_optimizer (fused)
        opt = (torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay) if reference
               else make_optimizer(cfg, model.parameters()))
        data = batch.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)
        losses = [train_step(loss, opt, data.clone()) for _ in range(steps)]
        return losses, torch.cat([p.detach().reshape(-1) for p in model.parameters()])

    losses32, _ = train(torch.float32)
    losses64, params64 = train(torch.float64)
    _use_reference(monkeypatch)
    ref32, _ = train(torch.float32, reference=True)
    ref64, ref_params64 = train(torch.float64, reference=True)
    for a, b in zip(losses32, ref32):
        assert a.keys() == b.keys()
        if pool_norm == "before":  # float32 within rounding after 4 steps
            np.testing.assert_allclose([a[k] for k in a], [b[k] for k in a], rtol=1e-5)
        # with the norm after the max, max's tie rule (the first of a padded ball's repeated neighbours takes the
        # gradient, amax splits it: g/3 · 3 ≠ g in float32) seeds float32 differences that Adam's normalised steps
        # grow to ~1e-3 in 4 steps; float64 below shows the two compute the same function
    for a, b in zip(losses64, ref64):
        np.testing.assert_allclose([a[k] for k in a], [b[k] for k in a], rtol=1e-10)
    # float64: gradients agree to ~1e-14, far below Adam's eps, so the parameters agree to < 1e-6 · lr (the
    # largest gap, ~3e-7 · lr, is the vote score's bias: the softmax ignores it, so its exact gradient is zero and
    # Adam amplifies rounding noise; in float32 that noise is ~1e-9 and, of either sign, moves it by ±lr)
    torch.testing.assert_close(params64, ref_params64, rtol=0, atol=1e-6 * cfg.train.lr)
