"""The training curves draw every logged term and refuse a history without one."""
from __future__ import annotations

import pytest
from PIL import Image

from dnact_rl.plots import loss_curve_chart, pretrain_curves_chart


def test_loss_curve_chart_draws_every_term_and_refuses_an_empty_history(tmp_path):
    hist = [{"step": s, "loss_trans": 1.0 / s, "loss_diffusion": 0.5 / s, "lr": 1e-3} for s in (25, 50, 75)]
    png = loss_curve_chart(hist, tmp_path / "c.png", title="t")
    assert png.stat().st_size > 0
    with pytest.raises(ValueError, match="at least one"):
        loss_curve_chart([], tmp_path / "d.png")
    with pytest.raises(ValueError, match="loss_"):
        loss_curve_chart([{"step": 1, "lr": 1.0}], tmp_path / "e.png")


def test_pretrain_curves_chart_draws_loss_and_psnr(tmp_path):
    hist = [{"step": s, "train/loss": 1.0 / s, "train/loss_rgb": 0.6 / s, "train/loss_feature": 0.4 / s,
             "train/psnr": 10.0 + s} for s in (1, 2, 3)] + [{"step": 3, "eval/psnr": 12.0}]
    img = Image.open(pretrain_curves_chart(hist, tmp_path / "curves.png"))
    assert img.size[0] > 2 * img.size[1]  # two panels side by side
