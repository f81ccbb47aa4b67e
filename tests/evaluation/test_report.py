"""Reports: tables round trip, every picture is written and decodes to the expected kind of image,
and ``write_report`` writes, charts and logs each table."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from dnact_rl.config import make_config
from dnact_rl.evaluation import OraclePolicy, RandomKeyframePolicy
from dnact_rl.evaluation.report import (
    HEADLINE,
    format_results_markdown,
    headline_metrics,
    log_evaluation_headline,
    save_frame_strip,
    save_gif,
    success_bar_chart,
    validation_curve_chart,
    write_report,
    write_results,
)
from dnact_rl.evaluation.results import EpisodeOutcome, EvalResult
from dnact_rl.tracking import MemoryLogger
from toy_suite import evaluate_toy


def test_results_tables_round_trip(tmp_path):
    a = evaluate_toy(OraclePolicy())
    b = evaluate_toy(RandomKeyframePolicy(make_config("smoke").env.bounds))
    paths = write_results({"oracle": a, "random": b}, tmp_path, title="toy")
    md = paths["md"].read_text()
    assert "| Toy-ReachA-v0 | 100.0 ± 0.0 [" in md and "| **Average** |" in md and "random" in md
    rows = paths["csv"].read_text().splitlines()
    assert rows[0].startswith("method,task,variation,mean,std")
    assert sum(1 for r in rows if r.startswith("oracle,Toy-ReachB-v0,")) == 1 + 3  # task row + 3 variations
    doc = json.loads(paths["json"].read_text())
    back = EvalResult.from_dict(doc["results"]["oracle"])
    assert back.metrics() == a.metrics()
    assert format_results_markdown({"oracle": a}).count("\n|") >= 3


def _result(rates: dict[str, float], seeds=(0, 1), n=10) -> EvalResult:
    eps = []
    for t, r in rates.items():
        for s in seeds:
            for e in range(n):
                ok = e < round(r * n)
                eps.append(EpisodeOutcome(t, 0, s, e, 10_000 + 1000 * s + e, ok, 2, 0, not ok))
    return EvalResult("test", tuple(rates), tuple(seeds), eps)


def test_the_table_names_each_columns_seeds_when_they_differ():
    same = format_results_markdown({"dnact": _result({"T-v0": 0.5}, seeds=(2,)), "lfs": _result({"T-v0": 0.4}, seeds=(2,))})
    assert "mean ± std over seeds [2] [" in same
    mixed = format_results_markdown({"dnact": _result({"T-v0": 0.5}, seeds=(2,)),
                                     "no-diffusion": _result({"T-v0": 0.4}, seeds=(1,))})
    assert "over seeds per method {'dnact': [2], 'no-diffusion': [1]}" in mixed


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


def test_write_report_writes_charts_and_logs_every_table(tmp_path):
    res = {"final": ({"m": _result({"DNAct-SlideBlock-v0": 0.5})}, "final"),
           "best": ({"m (best)": _result({"DNAct-SlideBlock-v0": 0.7})}, "best")}
    logger = MemoryLogger()
    files = write_report(res, tmp_path, extra={"note": 1}, logger=logger)
    assert set(files) == {"final", "best"}
    for kind, paths in files.items():
        assert paths["json"] == tmp_path / kind / "results.json" and paths["png"] == tmp_path / f"success_{kind}.png"
        doc = json.loads(paths["json"].read_text())
        assert doc["note"] == 1 and doc["title"] == kind
        assert Image.open(paths["png"]).size[0] > 100
    logged = {(p.name, a) for p, a in logger.artifacts}
    assert logged == {(f"results.{e}", f"results/{k}") for k in files for e in ("md", "csv", "json")} | \
        {(f"success_{k}.png", "plots") for k in files}


def test_headline_has_the_short_metrics_a_description_and_top_level_pictures(tmp_path):
    final, best = _result({"DNAct-SlideBlock-v0": 0.8, "DNAct-PutInSafe-v0": 0.3}), _result({"DNAct-SlideBlock-v0": 0.9})
    gen = _result({"DNAct-PutInSafeDistractor-v0": 0.2})
    assert headline_metrics(final) == {"success_final": pytest.approx(0.55)}
    m = headline_metrics(final, best, gen, wall_seconds=90)
    assert tuple(m) == HEADLINE and m["success_best"] == pytest.approx(0.9) and m["wall_minutes"] == 1.5
    assert m["success_final"] == final.metrics()["success/mean"] and m["generalization"] == pytest.approx(0.2)
    png = success_bar_chart({"dnact": final}, tmp_path / "success_final.png")
    logger = MemoryLogger()
    log_evaluation_headline(logger, "pipeline-dnact", final, best, gen, wall_seconds=90, pictures=[png])
    assert logger.metrics == [(None, m)] and logger.artifacts == [(png, None)]  # the run's top level
    first, rest = logger.note.split("\n", 1)
    assert first == ("**pipeline-dnact**: success 55.0 % [39.8, 69.3] final · 90.0 % best · 20.0 % generalization "
                     "(40 test episodes); 1.5 min")
    assert "| DNAct-PutInSafe-v0 | 30.0 ± 0.0 [" in rest  # the final checkpoints' table
