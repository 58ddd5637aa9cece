"""A run folder's log: metrics.csv (one row per epoch) and a loss plot per stage."""

from __future__ import annotations

import csv
import logging
import shutil
from pathlib import Path

from labkit.core.fileio import atomic_path

log = logging.getLogger(__name__)

METRIC_KEYS = ["stage", "epoch", "lr", "loss", "ce", "pos_rel", "rot6", "pos_m", "reproj_px",
               "val_pos_m", "val_att_deg", "s_weights", "seconds", "train_dtr", "train_att_deg"]


class RunLog:
    """Appends epochs to ``folder/metrics.csv`` and draws ``folder/loss_STAGE.png``."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.path = self.folder / "metrics.csv"

    def append(self, metrics: dict) -> None:
        """One epoch's metrics; a resumed run keeps the columns its file started with."""
        path = self.path
        keys = METRIC_KEYS
        new = not path.is_file()
        if not new:  # a resumed run keeps the columns its file started with
            with path.open(newline="") as f:
                keys = next(csv.reader(f), keys) or keys
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, keys, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(metrics)
        log.info("%s", {k: metrics.get(k) for k in keys if k in metrics})

    def annotate_last(self, stage: str, values: dict) -> None:
        """Fill ``values`` into the last row of ``stage`` (the stage's fit to its training
        frames, known once it ends); columns the file lacks are left out."""
        if not self.path.is_file():
            return
        with self.path.open(newline="") as f:
            rows = list(csv.DictReader(f))
            keys = list(rows[0]) if rows else METRIC_KEYS
        last = max((i for i, r in enumerate(rows) if r["stage"] == stage), default=None)
        if last is None:
            return
        rows[last].update({k: v for k, v in values.items() if k in keys})
        with atomic_path(self.path) as tmp, tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, keys)
            w.writeheader()
            w.writerows(rows)

    def keep_stages(self, source: Path, stages) -> None:
        """Start this log as a copy of another run's rows and plots of ``stages`` (a run
        that continues from that run's end of a stage)."""
        if not Path(source).is_file():
            return
        with Path(source).open(newline="") as f:
            header, *rows = list(csv.reader(f))
        stage_col = header.index("stage")
        with atomic_path(self.path) as tmp, tmp.open("w", newline="") as f:
            csv.writer(f).writerows([header] + [r for r in rows if r[stage_col] in stages])
        for stage in stages:
            png = Path(source).parent / f"loss_{stage}.png"
            if png.is_file():
                shutil.copy(png, self.folder / png.name)

    def plot(self, stage: str) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import pandas as pd

        df = pd.read_csv(self.path)
        df = df[df.stage == stage]
        if df.empty:
            return
        fig, ax = plt.subplots(figsize=(6, 3))
        ax.plot(df.epoch, df["loss"], "o-", label="training loss")
        if "val_pos_m" in df and df.val_pos_m.notna().any():
            ax2 = ax.twinx()
            ax2.plot(df.epoch, df.val_pos_m, "s--", color="tab:red", label="val position (m)")
            ax2.set_ylabel("val position error (m)")
        ax.set_xlabel("epoch")
        ax.set_ylabel("loss")
        ax.set_title(f"ChiNet {stage}")
        fig.savefig(self.folder / f"loss_{stage}.png", dpi=100, bbox_inches="tight")
        plt.close(fig)


