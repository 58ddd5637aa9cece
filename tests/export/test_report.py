"""labkit report: a self-contained page whose every image decodes, whose text holds the
score table, and which a real browser renders."""

import base64
import shutil
import subprocess
from html.parser import HTMLParser

import cv2
import numpy as np
import pytest

from labkit.export.report import write_report
from labkit.sim.score import score
from tests.conftest import run_cli

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images, self.text, self.external = [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        for key in ("src", "href"):
            if key in a and not a[key].startswith(("data:", "#")):
                self.external.append(a[key])

    def handle_data(self, data):
        self.text.append(data.strip())


def _parse(path):
    page = _Page()
    page.feed(path.read_text())
    return page


def test_report_embeds_decodable_images_and_the_score_table(masked, tmp_path):
    out = tmp_path / "report.html"
    rep = write_report(masked, out)
    page = _parse(out)
    assert not page.external  # self-contained
    assert len(page.images) == rep["images"] >= 2  # the alignment blend and mask sheet of 03
    for src in page.images:
        head, data = src.split(",", 1)
        assert head == "data:image/png;base64"
        img = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size
    text = " ".join(page.text)
    # The score table, row by row as labkit score computes it (not recomputed here).
    for key in ("align.03.err_px_median", "masks.03.iou_mean"):
        assert key in text
    assert f"{score(masked)['masks']['03']['iou_mean']:.4g}" in text
    # Steps not run on this copy say which command makes their product.
    assert any("calib_report.json" in m and "labkit calibrate" in m for m in rep["missing"])


def test_report_with_a_run_shows_its_tables_and_plots(masked, tmp_path):
    run, results = tmp_path / "runs" / "demo", tmp_path / "results" / "demo"
    run.mkdir(parents=True)
    results.mkdir(parents=True)
    (run / "config.yaml").write_text("stage1:\n  epochs: 3\n")
    cv2.imwrite(str(run / "loss_s1.png"), np.full((20, 30, 3), 90, np.uint8))
    (results / "table.md").write_text("| Sequence | dt mean (m) |\n|---|---|\n"
                                      "| CITY/03 | 0.123 |\n")
    cv2.imwrite(str(results / "error_vs_time.png"), np.full((20, 30, 3), 50, np.uint8))
    r = run_cli(["labkit", "report", "--data", str(masked), "--run", str(run), "--results",
                 str(results), "--out", str(tmp_path / "r.html")])
    assert r.returncode == 0, r.stderr
    page = _parse(tmp_path / "r.html")
    text = " ".join(page.text)
    assert "ChiNet run" in text and "CITY/03" in text and "0.123" in text and "epochs: 3" in text
    r = run_cli(["labkit", "report", "--data", str(tmp_path), "--out", str(tmp_path / "x.html")])
    assert r.returncode == 2 and "not a dataset folder" in r.stderr
    assert not (tmp_path / "x.html").exists()


def test_report_renders_in_headless_chromium(masked, tmp_path):
    if CHROMIUM is None:
        pytest.skip("headless Chromium is not installed: sudo apt-get install chromium")
    out = tmp_path / "report.html"
    write_report(masked, out)
    shot = tmp_path / "shot.png"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,3000"]
    subprocess.run([CHROMIUM, *flags, f"--screenshot={shot}", out.as_uri()], check=True,
                   capture_output=True, timeout=120)
    img = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (3000, 1200)
    # Text and figures drawn: a good part of the page is not background white.
    assert (img < 200).mean() > 0.02
    dom = subprocess.run([CHROMIUM, *flags, "--dump-dom", out.as_uri()], check=True,
                         capture_output=True, text=True, timeout=120).stdout
    assert "masks.03.iou_mean" in dom and dom.count("<img") == len(_parse(out).images)
