"""``labkit report``: one self-contained HTML page of a dataset (and optionally of a ChiNet
run), the first thing a person opens after a capture.

It is built from the files the steps wrote (calib_report.json, ingest_report.json, the
per-sequence reports, reports/*/*.png, a run's metrics and chinet-eval's results); nothing
is recomputed except the ``labkit score`` comparison with truth/ of a simulated dataset.
Images are embedded as data URIs, so the page can be mailed or archived alone.  A product
that is missing says which command makes it.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import json
from pathlib import Path

import numpy as np

from labkit.core.dataset import read_frames, read_poses, sequences
from labkit.core.errors import LabError
from labkit.core.fileio import write_text
from labkit.core.options import StepReport

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { border-bottom: 2px solid #444; } h2 { margin-top: 2em; border-bottom: 1px solid #aaa; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.9em; }
td, th { border: 1px solid #bbb; padding: 0.2em 0.6em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #ccc; }
figcaption { font-size: 0.85em; color: #555; }
.missing { color: #a40; } .warn { color: #a40; } pre { background: #f5f5f5; padding: 0.5em; }
"""


class HtmlReport(StepReport):
    """out: the page; sections: the sections written; images: how many embedded;
    missing: the products not found (with the command that makes each)."""

    def summary(self) -> str:
        c = self.content
        lines = [f"wrote {c['out']} ({c['images']} images, sections: "
                 f"{', '.join(c['sections'])})"]
        lines.extend(f"missing: {m}" for m in c["missing"])
        return "\n".join(lines)


class _Page:
    """The page being written: sections of HTML, and the missing products."""

    def __init__(self):
        self.parts: list[str] = []
        self.missing: list[str] = []
        self.sections: list[str] = []
        self.images = 0

    def section(self, title: str) -> None:
        self.sections.append(title)
        self.parts.append(f'<h2 id="{html.escape(title.lower().replace(" ", "-"))}">'
                          f"{html.escape(title)}</h2>")

    def text(self, s: str, cls: str | None = None) -> None:
        attr = f' class="{cls}"' if cls else ""
        self.parts.append(f"<p{attr}>{html.escape(s)}</p>")

    def lack(self, what: str, command: str) -> None:
        self.missing.append(f"{what} ({command})")
        self.text(f"{what}: not found; run {command}", "missing")

    def table(self, header: list[str], rows: list[list]) -> None:
        head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r)
                       + "</tr>" for r in rows)
        self.parts.append(f"<table><tr>{head}</tr>{body}</table>")

    def figures(self, paths: list[Path]) -> None:
        for p in paths:
            if not p.is_file():
                continue
            data = base64.b64encode(p.read_bytes()).decode("ascii")
            mime = "image/png" if p.suffix.lower() == ".png" else "image/jpeg"
            self.parts.append(f'<figure><img alt="{html.escape(p.name)}" '
                              f'src="data:{mime};base64,{data}"><figcaption>'
                              f"{html.escape(p.name)}</figcaption></figure>")
            self.images += 1

    def markdown_table(self, text: str) -> None:
        rows = [[c.strip() for c in line.strip().strip("|").split("|")]
                for line in text.splitlines() if line.strip().startswith("|")]
        rows = [r for r in rows if not all(set(c) <= set("-: ") for c in r)]
        if rows:
            self.table(rows[0], rows[1:])

    def html(self, title: str) -> str:
        when = dt.datetime.now().strftime("%Y-%m-%d %H:%M")
        return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>"
                f"<h1>{html.escape(title)}</h1><p>labkit report, {when}</p>"
                + "\n".join(self.parts) + "</body></html>\n")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        raise LabError(f"{path}: not valid JSON (rerun the step that writes it)") from None


def _step_section(page: _Page, title: str, report: Path, step: str) -> dict | None:
    """Open a section from a step's JSON report; None (and the command that makes it on
    the page) when the step has not run."""
    page.section(title)
    rep = _json(report)
    if rep is None:
        page.lack(report.name, f"`labkit {step} --data {report.parent}`")
    return rep


def _calibration(page: _Page, ds: Path) -> None:
    rep = _step_section(page, "Calibration", ds / "calib_report.json", "calibrate")
    if rep is None:
        return
    rows = []
    for cam in ("rgb", "lwir"):
        c = rep.get(cam, {})
        std = c.get("std", {})
        rows.append([cam, "x".join(map(str, c.get("image_size", []))), c.get("rms_px"),
                     len(c.get("selected_views", [])), len(c.get("rejected_views", {})),
                     std.get("fx"), std.get("cx"), std.get("k1"), std.get("k3")])
    page.table(["camera", "size", "RMS (px)", "views", "rejected", "std fx (px)",
                "std cx (px)", "std k1", "std k3"], rows)
    st = rep.get("stereo", {})
    page.table(["stereo", "baseline (m)", "RMS (px)", "views", "method"],
               [["lwir from rgb", st.get("baseline_m"), st.get("rms_px"),
                 len(st.get("views", [])), st.get("method")]])
    for w in rep.get("warnings", []):
        page.text(f"warning: {w}", "warn")
    page.figures([ds / "reports" / "calib" / f"{n}.png" for n in
                  ("per_view_error", "residuals", "coverage", "rectified_pair")])


def _sync(page: _Page, ds: Path) -> None:
    rep = _step_section(page, "Sync and hand-eye", ds / "ingest_report.json", "ingest")
    if rep is None:
        return
    diff = rep.get("cv2_hand_eye_difference") or {}
    page.table(["quantity", "value"], [
        ["time offset (s)", rep.get("time_offset_s")],
        ["time offset std (s)", rep.get("time_offset_std_s")],
        ["clock drift (ppm)", rep.get("time_drift_ppm")],
        ["sync reprojection RMS (px)", rep.get("sync_rms_px")],
        ["sync views", rep.get("sync_views")],
        ["board marker fit RMS (m)", rep.get("board_marker_fit_rms_m")],
        ["hand-eye vs cv2.calibrateRobotWorldHandEye (mm)",
         diff.get("trans_mm") if isinstance(diff, dict) else None],
        ["hand-eye vs cv2.calibrateRobotWorldHandEye (deg)",
         diff.get("rot_deg") if isinstance(diff, dict) else None]])
    for key in ("T_rig_cam", "T_body_cad"):
        if rep.get(key) is not None:
            page.parts.append(f"<p>{key}</p><pre>"
                              f"{html.escape(np.array2string(np.array(rep[key]), precision=5))}"
                              "</pre>")
    page.figures([ds / "reports" / "ingest" / f"{n}.png" for n in
                  ("offset_search", "handeye_residuals")])


def _gaps(valid: np.ndarray, frame: np.ndarray) -> str:
    """Invalid-pose runs as 'a-b' frame ranges."""
    bad = np.flatnonzero(~valid)
    if not bad.size:
        return "none"
    runs = np.split(bad, np.flatnonzero(np.diff(bad) > 1) + 1)
    return ", ".join(f"{frame[r[0]]}-{frame[r[-1]]}" if len(r) > 1 else str(frame[r[0]])
                     for r in runs)


def _sequences(page: _Page, ds: Path) -> None:
    page.section("Sequences")
    masks = _json(ds / "mask_report.json") or {}
    rows = []
    for s in sequences(ds):
        n = len(read_frames(ds / s / "frames.csv"))
        poses = ds / s / "poses.csv"
        track = read_poses(poses) if poses.is_file() else None
        align = _json(ds / s / "align_report.json") or {}
        m = masks.get(s, {})
        rows.append([s, n, None if track is None else int(track.valid.sum()),
                     "-" if track is None else _gaps(track.valid, track.frame),
                     align.get("mode"), align.get("mutual_information_mean"), m.get("masked"),
                     m.get("empty_masks")])
    page.table(["sequence", "frames", "valid poses", "gaps (frames)", "align mode",
                "align MI (nats)", "masked", "empty masks"], rows)
    if not (ds / "ingest_report.json").is_file():
        page.lack("poses", f"`labkit ingest --data {ds}`")
    if not masks:
        page.lack("masks", f"`labkit mask --data {ds}`")
    for s in sequences(ds):
        page.parts.append(f"<h3>{html.escape(s)}</h3>")
        page.figures([ds / "reports" / "ingest" / f"trajectory_{s}.png",
                      ds / "reports" / "align" / f"{s}.png", ds / "reports" / "mask" / f"{s}.png"])


def _score(page: _Page, ds: Path) -> None:
    from labkit.sim.score import format_table, score

    page.section("Score against truth")
    page.text("labkit score: the products compared with the simulator's exact answers "
              "(truth/); 'missing' marks a product not made yet.")
    page.markdown_table(format_table(score(ds).to_json()))


def _run(page: _Page, run: Path, results: Path | None) -> None:
    page.section("ChiNet run")
    if not run.is_dir():
        raise LabError(f"{run}: no such run folder")
    page.text(f"run {run}")
    if (run / "config.yaml").is_file():
        page.parts.append(f"<pre>{html.escape((run / 'config.yaml').read_text())}</pre>")
    page.figures(sorted(run.glob("loss_*.png")))
    results = results or Path("results") / run.name
    if not (results / "table.md").is_file():
        page.lack(f"evaluation results in {results}",
                  f"`chinet-eval --run {run} --seq DATASET/SEQ --out {results}`")
        return
    page.markdown_table((results / "table.md").read_text())
    page.figures([results / "error_vs_time.png", results / "frames.png"])


def write_report(dataset: str | Path, out: str | Path, run: str | Path | None = None,
                 results: str | Path | None = None) -> HtmlReport:
    """Write the page to ``out`` (atomically) and return what went into it.  run: a
    ``chinet-train`` run folder; results: its ``chinet-eval`` output (default
    results/RUN_NAME)."""
    ds = Path(dataset)
    if not (ds.is_dir() and sequences(ds)):
        raise LabError(f"{ds}: not a dataset folder (no sequences with a frames.csv)")
    page = _Page()
    _calibration(page, ds)
    _sync(page, ds)
    _sequences(page, ds)
    if (ds / "truth").is_dir():
        _score(page, ds)
    if run is not None:
        _run(page, Path(run), None if results is None else Path(results))
    write_text(out, page.html(f"{ds.name}: capture report"))
    return HtmlReport({"out": str(out), "sections": page.sections, "images": page.images,
                       "missing": page.missing}, ds)
