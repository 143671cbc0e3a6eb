"""report.html and index.html: structure (a parser), pictures, and a real browser (Chromium)."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from jacreg.errors import OutputExistsError
from jacreg.report.index_page import write_index
from jacreg.report.page import METRIC_DESCRIPTIONS
from jacreg.report.run_page import try_write_run_report, write_outline, write_run_report

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "32" / "phantom_rot10"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: The run and sweep fixtures take 3-5 s each (a real run with every picture, a real sweep).
SLOW_FIXTURE = pytest.mark.slow
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source",
        "track", "wbr"}


class _Checker(HTMLParser):
    """Collects every unclosed or mismatched tag and every <img> src / <a> href."""

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.problems: list[str] = []
        self.images: list[str] = []
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        if tag == "img":
            self.images.append(attributes.get("src", ""))
        if tag == "a":
            self.links.append(attributes.get("href", ""))
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.problems.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
            return
        self.stack.pop()


def _check_page(page: Path) -> _Checker:
    """Parse ``page``: every tag closes in order, every picture and link exists beside it."""
    text = page.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>")
    checker = _Checker()
    checker.feed(text)
    checker.close()
    assert checker.problems == []
    assert checker.stack == []
    for target in checker.images + checker.links:
        assert "://" not in target, f"{target} is not a relative path"
        assert (page.parent / target).is_file(), f"{target} is missing"
    return checker


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory) -> Path:
    """A run of the 32 px sample with a ground truth, pictures 'all', its report written."""
    import jacreg

    folder = tmp_path_factory.mktemp("report") / "run"
    config = {"reference": str(SAMPLE / "reference.png"),
              "matching": str(SAMPLE / "matching.png"),
              "ground_truth": str(SAMPLE / "field.npy"), "mode": "global",
              "multiscale": {"enabled": False}, "stop": {"max_iterations": 20}}
    path = folder.parent / "run.yaml"
    path.write_text(yaml.safe_dump(config), encoding="utf-8")
    jacreg.run_experiment(path, folder, progress=False)
    write_run_report(folder)
    return folder


@pytest.fixture(scope="module")
def sweep_folder(tmp_path_factory) -> Path:
    """A 2-point sweep with one failing point, each run's report and the index written."""
    from jacreg.sweep import run_sweep

    base = tmp_path_factory.mktemp("sweep")
    config = {"reference": str(SAMPLE / "reference.png"),
              "matching": str(SAMPLE / "matching.png"),
              "multiscale": {"enabled": False}, "output": {"pictures": "basic"},
              "sweep": {"stop.max_iterations": [3, 6, -1]}}
    path = base / "sweep.yaml"
    path.write_text(yaml.safe_dump(config), encoding="utf-8")
    result = run_sweep(path, base / "out", jobs=1, progress=False)
    for run_id in result.ran:
        write_run_report(base / "out" / run_id)
    write_index(base / "out")
    return base / "out"


@SLOW_FIXTURE
def test_run_report_is_well_formed_and_complete(run_folder):
    checker = _check_page(run_folder / "report.html")
    text = (run_folder / "report.html").read_text(encoding="utf-8")
    metrics = json.loads((run_folder / "metrics.json").read_text(encoding="utf-8"))
    for key in metrics:
        assert f"<th>{key}</th>" in text
    for cycle in metrics["cycles"]:
        assert cycle["stop_reason"] in text
    for name in ("reference.png", "warped.png", "outline.png", "epe.png", "grid.png",
                 "field.png", "map_jacobian.png", "sad.png"):
        assert name in checker.images
    assert "<script>" in text and "http" not in text.split("<body>")[1].split("run.log")[0]


@SLOW_FIXTURE
def test_every_metric_key_has_a_meaning(run_folder):
    metrics = json.loads((run_folder / "metrics.json").read_text(encoding="utf-8"))
    assert set(metrics) <= set(METRIC_DESCRIPTIONS)


@SLOW_FIXTURE
def test_outline_marks_the_reference_edges(run_folder):
    outline = cv2.imread(str(run_folder / "outline.png"))
    warped = cv2.imread(str(run_folder / "warped.png"), cv2.IMREAD_GRAYSCALE)
    factor = outline.shape[0] // warped.shape[0]
    assert factor * warped.shape[0] >= 256 and outline.shape[:2] == (
        warped.shape[0] * factor, warped.shape[1] * factor)
    amber = np.all(outline == (0, 215, 255), axis=-1)
    # the phantom's edges: a few percent of the pixels, not none and not everything
    assert 0.01 < amber.mean() < 0.3
    # off the edges the picture is the warped image enlarged with square pixels
    enlarged = np.kron(warped, np.ones((factor, factor), dtype=np.uint8))
    assert np.array_equal(outline[~amber][:, 0], enlarged[~amber])


@SLOW_FIXTURE
def test_epe_map_matches_the_metric(run_folder):
    nodes = np.load(run_folder / "nodes.npz")
    truth = np.load(SAMPLE / "field.npy")
    error = np.hypot(*np.moveaxis(nodes["field"] - truth, -1, 0))
    text = (run_folder / "report.html").read_text(encoding="utf-8")
    assert f"0 to {error.max():.3g} px" in text
    epe = cv2.imread(str(run_folder / "epe.png"))
    assert epe.shape[0] >= 256


def test_report_leaves_out_what_the_folder_lacks(tmp_path):
    folder = tmp_path / "bare"
    folder.mkdir()
    (folder / ".jacreg").write_text('{"kind": "run"}', encoding="utf-8")
    image = np.zeros((16, 16), np.uint8)
    image[4:12, 4:12] = 200
    cv2.imwrite(str(folder / "reference.png"), image)
    cv2.imwrite(str(folder / "warped.png"), image)
    (folder / "metrics.json").write_text('{"epe_mean": 1.0}', encoding="utf-8")
    (folder / "sad.csv").write_text("cycle,sad\n0,4.0\n0,3.0\n1,2.5\n", encoding="utf-8")
    checker = _check_page(write_run_report(folder))
    assert set(checker.images) == {"reference.png", "warped.png", "outline.png"}
    text = (folder / "report.html").read_text("utf-8")
    assert "no ground truth in config.yaml" in text
    # without sad.png the inline curve of sad.csv: 3 points, top 4 and bottom 2.5
    assert text.count("<polyline") == 1 and "4 (top) to 2.5 (bottom)" in text


def test_large_pictures_get_a_display_copy(tmp_path):
    folder = tmp_path / "large"
    folder.mkdir()
    (folder / ".jacreg").write_text('{"kind": "run"}', encoding="utf-8")
    image = (np.arange(2000 * 1700) % 251).astype(np.uint8).reshape(1700, 2000)
    cv2.imwrite(str(folder / "reference.png"), image)
    checker = _check_page(write_run_report(folder))
    assert "reference_display.png" in checker.images and "reference.png" in checker.links
    shown = cv2.imread(str(folder / "reference_display.png"), cv2.IMREAD_GRAYSCALE)
    assert shown.shape == (870, 1024)
    # averaged down: the mean grey survives (a nearest-neighbour pick would not promise it)
    assert abs(float(shown.mean()) - float(image.mean())) < 1.0


def test_never_replaces_a_page_it_did_not_write(tmp_path):
    (tmp_path / "report.html").write_text("mine", encoding="utf-8")
    with pytest.raises(OutputExistsError, match="never replaces"):
        write_run_report(tmp_path)
    assert (tmp_path / "report.html").read_text(encoding="utf-8") == "mine"
    assert try_write_run_report(tmp_path).startswith("report.html skipped: OutputExistsError")


def test_outline_needs_both_images(tmp_path):
    cv2.imwrite(str(tmp_path / "reference.png"), np.zeros((8, 8), np.uint8))
    assert write_outline(tmp_path) is None


@SLOW_FIXTURE
def test_index_lists_every_point_and_marks_failures(sweep_folder):
    checker = _check_page(sweep_folder / "index.html")
    text = (sweep_folder / "index.html").read_text(encoding="utf-8")
    assert text.count('<tr class="failed">') == 1
    assert "greater than or equal to 1" in text
    runs = sorted(p.name for p in sweep_folder.iterdir() if (p / "metrics.json").is_file())
    assert sorted(link.split("/")[0] for link in checker.links) == runs
    assert {"montage.png", "montage_grid.png"} <= set(checker.images)


# ---------------------------------------------------------------------------
# a real browser


class _Browser:
    """Headless Chromium driven over the DevTools protocol on a pipe (no extra package)."""

    def __init__(self, user_data: Path) -> None:
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def _fds() -> None:  # Chromium reads commands on fd 3 and answers on fd 4
            commands, answers = os.dup(to_child_r), os.dup(from_child_w)  # above 3 and 4
            os.dup2(commands, 3)
            os.dup2(answers, 4)

        self.process = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", f"--user-data-dir={user_data}",
             "--remote-debugging-pipe", "--window-size=1200,2000", "about:blank"],
            preexec_fn=_fds, close_fds=False,  # keeps 3 and 4 (pass_fds keeps numbers)
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_child_r)
        os.close(from_child_w)
        self._buffer = b""
        self._next = 0
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target,
                                 flatten=True)["sessionId"]

    def call(self, method: str, session: str | None = None, **params):
        self._next += 1
        message = {"id": self._next, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._to_child, json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                chunk = os.read(self._from_child, 1 << 16)
                assert chunk, "Chromium closed the pipe"
                self._buffer += chunk
            raw, self._buffer = self._buffer.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._next:
                assert "error" not in reply, reply
                return reply["result"]

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", self.session, expression=expression,
                           returnByValue=True)
        return result["result"].get("value")

    def open(self, page: Path) -> None:
        """Load ``page`` from the file system and wait until its images are decoded."""
        self.call("Page.navigate", self.session, url=page.resolve().as_uri())
        deadline = time.monotonic() + 30
        done = ("document.readyState === 'complete' && "
                "Array.from(document.images).every(i => i.complete)")
        while not self.evaluate(done):
            assert time.monotonic() < deadline, f"{page} did not load"
            time.sleep(0.05)

    def screenshot(self, path: Path) -> None:
        self.call("Emulation.setDeviceMetricsOverride", self.session, width=1200,
                  height=2000, deviceScaleFactor=1, mobile=False)
        data = self.call("Page.captureScreenshot", self.session, format="png")["data"]
        path.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except (AssertionError, OSError):
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        os.close(self._to_child)
        os.close(self._from_child)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("no chromium binary on PATH (apt-get install chromium; .ci/run does)")
    instance = _Browser(tmp_path_factory.mktemp("chromium-profile"))
    yield instance
    instance.close()


BROKEN = "Array.from(document.images).filter(i => !(i.naturalWidth > 0)).map(i => i.src)"


@SLOW_FIXTURE
def test_browser_renders_the_run_report(browser, run_folder, tmp_path):
    browser.open(run_folder / "report.html")
    assert browser.evaluate("document.images.length") >= 10
    assert browser.evaluate(BROKEN) == []
    # the flicker runs, and a click holds it
    box = "document.querySelector('.flicker')"
    assert browser.evaluate(f"getComputedStyle({box}.querySelector('img.top'))"
                            ".animationName") == "flick"
    browser.evaluate(f"{box}.click()")
    assert browser.evaluate(f"getComputedStyle({box}.querySelector('img.top'))"
                            ".animationPlayState") == "paused"
    shot = tmp_path / "report.png"
    browser.screenshot(shot)
    picture = cv2.imread(str(shot))
    assert picture.shape[:2] == (2000, 1200)
    assert picture.std() > 10  # a page with pictures, not a blank one


@SLOW_FIXTURE
def test_browser_sorts_the_index_on_a_click(browser, sweep_folder, tmp_path):
    browser.open(sweep_folder / "index.html")
    assert browser.evaluate(BROKEN) == []
    column = browser.evaluate("Array.from(document.querySelectorAll('table.summary th'))"
                              ".map(h => h.textContent).indexOf('stop.max_iterations')")
    assert column >= 0
    values = (f"Array.from(document.querySelectorAll('table.summary tbody tr'))"
              f".map(r => r.cells[{column}].textContent)")
    head = f"document.querySelectorAll('table.summary th')[{column}]"
    browser.evaluate(f"{head}.click()")
    assert browser.evaluate(values) == ["-1", "3", "6"]
    browser.evaluate(f"{head}.click()")
    assert browser.evaluate(values) == ["6", "3", "-1"]
    browser.screenshot(tmp_path / "index.png")
    assert (tmp_path / "index.png").stat().st_size > 1000


def test_output_report_key_defaults_to_true():
    from jacreg.config import RunConfig

    assert RunConfig().output.report is True
    assert RunConfig.model_validate({"output": {"report": False}}).output.report is False


def test_force_may_replace_folders_holding_the_pages():
    from jacreg import outputs
    from jacreg.report.index_page import INDEX_NAMES
    from jacreg.report.page import REPORT_NAMES

    patterns = outputs.RUN_NAME_PATTERNS
    assert all(name in outputs.RUN_NAMES or any(p.fullmatch(name) for p in patterns)
               for name in REPORT_NAMES)
    assert all(name in outputs.SWEEP_FILES
               or any(p.fullmatch(name) for p in outputs.SWEEP_FILE_PATTERNS)
               for name in INDEX_NAMES)
