"""PointNeXt and its pure-PyTorch point operations (FPS, ball query, grouping, SA, FP)."""
from __future__ import annotations

import pytest
import torch

from dnact_rl.config import PointNeXtConfig
from dnact_rl.modules.pointnext import (FeaturePropagation, InvResMLP, PointNeXt, SetAbstraction, ball_query, num_parameters,
                                        farthest_point_sample, group, knn)


def _brute_fps(xyz: torch.Tensor, m: int) -> list[int]:
    chosen = [0]
    d = ((xyz - xyz[0]) ** 2).sum(-1)
    for _ in range(m - 1):
        i = int(d.argmax())
        chosen.append(i)
        d = torch.minimum(d, ((xyz - xyz[i]) ** 2).sum(-1))
    return chosen


def test_fps_matches_brute_force_and_spreads_points():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 200, 3, generator=g)
    idx = farthest_point_sample(xyz, 20)
    assert idx.shape == (2, 20) and idx.dtype == torch.int64
    for b in range(2):
        assert idx[b].tolist() == _brute_fps(xyz[b], 20)
        assert len(set(idx[b].tolist())) == 20
    # FPS centroids are farther apart than a random subset of the same size
    sel = xyz[0, idx[0]]
    rnd = xyz[0, :20]
    assert torch.pdist(sel).min() > torch.pdist(rnd).min()


def test_knn_and_ball_query_agree_with_brute_force():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(1, 100, 3, generator=g)
    q = torch.rand(1, 7, 3, generator=g)
    d, idx = knn(xyz, q, 5)
    ref = torch.cdist(q, xyz) ** 2
    ref_v, ref_i = ref.topk(5, largest=False)
    assert torch.equal(idx, ref_i)
    assert torch.allclose(d, ref_v, atol=1e-5)
    r = 0.2
    ball = ball_query(xyz, q, r, 5)
    for m in range(7):
        for j in range(5):
            i = int(ball[0, m, j])
            inside = float(ref[0, m, i]) <= r * r + 1e-6
            assert inside or i == int(ref_i[0, m, 0]), "out-of-ball neighbours must be replaced by the nearest point"


def test_ball_query_chunks_give_same_result(monkeypatch):
    import dnact_rl.modules.pointnext as pn

    xyz = torch.rand(2, 300, 3, generator=torch.Generator().manual_seed(2))
    full = ball_query(xyz, xyz[:, :50], 0.15, 8)
    monkeypatch.setattr(pn, "_CHUNK_ELEMENTS", 600)  # forces chunks of one row
    assert torch.equal(ball_query(xyz, xyz[:, :50], 0.15, 8), full)


def test_group_gathers_neighbour_features():
    f = torch.arange(2 * 5 * 2, dtype=torch.float32).view(2, 5, 2)
    idx = torch.tensor([[[4, 0]], [[1, 1]]])
    out = group(f, idx)
    assert out.shape == (2, 1, 2, 2)
    assert torch.equal(out[0, 0, 0], f[0, 4]) and torch.equal(out[1, 0, 1], f[1, 1])


def test_set_abstraction_and_feature_propagation_shapes():
    xyz, f = torch.rand(3, 64, 3), torch.randn(3, 64, 8)
    sa = SetAbstraction(8, 16, 0.3, 8, stride=4)
    p, h = sa(xyz, f)
    assert p.shape == (3, 16, 3) and h.shape == (3, 16, 16)
    # centroids are input points
    assert all(any(torch.allclose(c, x) for x in xyz[0]) for c in p[0])
    assert InvResMLP(16, 0.3, 8)(p, h).shape == (3, 16, 16)
    fp = FeaturePropagation(16, 8, 12)
    assert fp(xyz, f, p, h).shape == (3, 64, 12)


def test_pointnext_output_shape_any_leading_batch_and_per_sample_independence():
    cfg = PointNeXtConfig(num_points=128, width=8, num_stages=2, stride=4, radius=0.1, num_neighbors=8)
    net = PointNeXt(cfg, in_dim=6)
    xyz, f = torch.rand(2, 3, 128, 3), torch.rand(2, 3, 128, 6)
    out = net(xyz, f)
    assert out.shape == (2, 3, 128, 8)
    # unbatched input and each sample alone give the same result as the batch (LayerNorm, no batch statistics)
    assert torch.allclose(net(xyz[1, 2], f[1, 2]), out[1, 2], atol=1e-5)


def test_pointnext_gradients_reach_every_parameter():
    cfg = PointNeXtConfig(num_points=64, width=8, num_stages=2, stride=4, radius=0.2, num_neighbors=8)
    net = PointNeXt(cfg)
    # points dense enough that every ball has neighbours besides its centre (else the xyz offsets get no gradient)
    net(0.3 * torch.rand(2, 64, 3), torch.rand(2, 64, 6)).square().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_pointnext_rejects_bad_shapes():
    net = PointNeXt(PointNeXtConfig(num_points=64, width=8, num_stages=1))
    with pytest.raises(ValueError, match=r"expected features of shape"):
        net(torch.rand(2, 64, 3), torch.rand(2, 64, 5))
    with pytest.raises(ValueError, match=r"expected xyz of shape \(B, N, 3\)"):
        farthest_point_sample(torch.rand(64, 6), 4)


def test_forward_with_its_plan_equals_forward_searching_neighbours():
    """PointNeXt.plan is every neighbour index the forward uses: given it, the same output and gradients."""
    cfg = PointNeXtConfig(num_points=128, width=8, num_stages=2, stride=4, radius=0.1, num_neighbors=6, blocks_per_stage=2)
    net = PointNeXt(cfg, in_dim=6)
    xyz = torch.rand(2, 3, 128, 3) * 0.4  # leading shape (2, 3)
    feats = torch.rand(2, 3, 128, 6, requires_grad=True)
    plan = net.plan(xyz.reshape(6, 128, 3))
    assert plan["pn0_centres"].shape == (6, 32) and plan["pn0_ball"].shape == (6, 32, 6)
    assert plan["pn1_block1"].shape == (6, 8, 6) and plan["pn0_up_idx"].shape == (6, 128, 3)
    lead_plan = {k: v.reshape(2, 3, *v.shape[1:]) for k, v in plan.items()}
    a = net(xyz, feats, lead_plan)
    ga, = torch.autograd.grad(a.square().sum(), feats)
    b = net(xyz, feats)
    gb, = torch.autograd.grad(b.square().sum(), feats)
    assert torch.equal(a, b) and torch.equal(ga, gb)


def test_pool_norm_after_moves_the_last_norm_behind_the_max_and_keeps_the_parameters():
    """``pool_norm="after"``: the ball's last LayerNorm → ReLU run on the pooled (B, M, C) rows; the same parameters
    (so the same count), another function; "before" keeps PointNeXt's order and the old state-dict names."""
    from dnact_rl.modules.pointnext import grouped_mlp

    first, grouped, pooled = grouped_mlp(8, 16, 2, "before")
    assert isinstance(pooled, torch.nn.Identity)
    assert [type(m).__name__ for m in grouped] == ["LayerNorm", "ReLU", "Linear", "LayerNorm", "ReLU"]  # as stored
    first, grouped, pooled = grouped_mlp(8, 16, 2, "after")
    assert [type(m).__name__ for m in grouped] == ["LayerNorm", "ReLU", "Linear"]
    assert [type(m).__name__ for m in pooled] == ["LayerNorm", "ReLU"]
    with pytest.raises(ValueError, match="pool_norm"):
        grouped_mlp(8, 16, 1, "between")

    cfg = PointNeXtConfig(num_points=64, width=8, num_stages=2, stride=4, radius=0.2, num_neighbors=8)
    before = PointNeXt(cfg)
    after = PointNeXt(PointNeXtConfig(**{**cfg.to_dict(), "pool_norm": "after"}))
    assert num_parameters(before) == num_parameters(after)
    def moved(name: str) -> str:  # the set abstractions' and blocks' one LayerNorm now sits behind the max
        return name.replace(".mlp.0.", ".pooled.0.").replace(".local.0.", ".pooled.0.") if name.startswith(("down.", "blocks.")) else name

    after.load_state_dict({moved(k): v for k, v in before.state_dict().items()})
    xyz, f = 0.3 * torch.rand(2, 64, 3), torch.rand(2, 64, 6)
    a, b = before(xyz, f), after(xyz, f)
    assert a.shape == b.shape and not torch.allclose(a, b)  # LayerNorm does not commute with the max
    b.square().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in after.parameters())
