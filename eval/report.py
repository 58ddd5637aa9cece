"""Tables (Markdown, CSV, JSON, LaTeX booktabs) and plots of an evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from eval.metrics import (
    COVERAGE_CLASSES,
    COVERAGE_EDGES_DEG,
    COVERAGE_RANGE_TOL,
    SUMMARY_KEYS,
)
from labkit.core.fileio import atomic_path, write_json, write_text

HEADER = ("| {first} | dt mean (m) | dt median (m) | dt_r mean (-) | dt_r median (-) | "
          "range bias (-) | dq mean (deg) | dq median (deg) | ESA mean | frames | excluded |")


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


# Column -> decimals in Markdown (and LaTeX, where shown).
_DECIMALS = {"dt_mean_m": 3, "dt_median_m": 3, "dtr_mean": 4, "dtr_median": 4, "range_bias": 4,
             "dq_mean_deg": 2, "dq_median_deg": 2, "esa_mean": 4}
SEED_ROW = "mean over seeds"


def over_seeds(per_seed: dict[str, dict[str, dict]]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """{sequence: {seed label: summary}} -> (a table with each seed's row, ``SEQ [seedS]``,
    and a ``SEQ mean over seeds`` row, the mean of the seeds' rows; the standard deviation
    over seeds of those rows, ddof 1, as a second frame indexed like the mean rows)."""
    rows, stds = {}, {}
    for seq, seeds in per_seed.items():
        df = pd.DataFrame.from_dict(seeds, orient="index")[list(SUMMARY_KEYS)]
        rows.update({f"{seq} [{label}]": r for label, r in df.to_dict("index").items()})
        key = f"{seq} {SEED_ROW}"
        rows[key] = df.mean().to_dict()
        stds[key] = df.std(ddof=1).to_dict() if len(df) > 1 else {k: np.nan for k in df}
    table = pd.DataFrame.from_dict(rows, orient="index")[list(SUMMARY_KEYS)]
    table.index.name = "sequence"
    std = pd.DataFrame.from_dict(stds, orient="index")[list(SUMMARY_KEYS)]
    std.index.name = "sequence"
    return table, std


def _cell(r, k: str, std: pd.Series | None, fmt: str = "{:.{d}f}", pm: str = " ± ") -> str:
    d = _DECIMALS[k]
    text = fmt.format(r[k], d=d)
    return text if std is None else f"{text}{pm}{fmt.format(std[k], d=d)}"


def markdown(df: pd.DataFrame, std: pd.DataFrame | None = None) -> str:
    """The table as Markdown; rows that ``std`` holds show mean ± std."""
    lines = [HEADER.format(first=_first_column(df)), "|" + "---|" * 11]
    for seq, r in df.iterrows():
        sd = std.loc[seq] if std is not None and seq in std.index else None
        cells = [_cell(r, k, sd) for k in _DECIMALS]
        lines.append(f"| {seq} | " + " | ".join(cells) +
                     f" | {int(r.frames)} | {int(r.excluded_frames)} |")
    return "\n".join(lines)


def latex(df: pd.DataFrame, std: pd.DataFrame | None = None) -> str:
    """booktabs LaTeX (siunitx S columns); mean ± std rows in braces."""
    keys = [k for k in _DECIMALS if k not in ("esa_mean", "range_bias")]  # the paper's six
    rows = []
    for seq, r in df.iterrows():
        sd = std.loc[seq] if std is not None and seq in std.index else None
        cells = [_cell(r, k, None) if sd is None else
                 "{$" + _cell(r, k, sd, pm=" \\pm ") + "$}" for k in keys]
        rows.append(f"\\texttt{{{seq}}} & " + " & ".join(cells) + "\\\\")
    return "\n".join([
        "\\begin{tabular}{@{}l S S S S S S}", "\\toprule",
        f"\\multirow{{2}}{{*}}{{\\textbf{{{_first_column(df)}}}}} & "
        "\\multicolumn{2}{c}{$\\delta\\tilde{t}$ "
        "(\\si{\\metre})} & \\multicolumn{2}{c}{$\\delta\\tilde{t}_r$ (-)} & "
        "\\multicolumn{2}{c}{$\\delta\\tilde{q}$ (\\si{\\degree})}\\\\",
        "& {Mean} & {Median} & {Mean} & {Median} & {Mean} & {Median}\\\\", "\\midrule",
        *rows, "\\bottomrule", "\\end{tabular}", ""])


def _metrics(df: pd.DataFrame, std: pd.DataFrame | None) -> dict:
    """metrics.json: a plain row per id; a row with a spread as ``*_mean_over_seeds`` and
    ``*_std_over_seeds`` under its sequence (or variant) id, with the seeds' labels."""
    out = {}
    for seq, r in df.iterrows():
        if std is None or seq not in std.index:
            out[seq] = {k: (int(v) if k in ("frames", "excluded_frames") else float(v))
                        for k, v in r.items()}
            continue
        base = seq[:-len(SEED_ROW) - 1] if seq.endswith(f" {SEED_ROW}") else seq
        labels = [i[len(base) + 2:-1] for i in df.index if i.startswith(f"{base} [")]
        entry = {"seeds": [int(x[4:]) if x.startswith("seed") and x[4:].isdigit() else x
                           for x in labels]} if labels else {}
        for k in SUMMARY_KEYS:
            entry[f"{k}_mean_over_seeds"] = float(r[k])
            entry[f"{k}_std_over_seeds"] = float(std.loc[seq, k])
        out[base] = entry
    return out


def write_tables(out: Path, df: pd.DataFrame, std: pd.DataFrame | None = None) -> None:
    """table.md, table.csv, table.tex and metrics.json (stable keys per sequence id; with
    ``std``, each sequence's entry holds its seeds and ``*_mean_over_seeds``,
    ``*_std_over_seeds``, and the CSV gains ``*_std`` columns)."""
    write_text(out / "table.md", markdown(df, std) + "\n")
    csv = df if std is None else df.join(std.add_suffix("_std"))
    with atomic_path(out / "table.csv") as tmp:
        csv.to_csv(tmp, float_format="%.6g")
    write_text(out / "table.tex", latex(df, std))
    write_json(out / "metrics.json", _metrics(df, std))


_NEAR, _FAR = COVERAGE_EDGES_DEG
_COVERAGE_LABELS = dict(zip(COVERAGE_CLASSES, (
    f"within {_NEAR:g} deg", f"{_NEAR:g}-{_FAR:g} deg",
    f"over {_FAR:g} deg (or none at its range)"), strict=True))
_COVERAGE_ERRORS = ("dtr_mean", "dq_mean_deg", "range_bias")


def write_coverage(out: Path, per_seq: dict[str, dict[str, dict]], by_seed: bool) -> str:
    """coverage.md and coverage.json from {sequence: {label: coverage_summary}} (label None
    for a single run); with ``by_seed`` each class also gets the mean and std over the seeds
    (``*_mean_over_seeds``, ``*_std_over_seeds``, ddof 1).  Returns the Markdown."""
    lines = [f"| sequence | nearest training attitude (range within "
             f"{100 * COVERAGE_RANGE_TOL:g} %) | frames | dt_r mean (%) | dq mean (deg) | "
             "range bias (%) |", "|" + "---|" * 6]
    doc = {}
    for seq, runs in per_seq.items():
        entry = doc.setdefault(seq, {"edges_deg": list(COVERAGE_EDGES_DEG),
                                     "range_tol": COVERAGE_RANGE_TOL})
        for name in COVERAGE_CLASSES:
            rows = {label: r[name] for label, r in runs.items()}
            frames = next(iter(rows.values()))["frames"]
            cls = {"frames": frames}
            for label, r in rows.items():
                tag = f"{seq} [{label}]" if label else seq
                lines.append(f"| {tag} | {_COVERAGE_LABELS[name]} | {frames} | "
                             + " | ".join(_pct_or_deg(k, r[k]) for k in _COVERAGE_ERRORS) + " |")
                if label:
                    cls.setdefault("runs", {})[label] = {k: r[k] for k in _COVERAGE_ERRORS}
                else:
                    cls.update({k: r[k] for k in _COVERAGE_ERRORS})
            if by_seed:
                table = pd.DataFrame.from_dict(rows, orient="index")[list(_COVERAGE_ERRORS)]
                mean, std = table.mean(), table.std(ddof=1)
                cls.update({f"{k}_mean_over_seeds": float(mean[k]) for k in _COVERAGE_ERRORS})
                cls.update({f"{k}_std_over_seeds": float(std[k]) for k in _COVERAGE_ERRORS})
                lines.append(f"| {seq} {SEED_ROW} | {_COVERAGE_LABELS[name]} | {frames} | "
                             + " | ".join(_pct_or_deg(k, mean[k], std[k])
                                          for k in _COVERAGE_ERRORS) + " |")
            entry[name] = cls
    text = "\n".join(lines)
    write_text(out / "coverage.md", text + "\n")
    write_json(out / "coverage.json", doc)
    return text


def _pct_or_deg(key: str, value: float, std: float | None = None) -> str:
    """A coverage cell: degrees as they are, fractions in percent; '-' for no frames."""
    if not np.isfinite(value):
        return "-"
    k = 1.0 if key == "dq_mean_deg" else 100.0
    return f"{k * value:.2f}" + ("" if std is None else f" ± {k * std:.2f}")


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
