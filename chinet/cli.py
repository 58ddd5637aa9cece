"""``chinet-train`` (train ChiNet's three stages on a dataset in the labkit layout) and
``chinet-export`` (a trained model as TorchScript or ONNX, checked against PyTorch)."""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path

from chinet import ChiNetError
from labkit.core.clitools import configure_logging, run_cli
from labkit.core.options import CadSpec


def build_train_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="chinet-train",
        description="Train ChiNet (CNN on RGB+thermal, LSTM over time) in three stages: "
                    "1 viewsphere classification + range, 2 6D pose regression, "
                    "3 keypoint reprojection refinement.")
    ap.add_argument("--data", type=Path, required=True, help="dataset folder, e.g. data/CITY")
    ap.add_argument("--train", default="00,01,02", help="training sequences (default 00,01,02)")
    ap.add_argument("--config", default="cpu", help="tiny | cpu | paper, or a YAML file")
    ap.add_argument("--stages", default="1,2,3", help="stages to run (default 1,2,3)")
    ap.add_argument("--modality", default="rgbt", choices=["rgbt", "rgb", "lwir"])
    ap.add_argument("--arch", default="drcnn", choices=["drcnn", "cnn"])
    ap.add_argument("--out", type=Path, required=True, help="run folder, e.g. runs/NAME")
    ap.add_argument("--seeds", metavar="S,S,...",
                    help="train one run per seed into OUT/seedS (e.g. 0,1,2); chinet-eval "
                    "--run OUT then reports each seed and the mean +- std over seeds")
    ap.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    ap.add_argument("--device", help="auto (default: CUDA when present), cpu, cuda[:N]")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config entry, e.g. --set stage1.epochs=3 (repeatable)")
    ap.add_argument("--workers", type=int, default=0, metavar="N",
                    help="DataLoader processes making the augmented batches (default 0: the "
                    "training process; the batches are the same with any N)")
    ap.add_argument("--frame-store", default="auto", metavar="DIR",
                    help="where the decoded, resized frames are kept and memory-mapped "
                    "(default DATA/.framestore); none: decode them into memory")
    ap.add_argument("--cad", help="the target's OBJ: its keypoints (else its bounding box's "
                    "corners) make Stage 3's reprojection loss (default: lab.yaml's cad, "
                    "else cad/jason1.obj)")
    ap.add_argument("--cad-units", default=None, choices=["m", "cm", "mm"],
                    help="unit of the OBJ coordinates (default: m; for the dataset's model, "
                    "lab.yaml's cad_units)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _train(argv: Sequence[str] | None) -> int:
    args = build_train_parser().parse_args(argv)  # before torch: --help and usage errors
    # The arguments' own mistakes are refused before torch is imported, at once.
    train = [s.strip() for s in args.train.split(",") if s.strip()]
    if not train:
        raise ChiNetError(f"--train {args.train!r}: name at least one sequence, e.g. 00,01,02")
    if len(set(train)) != len(train):
        raise ChiNetError(f"--train {args.train!r}: a sequence is named twice")
    seeds = None if args.seeds is None else parse_seeds(args.seeds)
    overrides = parse_overrides(args.set or [])
    if args.device:
        overrides["device"] = args.device
    from chinet.checkpoint import load_config
    from chinet.data import DataOptions
    from chinet.stages import stage_list
    from chinet.train import Trainer

    configure_logging(args.verbose)
    cfg = load_config(args.config, overrides)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:  # started by torchrun: one process per device
        import torch
        import torch.distributed as dist

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    data = DataOptions(args.workers, None if args.frame_store == "none" else args.frame_store)
    runs = [(cfg, args.out)] if seeds is None else [
        ({**cfg, "seed": s}, args.out / f"seed{s}") for s in seeds]
    try:
        for run_cfg, out in runs:
            trainer = Trainer(args.data, train, run_cfg, out, args.modality, args.arch,
                              progress=not args.quiet, data=data,
                              cad=CadSpec(args.cad, args.cad_units))
            result = trainer.run(stage_list(args.stages, args.arch), resume=args.resume)
            if trainer.rank == 0:
                print(_summary_line(result))
    finally:
        if distributed:
            dist.destroy_process_group()
    return 0


def parse_overrides(items: Sequence[str], option: str = "--set") -> dict:
    """['stage1.epochs=3', ...] -> {'stage1.epochs': 3}: each value read as YAML (numbers,
    true/false, [lists]); the keys are checked when the config is loaded."""
    import yaml

    overrides = {}
    for item in items:
        key, _, value = item.partition("=")
        if not key.strip() or not value:
            raise ChiNetError(f"{option} {item!r}: expected KEY=VALUE, e.g. stage1.epochs=3")
        try:
            overrides[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise ChiNetError(f"{option} {item!r}: the value is not a number, true/false, "
                              "text or a [list]") from None
    return overrides


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2]; a repeated or non-integer seed is refused."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ChiNetError(f"--seeds {text!r}: whole numbers separated by commas, e.g. 0,1,2"
                          ) from None
    if not seeds:
        raise ChiNetError(f"--seeds {text!r}: name at least one seed, e.g. 0,1,2")
    if len(set(seeds)) != len(seeds):
        raise ChiNetError(f"--seeds {text!r}: a seed is named twice (each seed is one run)")
    return seeds


# A run whose range-normalised error on its own training frames stays above this has not
# fitted them (the 50 m case of issue 20 predicted about 25 m on its training sequence).
UNDERFIT_DTR = 0.10


def _summary_line(result: dict) -> str:
    last = result["history"][-1] if result["history"] else {}
    held_out = [f"position {last['val_pos_m']:.3f} m"] if "val_pos_m" in last else []
    if "val_att_deg" in last:  # Stage 1 trains no attitude head
        held_out.append(f"attitude {last['val_att_deg']:.2f} deg")
    line = f"wrote {result['model']}" + (f" (held-out: {', '.join(held_out)})" if held_out
                                         else "")
    fits = result.get("fit") or {}
    if fits:
        stage, fit = list(fits.items())[-1]
        line += f"; training frames after {stage}: dt_r {100 * fit['train_dtr']:.1f} %"
        if "train_att_deg" in fit:
            line += f", dq {fit['train_att_deg']:.2f} deg"
        if fit["train_dtr"] > UNDERFIT_DTR:
            line += (f"\nwarning: the run does not fit its own training frames (dt_r above "
                     f"{100 * UNDERFIT_DTR:.0f} %): train longer, or check the labels and "
                     "the config")
    return line


def train_main(argv: Sequence[str] | None = None) -> int:
    return run_cli("chinet-train", _train, argv)


def _export(argv: Sequence[str] | None) -> int:
    ap = argparse.ArgumentParser(
        prog="chinet-export",
        description="Export a trained ChiNet's streaming step (image, LSTM state -> pose, "
                    "state) and check it against PyTorch on random input.")
    ap.add_argument("--checkpoint", type=Path, required=True, help="e.g. runs/NAME/model.pt")
    ap.add_argument("--format", default="torchscript", choices=["torchscript", "onnx"])
    ap.add_argument("--out", type=Path, help="default: the checkpoint with .ts or .onnx")
    args = ap.parse_args(argv)
    from chinet.checkpoint import build_model, load_checkpoint, lwir_norm
    from chinet.export import TOLERANCE, export_model

    ckpt = load_checkpoint(args.checkpoint)
    out = args.out or args.checkpoint.with_suffix(".ts" if args.format == "torchscript"
                                                  else ".onnx")
    diff = export_model(build_model(ckpt), tuple(ckpt["input_size"]), out, args.format)
    offset, scale = lwir_norm(ckpt)
    print(f"wrote {out} ({args.format}; max abs difference to PyTorch {diff:.1e} <= "
          f"{TOLERANCE:g}; input {ckpt['modality']} {ckpt['input_size'][0]}x"
          f"{ckpt['input_size'][1]}, RGB / 255, thermal (value - {offset:g}) / {scale:g})")
    return 0


def export_main(argv: Sequence[str] | None = None) -> int:
    return run_cli("chinet-export", _export, argv)


if __name__ == "__main__":
    raise SystemExit(train_main())
