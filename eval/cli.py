"""``chinet-eval``: evaluate ChiNet (or any estimator's poses) on sequences of a dataset."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from eval import EvalError
from labkit.clitools import configure_logging, run_cli
from labkit.errors import LabkitError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="chinet-eval",
        description="Position, range-normalised position and attitude errors per frame, the "
                    "paper's summary table and error-vs-time plots.")
    ap.add_argument("--seq", required=True, help="sequence(s), e.g. CITY/03 or 'CITY/*'")
    ap.add_argument("--run", type=Path, help="training run folder (runs/NAME)")
    ap.add_argument("--checkpoint", type=Path, help="checkpoint file instead of --run")
    ap.add_argument("--predictions", type=Path, help="poses.csv or TUM file of any estimator")
    ap.add_argument("--compare", nargs="+", type=Path, help="several runs, overlaid")
    ap.add_argument("--data-root", type=Path, help="data root (default $LABKIT_DATA or data)")
    ap.add_argument("--out", type=Path, help="output folder (default results/NAME)")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.verbose)
    raise EvalError("evaluation is not available in this version yet (issue 8)")


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("chinet-eval", _main, argv, errors=(EvalError, LabkitError))


if __name__ == "__main__":
    raise SystemExit(main())
