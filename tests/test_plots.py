"""PNG/GIF pictures: they are written, decode to images of the expected kind, and reject bad input."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dnact_rl.evaluate import EpisodeOutcome, EvalResult
from dnact_rl.plots import save_frame_strip, save_gif, success_bar_chart, validation_curve_chart


def _result(rates: dict[str, float], seeds=(0, 1), n=10) -> EvalResult:
    eps = []
    for t, r in rates.items():
        for s in seeds:
            for e in range(n):
                ok = e < round(r * n)
                eps.append(EpisodeOutcome(t, 0, s, e, 10_000 + 1000 * s + e, ok, 2, 0, not ok))
    return EvalResult("test", tuple(rates), tuple(seeds), eps)


def test_success_bar_chart_draws_one_bar_group_per_task(tmp_path):
    res = {"dnact": _result({"DNAct-SlideBlock-v0": 0.8, "DNAct-PutInSafe-v0": 0.3}),
           "lfs": _result({"DNAct-SlideBlock-v0": 0.4, "DNAct-PutInSafe-v0": 0.0})}
    p = success_bar_chart(res, tmp_path / "bars.png")
    img = np.asarray(Image.open(p).convert("RGB"))
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    # two methods' colours (matplotlib C0 blue, C1 orange) both appear
    blue = ((img[..., 0] < 60) & (img[..., 2] > 150)).sum()
    orange = ((img[..., 0] > 220) & (img[..., 1] > 100) & (img[..., 1] < 160) & (img[..., 2] < 60)).sum()
    assert blue > 100 and orange > 100
    with pytest.raises(ValueError, match="at least one"):
        success_bar_chart({}, tmp_path / "none.png")


def test_frame_strip_and_gif_hold_the_frames(tmp_path):
    frames = [np.full((16, 16, 3), 20 * i, dtype=np.uint8) for i in range(5)]
    png = save_frame_strip(frames, tmp_path / "strip.png", title="ep")
    assert Image.open(png).size[0] > Image.open(png).size[1]  # a horizontal strip
    gif = Image.open(save_gif(frames, tmp_path / "roll.gif"))
    assert gif.n_frames == 5
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        save_gif([np.zeros((4, 4))], tmp_path / "bad.gif")


def test_validation_curve_chart_is_written(tmp_path):
    p = validation_curve_chart({"dnact/seed0": [(100, 0.2), (200, 0.6), (300, 0.4)]}, tmp_path / "v.png",
                               best={"dnact/seed0": 200})
    assert Image.open(p).size[0] > 100


def test_loss_curve_chart_draws_every_term_and_refuses_an_empty_history(tmp_path):
    from dnact_rl.plots import loss_curve_chart

    hist = [{"step": s, "loss_trans": 1.0 / s, "loss_diffusion": 0.5 / s, "lr": 1e-3} for s in (25, 50, 75)]
    png = loss_curve_chart(hist, tmp_path / "c.png", title="t")
    assert png.stat().st_size > 0
    with pytest.raises(ValueError, match="at least one"):
        loss_curve_chart([], tmp_path / "d.png")
    with pytest.raises(ValueError, match="loss_"):
        loss_curve_chart([{"step": 1, "lr": 1.0}], tmp_path / "e.png")
