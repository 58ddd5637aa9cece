"""``make demo``: the main job, end to end, on the built-in simulated laboratory.

synth (city sequences, half resolution, 5 Hz) -> calibrate -> ingest -> register -> align ->
mask -> chinet-train (cpu config, stages 1-3, RGBT, DRCNN, on every sequence but 03: City's
00, 01, 02 and the demo preset's repeats of 02 at other turntable phases, 04-06) ->
chinet-eval CITY/03 -> labkit score.  A step whose outputs exist and are newer than its
inputs is skipped, so an interrupted demo resumes where it stopped.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from labkit.apps.cli import main as labkit_main
from labkit.sim.presets import PRESETS, TEST_SEQUENCE, sequence_plan, training_sequences


def _newer(outputs: list[Path], inputs: list[Path]) -> bool:
    """All outputs exist and none is older than any existing input."""
    if not outputs or not all(p.exists() for p in outputs):
        return False
    t_in = max((p.stat().st_mtime for p in inputs if p.exists()), default=0.0)
    return min(p.stat().st_mtime for p in outputs) >= t_in


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m labkit.apps.demo", description=__doc__)
    ap.add_argument("--data-root", type=Path, default=Path("data"))
    ap.add_argument("--results", type=Path, default=Path("results/demo"))
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    ap.add_argument("--preset", default="demo", choices=list(PRESETS))
    ap.add_argument("--config", default="cpu", help="chinet-train config")
    args = ap.parse_args(argv)
    ds = args.data_root / "CITY"
    seqs = [ds / s for s in sequence_plan(PRESETS[args.preset])]
    train_seqs = ",".join(training_sequences(PRESETS[args.preset]))
    run = args.runs / "demo"
    args.results.mkdir(parents=True, exist_ok=True)
    t0 = time.time()

    def step(name: str, outputs: list[Path], inputs: list[Path], fn) -> None:
        if _newer(outputs, inputs):
            print(f"[demo] {name}: up to date, skipped")
            return
        print(f"[demo] {name} ({time.time() - t0:.0f} s so far)", flush=True)
        rc = fn()
        if rc:
            raise SystemExit(rc)

    def labkit(*a):
        return lambda: labkit_main(list(a))

    # Every sequence's frames.csv: a capture made before the preset gained sequences is
    # made again (synth then names what it would replace).
    step("synth: simulated laboratory",
         [ds / "truth" / "calib.yaml", *(s / "frames.csv" for s in seqs)], [],
         labkit("synth", "--out", str(args.data_root), "--preset", args.preset))
    step("calibrate", [ds / "calib.yaml"], [ds / "calib" / "frames.csv"],
         labkit("calibrate", "--data", str(ds), "-q"))
    step("ingest", [s / "poses.csv" for s in seqs], [ds / "calib" / "frames.csv"],
         labkit("ingest", "--data", str(ds), "-q"))
    step("register", [ds / "register_report.json"], [s / "poses.csv" for s in seqs],
         labkit("register", "--data", str(ds), "-q"))
    step("align", [s / "lwir_aligned" for s in seqs], [ds / "register_report.json"],
         labkit("align", "--data", str(ds), "-q"))
    step("mask", [s / "masked" for s in seqs], [s / "lwir_aligned" for s in seqs],
         labkit("mask", "--data", str(ds), "-q"))

    def train():
        from chinet.cli import train_main

        return train_main(["--data", str(ds), "--train", train_seqs, "--config", args.config,
                           "--stages", "1,2,3", "--modality", "rgbt", "--arch", "drcnn",
                           "--out", str(run), "--resume"])

    step("chinet-train (cpu config, S1+S2+S3, RGBT, DRCNN)", [run / "model.pt"],
         [s / "masked" for s in seqs], train)

    def evaluate():
        from eval.cli import main as eval_main

        return eval_main(["--seq", f"CITY/{TEST_SEQUENCE}", "--run", str(run), "--data-root",
                          str(args.data_root), "--out", str(args.results)])

    step(f"chinet-eval CITY/{TEST_SEQUENCE}", [args.results / "metrics.json"], [run / "model.pt"],
         evaluate)
    rc = labkit_main(["score", "--data", str(ds), "--json", str(args.results / "score.json")])
    print(f"[demo] done in {time.time() - t0:.0f} s: {args.results}/ (table.md, metrics.json, "
          "error_vs_time.png, score.json)")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
