"""Tables (Markdown, CSV, JSON, LaTeX booktabs) and plots of an evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from eval.metrics import SUMMARY_KEYS
from labkit.core.fileio import atomic_path, write_json, write_text

HEADER = ("| {first} | dt mean (m) | dt median (m) | dt_r mean (-) | dt_r median (-) | "
          "dq mean (deg) | dq median (deg) | ESA mean | frames | excluded |")


def _first_column(df: pd.DataFrame) -> str:
    """'Sequence' for chinet-eval's tables, 'Variant' for chinet-ablate's (the index name)."""
    return (df.index.name or "sequence").capitalize()


def table_frame(rows: dict[str, dict], mean_row: bool = True) -> pd.DataFrame:
    """Sequence id (or variant) -> summary row; a mean row is added when there are several
    sequences (``mean_row``; not for variants of one sequence)."""
    df = pd.DataFrame.from_dict(rows, orient="index")[list(SUMMARY_KEYS)]
    df.index.name = "sequence"
    if mean_row and len(df) > 1:
        mean = df.mean(numeric_only=True)
        mean[["frames", "excluded_frames"]] = df[["frames", "excluded_frames"]].sum()
        df.loc["mean"] = mean
    return df


def markdown(df: pd.DataFrame) -> str:
    lines = [HEADER.format(first=_first_column(df)), "|" + "---|" * 10]
    for seq, r in df.iterrows():
        lines.append(f"| {seq} | {r.dt_mean_m:.3f} | {r.dt_median_m:.3f} | {r.dtr_mean:.4f} | "
                     f"{r.dtr_median:.4f} | {r.dq_mean_deg:.2f} | {r.dq_median_deg:.2f} | "
                     f"{r.esa_mean:.4f} | {int(r.frames)} | {int(r.excluded_frames)} |")
    return "\n".join(lines)


def latex(df: pd.DataFrame) -> str:
    rows = [f"\\texttt{{{seq}}} & {r.dt_mean_m:.2f} & {r.dt_median_m:.2f} & {r.dtr_mean:.4f} & "
            f"{r.dtr_median:.4f} & {r.dq_mean_deg:.2f} & {r.dq_median_deg:.2f}\\\\"
            for seq, r in df.iterrows()]
    return "\n".join([
        "\\begin{tabular}{@{}l S S S S S S}", "\\toprule",
        f"\\multirow{{2}}{{*}}{{\\textbf{{{_first_column(df)}}}}} & "
        "\\multicolumn{2}{c}{$\\delta\\tilde{t}$ "
        "(\\si{\\metre})} & \\multicolumn{2}{c}{$\\delta\\tilde{t}_r$ (-)} & "
        "\\multicolumn{2}{c}{$\\delta\\tilde{q}$ (\\si{\\degree})}\\\\",
        "& {Mean} & {Median} & {Mean} & {Median} & {Mean} & {Median}\\\\", "\\midrule",
        *rows, "\\bottomrule", "\\end{tabular}", ""])


def write_tables(out: Path, df: pd.DataFrame) -> None:
    """table.md, table.csv, table.tex and metrics.json (stable keys per sequence id)."""
    write_text(out / "table.md", markdown(df) + "\n")
    with atomic_path(out / "table.csv") as tmp:
        df.to_csv(tmp, float_format="%.6g")
    write_text(out / "table.tex", latex(df))
    metrics = {seq: {k: (int(v) if k in ("frames", "excluded_frames") else float(v))
                     for k, v in r.items()} for seq, r in df.iterrows()}
    write_json(out / "metrics.json", metrics)


def read_table_csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, index_col="sequence")


def _break_gaps(t: np.ndarray, *ys: np.ndarray) -> tuple[np.ndarray, ...]:
    """Insert NaN where excluded frames leave a hole (a step over 1.5x the median), so the
    plot does not draw a line across frames that were not evaluated."""
    if len(t) < 3:
        return (t, *ys)
    step = np.diff(t)
    holes = np.flatnonzero(step > 1.5 * np.median(step)) + 1
    return (np.insert(t, holes, np.nan), *(np.insert(np.asarray(y, float), holes, np.nan)
                                          for y in ys))


def plot_errors(out: Path, curves: dict[str, tuple[np.ndarray, dict]], title: str,
                spans: list[tuple[float, float, str]] | None = None) -> None:
    """Position and attitude error against time (two stacked axes), one line per run;
    optional shaded spans (start s, end s, label), e.g. sunlight / eclipse."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for name, (t, err) in curves.items():
        t, dt, dq = _break_gaps(np.asarray(t, float), err["dt"], err["dq"])
        a1.plot(t, dt, lw=1.2, label=name)
        a2.plot(t, dq, lw=1.2, label=name)
    colours = {"sunlight": "gold", "eclipse": "slategrey"}
    for a in (a1, a2):
        for s, e, label in spans or []:
            a.axvspan(s, e, color=colours.get(label, "grey"), alpha=0.15,
                      label=label if a is a1 else None)
        a.grid(alpha=0.3)
    a1.set_ylabel("position error (m)")
    a2.set_ylabel("attitude error (deg)")
    a2.set_xlabel("time (s)")
    a1.set_title(title)
    a1.legend(loc="upper right", fontsize=8)
    for ext in ("png", "pdf"):
        with atomic_path(out / f"error_vs_time.{ext}") as tmp:
            fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
