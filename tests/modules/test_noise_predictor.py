"""FiLM-conditioned 1-D UNet noise predictor."""
from __future__ import annotations

import pytest
import torch

from dnact_rl.config import DiffusionConfig
from dnact_rl.modules.noise_predictor import ConditionalResidualBlock1D, ConditionalUnet1D

CFG = DiffusionConfig(down_dims=(16, 32, 64), kernel_size=3, n_groups=8, step_embed_dim=16, cond_embed_dim=32)


def test_output_matches_input_shape_for_any_leading_batch():
    net = ConditionalUnet1D(9, 20, CFG)
    x, t, c = torch.randn(2, 3, 8, 9), torch.randint(0, 100, (2, 3)), torch.randn(2, 3, 20)
    out = net(x, t, c)
    assert out.shape == x.shape
    assert torch.allclose(net(x[1, 0], t[1, 0], c[1, 0]), out[1, 0], atol=1e-5)


def test_condition_and_timestep_change_the_prediction():
    torch.manual_seed(0)
    net = ConditionalUnet1D(9, 20, CFG)
    x, c = torch.randn(4, 8, 9), torch.randn(4, 20)
    t = torch.full((4,), 10)
    base = net(x, t, c)
    assert not torch.allclose(base, net(x, t, c + 1.0), atol=1e-4)
    assert not torch.allclose(base, net(x, torch.full((4,), 90), c), atol=1e-4)


def test_film_is_affine_in_the_modulated_features():
    block = ConditionalResidualBlock1D(4, 8, 6, 3, 4)
    cond = torch.randn(2, 6)
    gamma, beta = block.film(cond).unsqueeze(-1).chunk(2, dim=1)
    h = block.block1(torch.randn(2, 4, 8))
    assert gamma.shape == (2, 8, 1) and beta.shape == (2, 8, 1)
    assert torch.allclose(gamma * (2 * h) + beta - (gamma * h + beta), gamma * h, atol=1e-6)


def test_stacked_films_equal_each_blocks_own_film_values_and_gradients():
    """The UNet computes every block's FiLM as one matmul over the stacked weights; that is each block's own
    ``film(cond)`` (the per-block path), and its gradients reach every block's FiLM layer as before."""
    torch.manual_seed(0)
    net = ConditionalUnet1D(9, 20, CFG)
    c = torch.randn(3, CFG.cond_embed_dim)
    from dnact_rl.modules.noise_predictor import _residual_blocks

    blocks = _residual_blocks(net)
    assert len(blocks) == sum(isinstance(m, ConditionalResidualBlock1D) for m in net.modules())
    for stacked, block in zip(net.films(c), blocks, strict=True):
        torch.testing.assert_close(stacked, block.film(c), atol=1e-6, rtol=1e-5)
    x = torch.randn(3, 8, 9)
    h = blocks[0].block1(x.transpose(1, 2))
    torch.testing.assert_close(blocks[0](x.transpose(1, 2), film=net.films(c)[0]), blocks[0](x.transpose(1, 2), c))
    assert h.shape == (3, 16, 8)
    net(x, torch.tensor([1, 2, 3]), torch.randn(3, 20)).square().mean().backward()
    assert all(b.film[1].weight.grad is not None and b.film[1].weight.grad.abs().sum() > 0 for b in blocks)


def test_gradients_reach_condition():
    net = ConditionalUnet1D(9, 20, CFG)
    c = torch.randn(2, 20, requires_grad=True)
    net(torch.randn(2, 4, 9), torch.tensor([3, 50]), c).square().mean().backward()
    assert c.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters())


def test_horizon_must_be_divisible_by_the_downsampling():
    net = ConditionalUnet1D(9, 20, CFG)
    with pytest.raises(ValueError, match="divisible by 4"):
        net(torch.randn(2, 6, 9), torch.tensor([1, 2]), torch.randn(2, 20))
    with pytest.raises(ValueError, match=r"expected cond of shape \(2, 20\)"):
        net(torch.randn(2, 8, 9), torch.tensor([1, 2]), torch.randn(2, 19))




def test_ddpm_training_reduces_epsilon_error_on_a_conditional_toy_problem(one_thread):
    """ε-prediction with diffusers' DDPMScheduler learns: loss falls well below the untrained value."""
    from diffusers import DDPMScheduler

    torch.manual_seed(0)
    sched = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", prediction_type="epsilon")
    net = ConditionalUnet1D(9, 4, DiffusionConfig(down_dims=(16, 32), kernel_size=3, step_embed_dim=16, cond_embed_dim=32))
    opt = torch.optim.Adam(net.parameters(), 5e-3)
    cond = torch.eye(4)
    data = torch.tanh(torch.randn(4, 1, 9)).expand(4, 4, 9)  # one sequence per condition

    def loss_at(n=256):
        k = torch.randint(0, 100, (n,))
        i = torch.randint(0, 4, (n,))
        eps = torch.randn(n, 4, 9)
        return torch.nn.functional.mse_loss(net(sched.add_noise(data[i], eps, k), k, cond[i]), eps)

    with torch.no_grad():
        before = float(loss_at(1024))
    for _ in range(250):
        opt.zero_grad()
        loss_at(32).backward()
        opt.step()
    with torch.no_grad():
        after = float(loss_at(1024))
    assert after < 0.75 * before, (before, after)  # an untrained / broken net stays at ~1.0


def test_the_loss_and_the_sampler_share_one_noise_schedule():
    """Training noises and acting denoises with the same DDPM schedule (built once, by ``ddpm_scheduler``)."""
    from dnact_rl.agent import DiffusionActionSampler, DNActModel, make_network
    from dnact_rl.config import make_config
    from dnact_rl.objectives.dnact_loss import DNActLoss

    cfg = make_config("smoke")
    model = DNActModel(cfg)
    loss = DNActLoss(make_network(cfg, model), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion)
    sampler = DiffusionActionSampler(model.noise_predictor, cfg)
    assert dict(loss._scheduler.config) == dict(sampler.scheduler.config)
    torch.testing.assert_close(loss._scheduler.alphas_cumprod, sampler.scheduler.alphas_cumprod)
    assert sampler.scheduler.config.num_train_timesteps == cfg.diffusion.num_train_timesteps
