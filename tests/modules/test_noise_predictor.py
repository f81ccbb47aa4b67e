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


@pytest.mark.parametrize("transposed,kw", [
    (False, dict(kernel_size=3, padding=1)), (False, dict(kernel_size=5, padding=2)), (False, dict(kernel_size=1)),
    (False, dict(kernel_size=3, stride=2, padding=1)), (True, dict(kernel_size=4, stride=2, padding=1)),
])
@pytest.mark.parametrize("length", [1, 2, 4, 8])
def test_short_convolutions_as_one_dense_matmul_equal_torchs_values_and_gradients(transposed, kw, length):
    from torch import nn

    from dnact_rl.modules.noise_predictor import ShortConv1d, ShortConvTranspose1d

    torch.manual_seed(length)
    short = (ShortConvTranspose1d if transposed else ShortConv1d)(6, 5, **kw).double()
    ref = (nn.ConvTranspose1d if transposed else nn.Conv1d)(6, 5, **kw).double()
    ref.load_state_dict(short.state_dict())  # the same parameters under the same names
    x = torch.randn(3, 6, length, dtype=torch.float64, requires_grad=True)
    y, y_ref = short(x), ref(x)
    assert y.shape == y_ref.shape
    torch.testing.assert_close(y, y_ref, rtol=0, atol=1e-12)
    g = torch.autograd.grad(y.square().sum(), [x, short.weight, short.bias])
    g_ref = torch.autograd.grad(y_ref.square().sum(), [x, ref.weight, ref.bias])
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_short_convolutions_fall_back_to_torchs_beyond_the_dense_size(monkeypatch):
    from dnact_rl.modules import noise_predictor

    conv = noise_predictor.ShortConv1d(4, 4, 3, padding=1)
    calls = []
    monkeypatch.setattr(noise_predictor.ShortConv1d, "_dense_forward", lambda self, x, t: calls.append(t) or torch.zeros(()))
    conv(torch.randn(2, 4, 8))
    assert len(calls) == 1
    monkeypatch.setattr(noise_predictor, "DENSE_CONV_MAX_ENTRIES", 4 * 4 * 8 * 8 - 1)
    assert conv(torch.randn(2, 4, 8)).shape == (2, 4, 8) and len(calls) == 1  # torch's convolution ran
    monkeypatch.setattr(noise_predictor, "DENSE_CONV", False)
    monkeypatch.setattr(noise_predictor, "DENSE_CONV_MAX_ENTRIES", 1 << 20)
    assert conv(torch.randn(2, 4, 2)).shape == (2, 4, 2) and len(calls) == 1


def test_float32_precision_runs_outside_autocast_and_equals_the_plain_forward():
    """``diffusion.precision="fp32"``: under a bf16 autocast the prediction is the float32 one, to the bit; "auto"
    follows the autocast (bf16 matmuls, a different prediction)."""
    from dataclasses import replace

    torch.manual_seed(0)
    cfg = DiffusionConfig(down_dims=(16, 32), kernel_size=3, step_embed_dim=16, cond_embed_dim=32)
    net32 = ConditionalUnet1D(9, 24, replace(cfg, precision="fp32"))
    auto = ConditionalUnet1D(9, 24, cfg)
    auto.load_state_dict(net32.state_dict())
    x, t, c = torch.randn(3, 4, 9), torch.randint(0, 100, (3,)), torch.randn(3, 24)
    plain = net32(x, t, c)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y32 = net32(x, t, c.bfloat16())
        y_auto = auto(x, t, c)
    assert y32.dtype == torch.float32 and torch.equal(y32, net32(x, t, c.bfloat16().float()))
    assert torch.allclose(plain, y32, atol=1e-2)  # only the condition's bf16 rounding differs
    assert not torch.equal(y_auto.float(), plain)


def test_short_convolutions_run_torchs_convolution_under_autocast(monkeypatch):
    from dnact_rl.modules import noise_predictor

    conv = noise_predictor.ShortConv1d(4, 4, 3, padding=1)
    calls = []
    monkeypatch.setattr(noise_predictor.ShortConv1d, "_dense_forward", lambda self, x, t: calls.append(t) or torch.zeros(()))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert conv(torch.randn(2, 4, 2)).dtype == torch.bfloat16
    assert not calls
