"""What a user sees in MLflow's UI over this project's runs, rendered by headless Chromium.

``mlflow server`` (the installed MLflow) serves a small store made here with the project's tracking functions: two
pipeline parent runs, each with its headline (:func:`dnact_rl.evaluation.report.log_evaluation_headline`: the short
metrics, the description, the success chart at the top of its artifacts) and a nested stage run. The tests open the
pages :func:`dnact_rl.tracking.ui_url` links to and assert on what the browser rendered: the runs list shows the
pipeline runs and, sorted by ``success_final``, their success; a run's page shows its description and previews the
success chart (an ``<img>`` of the artifact, at the PNG's size); the compare view lists both runs with their
success. Screenshots go to ``tests/artifacts/mlflow-ui/`` (git-ignored).

The browser is Debian's ``chromium`` (``scripts/test.sh`` installs it with apt-get where it is missing), driven by
Playwright; the tests skip only where no Chromium is installed.
"""
from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from PIL import Image

from dnact_rl.evaluation.report import log_evaluation_headline, success_bar_chart
from dnact_rl.evaluation.results import EpisodeOutcome, EvalResult
from dnact_rl.tracking import MLflowTracker, ui_url

pytestmark = pytest.mark.browser

SCREENSHOTS = Path(__file__).resolve().parent / "artifacts" / "mlflow-ui"
TASK = "DNAct-TurnTap-v0"
#: run name -> success rate of its (made-up) evaluation
RUNS = {"pipeline-dnact": 0.8, "pipeline-lfs": 0.4}
#: how long a page may take to render on a busy 2-core machine (ms)
PAGE_TIMEOUT_MS = 60_000


def _chromium() -> str | None:
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)


def _result(rate: float, episodes: int = 5) -> EvalResult:
    eps = [EpisodeOutcome(TASK, 0, 0, e, 10_000 + e, e < round(rate * episodes), 2, 0, False) for e in range(episodes)]
    return EvalResult("test", (TASK,), (0,), eps)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Two pipeline runs with their headline and a nested stage run, tracked as the pipeline tracks them."""
    root = tmp_path_factory.mktemp("mlflow-ui")
    tracker = MLflowTracker(workdir=root, experiment="dnact")
    runs = {}
    for name, rate in RUNS.items():
        final = _result(rate)
        png = success_bar_chart({name: final}, root / name / "success_final.png")
        with tracker.parent_run(name, {"dnact.preset": "smoke"}) as run_id:
            with tracker.stage_run("evaluate"):
                tracker.log_metrics(final.metrics())
            log_evaluation_headline(tracker, name, final, final, wall_seconds=90, pictures=[png])
            tracker.log_metrics(final.metrics())
        runs[name] = run_id
    return {"root": root, "uri": tracker.tracking_uri, "experiment_id": tracker.experiment_id, "runs": runs,
            "png_size": Image.open(root / "pipeline-dnact" / "success_final.png").size}


@pytest.fixture(scope="module")
def server(store):
    """``mlflow server`` on a free port of 127.0.0.1 over the store; yields its base URL."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = (store["root"] / "server.log").open("w")
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}  # no job runner: nothing here runs jobs
    proc = subprocess.Popen([str(Path(sys.executable).with_name("mlflow")), "server", "--backend-store-uri", store["uri"],
                             "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"mlflow server did not come up on {base}:\n{(store['root'] / 'server.log').read_text()[-3000:]}")
            time.sleep(0.3)
        yield base
    finally:
        os.killpg(proc.pid, 15)  # the server and the uvicorn worker it started
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()
        log.close()


@pytest.fixture(scope="module")
def browser_context():
    """One headless Chromium context for the module (its HTTP cache keeps MLflow's scripts between pages)."""
    path = _chromium()
    if path is None:
        pytest.skip("no Chromium installed: scripts/test.sh installs Debian's chromium package (apt-get), which failed here")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=path, args=["--no-sandbox"])  # as root, Chromium needs --no-sandbox
        try:
            context = browser.new_context(viewport={"width": 1600, "height": 1000})
            context.set_default_timeout(PAGE_TIMEOUT_MS)
            yield context
        finally:
            browser.close()


@pytest.fixture
def page(browser_context, request):
    """A page; what it shows at the end of the test is saved as ``tests/artifacts/mlflow-ui/<test>.png``."""
    pg = browser_context.new_page()
    yield pg
    _snap(pg, request.node.name)
    pg.close()


def _close_assistant(page) -> None:
    """MLflow 3.18 opens its chat assistant beside the first page a browser shows; close it as a user would."""
    close = page.locator('[data-component-id="mlflow.assistant.chat_panel.close"]')
    if close.count():
        close.first.click()


def _snap(page, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)
    print(f"screenshot: {SCREENSHOTS / f'{name}.png'}")


def test_runs_list_shows_the_pipeline_runs_with_their_success(server, store, page):
    page.goto(ui_url(server, store["experiment_id"]))
    run_id = store["runs"]["pipeline-dnact"]
    row = page.locator(f'.ag-row[row-id="{run_id}"]')
    row.filter(has_text="pipeline-dnact").wait_for()
    assert page.get_by_text("Send your first trace").count() == 0  # the model-training workflow, not GenAI onboarding
    _close_assistant(page)
    page.get_by_role("button", name=re.compile(r"^Sort")).click()
    page.get_by_test_id("sort-select-success_final").click()  # sorting by a metric shows its column
    page.keyboard.press("Escape")
    cell = page.locator(f'.ag-row[row-id="{run_id}"] [col-id="metrics.`success_final`"]')
    cell.scroll_into_view_if_needed()
    assert cell.is_visible() and cell.inner_text().strip() == "0.8"
    other = page.locator(f'.ag-row[row-id="{store["runs"]["pipeline-lfs"]}"] [col-id="metrics.`success_final`"]')
    assert other.inner_text().strip() == "0.4"
    assert page.locator('.ag-header-cell[col-id="metrics.`success_final`"]').inner_text().strip() == "success_final"


def test_run_page_shows_the_description_and_previews_the_success_chart(server, store, page):
    page.goto(ui_url(server, store["experiment_id"], store["runs"]["pipeline-dnact"]))
    page.get_by_text("success 80.0 % [37.6, 96.4] final · 80.0 % best (5 test episodes); 1.5 min").wait_for()
    _close_assistant(page)
    _snap(page, "run_page_description")
    page.get_by_role("tab", name="Artifacts").click()
    page.get_by_text("success_final.png").first.click()
    img = page.locator('img[alt="success_final.png"]')
    img.wait_for()
    page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=img.element_handle())
    size = img.evaluate("img => [img.naturalWidth, img.naturalHeight]")
    assert tuple(size) == store["png_size"]  # the artifact itself, decoded by the browser


def _compare_values(page, metric: str) -> list[str]:
    """``metric``'s values in the compare view's metrics table, one per run, left to right. The table is two
    virtualised grids side by side: the metric names, and the values at the same height."""
    name = page.locator('[role="grid"] a', has_text=re.compile(rf"^{re.escape(metric)}$"))
    name.wait_for()
    return name.evaluate("""a => {
        const row = a.closest('[role="rowgroup"] > div'), names = row.closest('[role="grid"]');
        let box = names.parentElement;
        while (box && box.querySelectorAll('[role="grid"]').length < 2) box = box.parentElement;
        const values = Array.from(box.querySelectorAll('[role="grid"]')).find(g => g !== names);
        return Array.from(values.querySelectorAll('[role="rowgroup"] > div'))
            .filter(c => c.style.top === row.style.top)
            .sort((x, y) => parseFloat(x.style.left) - parseFloat(y.style.left))
            .map(c => c.innerText.trim());
    }""")


def test_compare_view_lists_both_runs_with_their_success(server, store, page):
    page.goto(ui_url(server, store["experiment_id"], compare=list(store["runs"].values())))
    page.get_by_text("Comparing 2 Runs").wait_for()
    names = page.locator("tr", has_text="Run Name:")
    assert re.findall(r"pipeline-\w+", names.inner_text()) == list(RUNS)
    assert _compare_values(page, "success_final") == [str(v) for v in RUNS.values()]
    assert _compare_values(page, "wall_minutes") == ["1.5", "1.5"]
