"""``make demo``: the main job, end to end, on the built-in simulated laboratory.

Each step is skipped when its outputs already exist (the demo is resumable).  The pipeline
grows with the toolkit; today it renders the shipped Jason-1 model.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from labkit.cli import main as labkit_main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m labkit.demo", description=__doc__)
    ap.add_argument("--data-root", type=Path, default=Path("data"))
    ap.add_argument("--results", type=Path, default=Path("results/demo"))
    args = ap.parse_args(argv)
    args.results.mkdir(parents=True, exist_ok=True)
    picture = args.results / "jason1.png"
    print("[demo] render the Jason-1 1:4 mock-up (labkit render)")
    rc = labkit_main(["render", "--cad", "jason1.obj", "--out", str(picture)])
    if rc == 0:
        print(f"[demo] done: picture of the CAD model at {picture}")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
