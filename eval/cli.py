"""``chinet-eval``: evaluate ChiNet (or any estimator's poses) on sequences of a dataset."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from eval import EvalError
from eval import metrics as M
from eval import report as R
from eval.sequences import (
    BLANKABLE,
    ground_truth,
    lighting_spans,
    predict_checkpoint,
    trained_on,
    training_poses,
)
from labkit.core import geometry as geo
from labkit.core.clitools import configure_logging, run_cli
from labkit.core.dataset import (
    PoseTrack,
    data_root,
    resolve_sequence,
    sequences,
    write_poses,
)
from labkit.core.fileio import write_image
from labkit.core.options import CadSpec


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="chinet-eval",
        description="Position, range-normalised position and attitude errors per frame, the "
                    "paper's summary table and error-vs-time plots.")
    ap.add_argument("--seq", required=True, help="sequence(s), e.g. CITY/03 or 'CITY/*'")
    ap.add_argument("--run", type=Path, help="training run folder (runs/NAME)")
    ap.add_argument("--checkpoint", type=Path, help="checkpoint file instead of --run")
    ap.add_argument("--predictions", type=Path,
                    help="any estimator's poses: poses.csv, TUM, KITTI, EuRoC, BOP scene_gt.json "
                    "or results CSV, SPEED+ labels (the format is read from "
                    "the file)")
    ap.add_argument("--compare", nargs="+", type=Path, help="several runs, overlaid")
    ap.add_argument("--heads", choices=["cnn", "rnn"],
                    help="the pose heads to read (default: the model's own, after the LSTM "
                    "for a DRCNN); cnn: a DRCNN's per-frame CNN heads from Stage 2")
    ap.add_argument("--blank", choices=BLANKABLE,
                    help="an RGBT model with one input replaced by its masked background on "
                    "every frame (rgb: black; lwir: the cold background level): what it reads "
                    "from the other camera alone")
    ap.add_argument("--gt", default="auto", choices=["auto", "ingest", "refined", "truth"],
                    help="ground truth: SS/poses.csv (ingest), SS/poses_refined.csv "
                    "(labkit mask --refine), truth/ (simulated), or auto (ingest if present)")
    ap.add_argument("--train", help="the sequences the model was trained on, comma-separated "
                    "(default: a run's own, as its checkpoint records them), for coverage.md: "
                    "the errors by how far each frame's attitude is from the nearest "
                    "training frame's at its range")
    ap.add_argument("--max-diff", type=float, default=0.02,
                    help="timestamp association tolerance for --predictions (s)")
    ap.add_argument("--data-root", type=Path, help="data root (default $LABKIT_DATA or data)")
    ap.add_argument("--out", type=Path, help="output folder (default results/NAME)")
    ap.add_argument("--cad", help="the target's OBJ for the frames.png overlays (default: "
                    "lab.yaml's cad, else cad/jason1.obj)")
    ap.add_argument("--cad-units", default=None, choices=["m", "cm", "mm"],
                    help="unit of the OBJ coordinates (default: m; for the dataset's model, "
                    "lab.yaml's cad_units)")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _external(path: Path, gt: PoseTrack, max_diff: float, seq: str
              ) -> tuple[np.ndarray, np.ndarray]:
    """An estimator's poses on the ground truth's frames: matched by frame number where the
    file has them (BOP, SPEED+), else by time within ``max_diff``."""
    from labkit.export.formats import read_trajectory

    traj = read_trajectory(path, seq)
    est = np.full((len(gt), 4, 4), np.nan)
    if traj.frame is not None:
        frame, T = _unique_keys(path, traj.frame, traj.T, "frame")
        gi = np.flatnonzero(np.isin(gt.frame, frame))
        est[gi] = T[np.searchsorted(frame, gt.frame[gi])]
    else:
        t, T = _unique_keys(path, traj.t, traj.T, "timestamp")
        gi, ei = M.associate(gt.t, t, max_diff)
        est[gi] = T[ei]
    return est, np.isin(np.arange(len(gt)), gi)


def _unique_keys(path: Path, key: np.ndarray, T: np.ndarray, what: str):
    """The predictions in ``key`` order (time or frame), a repeated key kept once when its
    poses agree (to 1e-9); a repeated key with different poses is refused, naming the
    rows."""
    order = np.argsort(key, kind="stable")
    key, T = key[order], T[order]
    same = np.flatnonzero(np.diff(key) == 0)
    for i in same:
        if not np.allclose(T[i], T[i + 1], rtol=0, atol=1e-9):
            a, b = sorted((int(order[i]) + 1, int(order[i + 1]) + 1))
            shown = f"{key[i]:.6f} s" if what == "timestamp" else str(int(key[i]))
            raise EvalError(f"{path}: prediction rows {a} and {b} share the {what} {shown} "
                            "but give different poses; keep one of them")
    keep = np.ones(len(key), bool)
    keep[same + 1] = False
    return key[keep], T[keep]


def _qualitative(out: Path, dataset: Path, seq: str, gt: PoseTrack, est: np.ndarray,
                 ok: np.ndarray, cad_spec: CadSpec) -> None:
    """A few frames with the CAD landmarks and their convex hull at the estimate (red) and the
    ground truth (green), over the input image; cad_spec: the target's CadSpec."""
    from labkit.core.dataset import read_calib, read_frames

    cad = cad_spec.resolve_or_shipped(dataset).load()
    calib_path = dataset / "calib.yaml"
    cam = read_calib(calib_path if calib_path.is_file() else
                     dataset / "truth" / "calib.yaml").rgb
    frames = read_frames(dataset / seq / "frames.csv")
    idx = np.flatnonzero(ok)
    tiles = []
    for i in idx[np.linspace(0, len(idx) - 1, min(4, len(idx))).astype(int)]:
        name = Path(frames.rgb_file[i]).name
        img_path = dataset / seq / "masked" / "rgb" / name
        img = cv2.imread(str(img_path if img_path.is_file() else dataset / seq /
                             frames.rgb_file[i]))
        for T, colour in ((gt.T_ct[i], (0, 200, 0)), (est[i], (0, 0, 255))):
            uv = cam.project(geo.transform_points(T, cad.landmarks))
            for u, v in uv[np.isfinite(uv).all(1)]:
                cv2.circle(img, (int(round(u)), int(round(v))), 3, colour, -1, cv2.LINE_AA)
            hull = uv[np.isfinite(uv).all(1)].astype(np.float32)
            if len(hull) >= 3:
                cv2.polylines(img, [cv2.convexHull(hull).astype(np.int32)], True, colour, 1,
                              cv2.LINE_AA)
        cv2.putText(img, f"{seq} frame {i}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    if tiles:
        tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % 2)
        write_image(out / "frames.png",
                    np.vstack([np.hstack(tiles[k:k + 2]) for k in range(0, len(tiles), 2)]))


def seed_runs(run: Path) -> list[Path]:
    """The per-seed runs of ``chinet-train --seeds`` (RUN/seedS with a model.pt), seed order;
    [] when ``run`` is a single run."""
    if (run / "model.pt").is_file():
        return []
    found = [p for p in run.glob("seed*") if p.name[4:].isdigit() and (p / "model.pt").is_file()]
    return sorted(found, key=lambda p: int(p.name[4:]))


def _sources(args) -> tuple[list[tuple[str | None, Path]], bool]:
    """(label, run or checkpoint or predictions file) to evaluate, and whether they are the
    seeds of one run."""
    given = [s for s in (args.run, args.checkpoint, args.predictions) if s is not None]
    if args.compare:
        return [(p.name, p) for p in args.compare], False
    if len(given) != 1:
        raise EvalError("give exactly one of --run, --checkpoint, --predictions (or --compare)")
    if args.blank and args.predictions:
        raise EvalError("--blank changes a model's input; --predictions are poses already "
                        "estimated (give --run or --checkpoint)")
    if args.run is not None and (seeds := seed_runs(args.run)):
        return [(p.name, p) for p in seeds], True
    return [(None, given[0])], False


def _given_training(text: str | None, datasets: set[Path]) -> list[str] | None:
    """--train's sequences, each checked to be in every dataset under evaluation."""
    if text is None:
        return None
    seqs = [s for s in text.split(",") if s]
    for dataset in sorted(datasets):
        missing = [s for s in seqs if not (dataset / s / "frames.csv").is_file()]
        if not seqs or missing:
            raise EvalError(f"--train {text}: no sequence {missing[0] if missing else ''} in "
                            f"{dataset} (give the training sequences, e.g. --train 00,01,02)")
    return seqs


def _training_sequences(given: list[str] | None, args, src: Path, dataset: Path
                        ) -> list[str] | None:
    """--train, else the sequences a run or checkpoint recorded (where they are this
    dataset's); None for predictions without --train."""
    if given:
        return given
    if args.predictions and not args.compare:
        return None
    return trained_on(src / "model.pt" if src.is_dir() else src, dataset)


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.verbose)
    sources, by_seed = _sources(args)
    root = data_root(args.data_root)
    ds_name, _, pattern = args.seq.rpartition("/")
    if pattern == "*":
        dataset = root / ds_name
        seqs = [(dataset, s) for s in sequences(dataset)]
        if not seqs:
            raise EvalError(f"{dataset}: no sequences")
    else:
        seqs = [resolve_sequence(args.seq, root)]
    given_train = _given_training(args.train, {d for d, _ in seqs})
    name = (args.run or args.checkpoint or args.predictions or args.compare[0]).stem
    out = args.out or Path("results") / name
    rows, per_seed, coverage = {}, {}, {}
    for dataset, seq in seqs:
        gt = ground_truth(dataset, seq, args.gt)
        curves = {}
        for k, (label, src) in enumerate(sources):
            if args.predictions and not args.compare:
                est, have = _external(src, gt, args.max_diff, seq)
            else:
                ckpt = src / "model.pt" if src.is_dir() else src
                est = predict_checkpoint(ckpt, dataset, seq, gt, args.heads, args.blank)
                have = np.ones(len(gt), bool)
                write_poses(out / f"predictions_{dataset.name}_{seq}.csv" if not label else
                            out / f"predictions_{label}_{dataset.name}_{seq}.csv",
                            PoseTrack(gt.frame, gt.t, est, np.isfinite(est).all((1, 2))))
            ok = gt.valid & have & np.isfinite(est).all((1, 2))
            err = M.frame_errors(est[ok], gt.T_ct[ok])
            key = f"{dataset.name}/{seq}"
            summary = M.summarize(err, int((~ok).sum()))
            if by_seed:
                per_seed.setdefault(key, {})[label] = summary
            else:
                rows[key + (f" [{label}]" if label else "")] = summary
            curves[label or name] = (gt.t[ok] - gt.t[0], err)
            train = _training_sequences(given_train, args, src, dataset)
            if train:
                near = M.training_coverage(gt.T_ct[ok], training_poses(dataset, train, args.gt))
                coverage.setdefault(key, {})[label] = M.coverage_summary(err, near)
            if label is None or (by_seed and k == 0):
                _qualitative(out, dataset, seq, gt, est, ok,
                             CadSpec(args.cad, args.cad_units))
        R.plot_errors(out, curves, f"{dataset.name}/{seq}",
                      lighting_spans(dataset, seq, gt.t - gt.t[0]))
    df, std = R.over_seeds(per_seed) if by_seed else (R.table_frame(rows), None)
    R.write_tables(out, df, std)
    print(R.markdown(df, std))
    if coverage:
        print("\n" + R.write_coverage(out, coverage, by_seed))
    print(f"wrote {out}/ (table.md/.csv/.tex, metrics.json, error_vs_time.png/.pdf, "
          f"frames.png{', coverage.md/.json' if coverage else ''})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("chinet-eval", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
