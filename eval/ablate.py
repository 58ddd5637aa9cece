"""``chinet-ablate``: the paper's three comparisons on a dataset's train/test split.

The paper (Experimental Results, ASTOS/06) compares, on the CNN alone unless stated:

* ``stages``: Stage 2 only for E and for 2E epochs (S2-E, S2-2E), S1+S2, S1+S2+S3 (RGB);
* ``recurrence``: CNN vs DRCNN, both S1+S2 (RGB);
* ``modality``: RGB vs RGBT, CNN, S1+S2.

Each variant is a ``chinet-train`` run under ``--runs`` (resumable: a finished run is not
retrained; S1+S2+S3 continues from a copy of S1+S2, which is what training it from scratch
would compute first).  Each study writes a table, overlaid error-vs-time plots, and a
verdict with the numbers into ``--out``/STUDY/, and ``--out``/verdicts.md collects them.

``--compare NAME:KEY=VALUE,...`` studies a user's own config changes (the DRCNN, RGBT, all
stages) against the base config, paired by seed: a change that begins at a later stage
continues from the base run's end of the last stage they share, which is bit for bit what
training it from scratch would compute first.
"""

from __future__ import annotations

import argparse
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chinet.cli import parse_overrides, parse_seeds
from eval import EvalError
from eval import metrics as M
from eval import report as R
from eval.sequences import ground_truth, lighting_spans, predict_checkpoint
from labkit.core.clitools import configure_logging, run_cli
from labkit.core.fileio import atomic_path, write_json


@dataclass(frozen=True)
class Variant:
    """One training run: stages ('1,2,3'), arch, modality, Stage 2 epoch factor."""

    name: str
    stages: str
    arch: str = "cnn"
    modality: str = "rgb"
    s2_factor: float = 1.0
    continues: str | None = None  # run folder to copy and resume from


VARIANTS = {
    "S2-E": Variant("S2-E", "2"),
    "S2-2E": Variant("S2-2E", "2", s2_factor=2.0),
    "S1,S2": Variant("S1,S2", "1,2"),
    "S1,S2,S3": Variant("S1,S2,S3", "1,2,3", continues="S1,S2"),
    "DRCNN S1,S2": Variant("DRCNN S1,S2", "1,2", arch="drcnn"),
    "RGBT S1,S2": Variant("RGBT S1,S2", "1,2", modality="rgbt"),
}
STUDIES = {
    "stages": ["S2-E", "S2-2E", "S1,S2", "S1,S2,S3"],
    "recurrence": ["S1,S2", "DRCNN S1,S2"],
    "modality": ["S1,S2", "RGBT S1,S2"],
}


def spike_count(dt: np.ndarray) -> int:
    """Frames whose position error exceeds 3x the sequence's median (the paper's 'spikes')."""
    return int((dt > 3 * np.median(dt)).sum()) if len(dt) else 0


def folder(name: str) -> str:
    return name.replace(",", "").replace(" ", "_")


def _run_folder(runs: Path, name: str, seed: int | None) -> Path:
    return runs / folder(name) if seed is None else runs / folder(name) / f"seed{seed}"


def epoch_overrides(config: str, epochs_scale: float, s2_factor: float = 1.0) -> dict:
    """Every stage's epochs times ``epochs_scale`` (Stage 2's CNN step also times
    ``s2_factor``), at least 1, as --set overrides of ``config``."""
    from chinet.checkpoint import load_config

    base = load_config(config)
    return {"stage1.epochs": max(1, round(base["stage1"]["epochs"] * epochs_scale)),
            "stage2.epochs_cnn": max(1, round(base["stage2"]["epochs_cnn"] * epochs_scale *
                                              s2_factor)),
            "stage2.epochs_rnn": max(1, round(base["stage2"]["epochs_rnn"] * epochs_scale)),
            "stage3.epochs": max(1, round(base["stage3"]["epochs"] * epochs_scale))}


def write_study(out: Path, rows: dict[str, dict], spread: dict[str, dict] | None,
                curves: dict, title: str, spans) -> tuple:
    """A study's table (mean over seeds; with ``spread``, its std too), table files and
    overlaid error-vs-time plot; returns (table, std table or None)."""
    def frame(values):
        df = R.table_frame({n: {k: r[k] for k in M.SUMMARY_KEYS} for n, r in values.items()},
                           mean_row=False)
        df.index.name = "variant"
        return df

    df, std = frame(rows), (frame(spread) if spread is not None else None)
    R.write_tables(out, df, std)
    R.plot_errors(out, curves, title, spans)
    return df, std


def finished(model: Path, cfg: dict, modality: str) -> bool:
    """Whether ``model`` is a finished run of this config; a run of another config in its
    place (a --runs folder reused with another --set or --config) is refused."""
    from chinet.checkpoint import load_checkpoint, require_same_training

    if not model.is_file():
        return False
    require_same_training(model, load_checkpoint(model), cfg, modality)
    return True


def train_variant(v: Variant, data: Path, train: list[str], config: str, runs: Path,
                  epochs_scale: float, progress: bool, seed: int | None = None) -> Path:
    """Train (or resume, or skip when finished) one variant (with ``seed``: the config's
    seed replaced, in RUNS/VARIANT/seedS); returns its model.pt."""
    from chinet.checkpoint import load_config
    from chinet.stages import stage_list
    from chinet.train import Trainer

    out = _run_folder(runs, v.name, seed)
    overrides = epoch_overrides(config, epochs_scale, v.s2_factor)
    if seed is not None:
        overrides["seed"] = seed
    cfg = load_config(config, overrides)
    model = out / "model.pt"
    if finished(model, cfg, v.modality):
        return model
    if v.continues and not (out / "checkpoint.pt").is_file():
        src = _run_folder(runs, v.continues, seed)
        out.mkdir(parents=True, exist_ok=True)
        for f in ("checkpoint.pt", "metrics.csv"):
            shutil.copy(src / f, out / f)
    Trainer(data, train, cfg, out, v.modality, v.arch, progress=progress).run(
        stage_list(v.stages, v.arch), resume=True)
    return model


def evaluate(model: Path, data: Path, seq: str, head: str | None = None
             ) -> tuple[np.ndarray, dict, dict]:
    """Per-frame errors on the test sequence: (times s, errors, summary incl. spikes and
    per-lighting means); head: the pose heads to read (default: the model's own)."""
    gt = ground_truth(data, seq, "auto")
    est = predict_checkpoint(model, data, seq, gt, head)
    ok = gt.valid & np.isfinite(est).all((1, 2))
    err = M.frame_errors(est[ok], gt.T_ct[ok])
    t = gt.t[ok] - gt.t[0]
    row = M.summarize(err, int((~ok).sum()))
    row["dt_p95_m"] = float(np.percentile(err["dt"], 95))
    row["spikes"] = spike_count(err["dt"])
    for s, e, label in lighting_spans(data, seq, gt.t - gt.t[0]):
        sel = (t >= s) & (t <= e)
        if sel.any():
            row[f"{label}_dtr_mean"] = float(err["dtr"][sel].mean())
            row[f"{label}_dq_mean_deg"] = float(err["dq"][sel].mean())
            row[f"{label}_range_bias"] = float(err["dr"][sel].mean())
    return t, err, row


def _pct(a: float, b: float) -> str:
    return f"{100 * (b - a) / a:+.0f} %"


def verdict(study: str, rows: dict[str, dict]) -> str:
    """One paragraph per study: the paper's claim, whether it reproduces, the numbers."""
    def d(name):
        r = rows[name]
        return (f"{name}: dt_r {100 * r['dtr_mean']:.2f} %, dq {r['dq_mean_deg']:.2f} deg, "
                f"p95 dt {r['dt_p95_m']:.3f} m, {r['spikes']:.3g} spikes")

    details = " " + "; ".join(d(n) for n in STUDIES[study]) + "."
    if study == "stages":
        base = min(("S2-E", "S2-2E"), key=lambda n: rows[n]["esa_mean"])
        s12, s123 = rows["S1,S2"], rows["S1,S2,S3"]
        s1_helps = s12["esa_mean"] < rows[base]["esa_mean"]
        s3_helps = s123["esa_mean"] < s12["esa_mean"]
        return (f"Does Stage 1 lower the error? {'Yes' if s1_helps else 'No'}: S1,S2 vs the "
                f"better Stage-2-only run ({base}): ESA score "
                f"{_pct(rows[base]['esa_mean'], s12['esa_mean'])}. Does Stage 3 improve "
                f"it further? {'Yes' if s3_helps else 'No'}: "
                f"{_pct(s12['esa_mean'], s123['esa_mean'])}." + details)
    if study == "recurrence":
        c, r = rows["S1,S2"], rows["DRCNN S1,S2"]
        if c["spikes"] == 0:
            answer = (f"Not tested: the CNN shows no spikes on this sequence (0 frames above "
                      f"3x its median position error; DRCNN {r['spikes']:.3g})")
        else:
            answer = (f"{'Yes' if r['spikes'] < c['spikes'] else 'No'}: spikes "
                      f"{c['spikes']:.3g} -> {r['spikes']:.3g}")
        return (f"Does the LSTM remove position-error spikes? {answer}. p95 position error "
                f"{c['dt_p95_m']:.3f} -> {r['dt_p95_m']:.3f} m, mean position error "
                f"{_pct(c['dt_mean_m'], r['dt_mean_m'])}, mean attitude error "
                f"{_pct(c['dq_mean_deg'], r['dq_mean_deg'])} (the paper saw the position "
                f"error halve and the attitude error grow by 0.5-1 deg)." + details)
    a, b = rows["S1,S2"], rows["RGBT S1,S2"]
    better = b["esa_mean"] < a["esa_mean"]
    return (f"Does RGBT beat RGB? {'Yes' if better else 'No'}: mean position error "
            f"{_pct(a['dt_mean_m'], b['dt_mean_m'])}, mean attitude error "
            f"{_pct(a['dq_mean_deg'], b['dq_mean_deg'])} (the paper: -80 % and -50 %)."
            f"{lighting_note(a, b)}" + details)


def lighting_note(a: dict, b: dict) -> str:
    """' In the sunlight half: ...; in the eclipse half: ...' from two evaluate() rows that
    both have the simulator's lighting spans; '' otherwise."""
    parts = [f"in the {half} half: dt_r {100 * a[f'{half}_dtr_mean']:.2f} -> "
             f"{100 * b[f'{half}_dtr_mean']:.2f} %, dq {a[f'{half}_dq_mean_deg']:.2f} -> "
             f"{b[f'{half}_dq_mean_deg']:.2f} deg, range bias "
             f"{100 * a[f'{half}_range_bias']:+.2f} -> {100 * b[f'{half}_range_bias']:+.2f} %"
             for half in ("sunlight", "eclipse")
             if f"{half}_dtr_mean" in a and f"{half}_dtr_mean" in b]
    return f" {'; '.join(parts)}.".replace(" in", " In", 1) if parts else ""


# The comparisons each study's verdict rests on, and the number compared (the recurrence
# study: the paper's three claims, spikes, position and attitude).
FINDINGS = {"stages": [("S2-E", "S1,S2", "esa_mean"), ("S1,S2", "S1,S2,S3", "esa_mean")],
            "recurrence": [("S1,S2", "DRCNN S1,S2", k)
                           for k in ("spikes", "dtr_mean", "dq_mean_deg")],
            "modality": [("S1,S2", "RGBT S1,S2", "esa_mean")]}


def spread_note(pairs, rows: dict[str, dict], spread: dict[str, dict], seeds: int) -> str:
    """Whether each gap ((variant a, variant b, metric) in ``pairs``) exceeds the seeds'
    spread: only then is it a finding."""
    parts = []
    for a, b, key in pairs:
        gap = rows[b][key] - rows[a][key]
        noise = max(spread[a][key], spread[b][key])
        found = abs(gap) > noise
        parts.append(f"{a} -> {b}: {key} {rows[a][key]:.4g} ± {spread[a][key]:.2g} -> "
                     f"{rows[b][key]:.4g} ± {spread[b][key]:.2g}, a gap of {gap:+.3g} "
                     f"{'beyond' if found else 'within'} the seeds' spread ({noise:.2g}): "
                     f"{'a finding' if found else 'not a finding'}")
    return f" Over {seeds} seeds (mean ± std): " + "; ".join(parts) + "."


def _over_seeds(runs: list[tuple]) -> tuple[dict, dict]:
    """Per-seed evaluate() results -> (mean row, std row over seeds, ddof 1)."""
    keys = set.intersection(*(set(r[2]) for r in runs))
    mean = {k: float(np.mean([r[2][k] for r in runs])) for k in keys}
    std = {k: float(np.std([r[2][k] for r in runs], ddof=1)) if len(runs) > 1 else float("nan")
           for k in keys}
    return mean, std


# -- --compare: a user's config changes against the base config ----------------------------
COMPARE_STAGES = ("s1", "s2_cnn", "s2_rnn", "s3")  # the DRCNN's stages, all of them
COMPARE_MODALITY = "rgbt"  # what every --compare run trains on
COMPARED = ("dtr_mean", "dq_mean_deg")
# The base read through its per-frame CNN heads (Stage 2's, which the DRCNN keeps): a row
# of every comparison, so each shows what the LSTM adds.
BASE_CNN = "base, CNN heads"


def parse_compare(text: str) -> tuple[str, dict]:
    """'NAME:KEY=VALUE,KEY=VALUE' -> (NAME, overrides); a comma starts a new pair only
    before a KEY=, so a [list] value may hold commas."""
    name, sep, sets = text.partition(":")
    if not sep or not re.fullmatch(r"[\w.-]+", name.strip()) or not sets.strip():
        raise EvalError(f"--compare {text!r}: expected NAME:KEY=VALUE[,KEY=VALUE...], e.g. "
                        "no_skip:net.position_skip=false (NAME: letters, digits, _ . -)")
    if name.strip() == "base":
        raise EvalError(f"--compare {text!r}: 'base' is the base config's own name")
    return name.strip(), parse_overrides(re.split(r",(?=\s*[\w.]+=)", sets), "--compare")


def train_compared(data: Path, train: list[str], cfg: dict, out: Path, progress: bool,
                   base: tuple[dict, Path] | None = None) -> Path:
    """Train (or resume, or skip when finished) one run of all the DRCNN's stages; returns
    its model.pt.  base: (the base config, its run folder), whose stage ends a variant
    starts after; without it this is the base run, which keeps its stage ends."""
    from chinet.config import first_changed_stage
    from chinet.train import Trainer

    model = out / "model.pt"
    if finished(model, cfg, COMPARE_MODALITY):
        return model
    trainer = Trainer(data, train, cfg, out, modality=COMPARE_MODALITY, progress=progress,
                      keep_stage_ends=base is None)
    if base is not None and not (out / "checkpoint.pt").is_file():
        first = first_changed_stage(base[0], cfg)
        shared = COMPARE_STAGES[:COMPARE_STAGES.index(first)]
        end = base[1] / f"end_{shared[-1]}.pt" if shared else None
        if end is not None and end.is_file():
            print(f"[ablate]   {', '.join(shared)} shared with base", flush=True)
            trainer.start_after(end)
        elif end is not None:
            print(f"[ablate]   {end} is missing (a base run trained elsewhere): training "
                  "every stage", flush=True)
    trainer.run(list(COMPARE_STAGES), resume=True)
    return model


def paired_note(base: list[dict], variant: list[dict], seeds: list) -> str:
    """Per seed, variant minus base, for each compared metric: how many seeds it lowers,
    and the mean and std of the differences."""
    parts = []
    for key in COMPARED:
        d = np.array([v[key] - b[key] for b, v in zip(base, variant, strict=True)])
        scale, unit = (100, " points") if key == "dtr_mean" else (1, " deg")
        per_seed = " / ".join(f"{scale * x:+.2f}" for x in d)
        std = f" ± {scale * d.std(ddof=1):.2f}" if len(d) > 1 else ""
        parts.append(f"{key} {per_seed} (seeds {', '.join(map(str, seeds))}), mean "
                     f"{scale * d.mean():+.2f}{std}{unit}, lower on {int((d < 0).sum())} of "
                     f"{len(d)}")
    return " Paired by seed (variant - base): " + "; ".join(parts) + "."


def compare_study(args, variants: list[tuple[str, dict]], seeds: list) -> str:
    """Train the base and each variant on every seed, evaluate them on the test sequence,
    write --out/compare/ and return its verdicts.md section."""
    from chinet.checkpoint import load_config

    train = [s.strip() for s in args.train.split(",") if s.strip()]
    base_over = {**epoch_overrides(args.config, args.epochs_scale),
                 **parse_overrides(args.set or [])}
    configs = {"base": base_over, **{n: {**base_over, **o} for n, o in variants}}
    if len(configs) != len(variants) + 1:
        raise EvalError("--compare: each variant needs its own NAME")
    # Every config is checked before anything trains.
    cfgs = {seed: {name: load_config(args.config, {**over, **(
        {} if seed is None else {"seed": seed})}) for name, over in configs.items()}
        for seed in seeds}
    for name in configs:
        if name != "base" and cfgs[seeds[0]][name] == cfgs[seeds[0]]["base"]:
            raise EvalError(f"--compare {name}: changes nothing against the base config")
    per_seed: dict[str, list] = {n: [] for n in [*configs, BASE_CNN]}
    for seed in seeds:
        base = (cfgs[seed]["base"], _run_folder(args.runs / "compare", "base", seed))
        for name, cfg in cfgs[seed].items():
            print(f"[ablate] compare {name}" + ("" if seed is None else f", seed {seed}"),
                  flush=True)
            model = train_compared(args.data, train, cfg,
                                   _run_folder(args.runs / "compare", name, seed),
                                   not args.quiet, None if name == "base" else base)
            per_seed[name].append(evaluate(model, args.data, args.test))
            if name == "base":
                per_seed[BASE_CNN].append(evaluate(model, args.data, args.test, "cnn"))
    rows, spread = {}, {}
    for name, runs in per_seed.items():
        rows[name], spread[name] = _over_seeds(runs)
    out = args.out / "compare"
    gt = ground_truth(args.data, args.test, "auto")
    df, std = write_study(out, rows, spread if len(seeds) > 1 else None,
                          {n: per_seed[n][0][:2] for n in configs},
                          f"{args.data.name}/{args.test}: compare",
                          lighting_spans(args.data, args.test, gt.t - gt.t[0]))
    verdicts = {}
    for name, over in variants:
        change = ", ".join(f"{k}={v}" for k, v in over.items())
        text = f"{name} ({change}) against base:"
        if len(seeds) > 1:
            text += spread_note([("base", name, k) for k in COMPARED], rows, spread,
                                len(seeds))
        text += paired_note([r[2] for r in per_seed["base"]],
                            [r[2] for r in per_seed[name]], seeds)
        text += lighting_note(rows["base"], rows[name])
        verdicts[name] = text
    write_json(out / "verdict.json", {"study": "compare", "verdicts": verdicts, "rows": rows,
                                      "std_over_seeds": spread, "seeds": seeds,
                                      "base_set": base_over,
                                      "variants": {n: o for n, o in variants}})
    section = f"## compare\n\n{R.markdown(df, std)}\n\n" + "\n\n".join(verdicts.values())
    print(f"\n{section}")
    return section + "\n"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="chinet-ablate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset folder, e.g. data/CITY")
    ap.add_argument("--train", default="00,01,02")
    ap.add_argument("--test", default="03")
    ap.add_argument("--config", default="cpu", help="chinet-train config (tiny, cpu, paper)")
    ap.add_argument("--epochs-scale", type=float, default=1.0,
                    help="multiply every stage's epochs (E = the config's Stage 2 epochs)")
    ap.add_argument("--studies", help="the paper's comparisons to run (default: "
                    "stages,recurrence,modality; none with --compare)")
    ap.add_argument("--compare", action="append", metavar="NAME:KEY=VALUE,...",
                    help="a config change to compare with the base config, paired by seed "
                    "(DRCNN, RGBT, all stages), e.g. no_skip:net.position_skip=false "
                    "(repeatable); runs in RUNS/compare/, results in OUT/compare/")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override an entry of the base config for --compare (repeatable)")
    ap.add_argument("--seeds", metavar="S,S,...",
                    help="train every variant once per seed (RUNS/VARIANT/seedS) and give each "
                    "verdict with the spread over seeds (e.g. 0,1,2)")
    ap.add_argument("--runs", type=Path, default=Path("runs/ablations"))
    ap.add_argument("--out", type=Path, default=Path("results/ablations"))
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.verbose)
    variants = [parse_compare(c) for c in args.compare or []]
    studies_text = args.studies if args.studies is not None else (
        "" if variants else ",".join(STUDIES))
    studies = [s.strip() for s in studies_text.split(",") if s.strip()]
    unknown = [s for s in studies if s not in STUDIES]
    if unknown:
        raise EvalError(f"--studies: unknown {', '.join(unknown)} (use {', '.join(STUDIES)})")
    train = [s.strip() for s in args.train.split(",") if s.strip()]
    needed = list(dict.fromkeys(n for s in studies for n in STUDIES[s]))
    seeds = parse_seeds(args.seeds) if args.seeds else [None]
    verdicts = [compare_study(args, variants, seeds)] if variants else []
    results, spread = {}, {}
    for name in needed:
        v = VARIANTS[name]
        per_seed = []
        for seed in seeds:
            print(f"[ablate] {name}: train ({v.arch}, {v.modality}, stages {v.stages}"
                  + ("" if seed is None else f", seed {seed}") + ")", flush=True)
            model = train_variant(v, args.data, train, args.config, args.runs,
                                  args.epochs_scale, not args.quiet, seed)
            per_seed.append(evaluate(model, args.data, args.test))
        mean, spread[name] = _over_seeds(per_seed)
        results[name] = (*per_seed[0][:2], mean)
    gt = ground_truth(args.data, args.test, "auto")
    spans = lighting_spans(args.data, args.test, gt.t - gt.t[0])
    for study in studies:
        out = args.out / study
        rows = {n: results[n][2] for n in STUDIES[study]}
        df, std = write_study(out, rows, {n: spread[n] for n in rows} if len(seeds) > 1
                              else None, {n: results[n][:2] for n in STUDIES[study]},
                              f"{args.data.name}/{args.test}: {study}", spans)
        text = verdict(study, rows)
        if len(seeds) > 1:
            text += spread_note(FINDINGS[study], rows, spread, len(seeds))
        write_json(out / "verdict.json", {"study": study, "verdict": text, "rows": rows,
                                          "std_over_seeds": {n: spread[n] for n in rows},
                                          "seeds": seeds})
        verdicts.append(f"## {study}\n\n{R.markdown(df, std)}\n\n{text}\n")
        print(f"\n## {study}\n{R.markdown(df, std)}\n{text}")
    with atomic_path(args.out / "verdicts.md") as tmp:
        tmp.write_text(f"# Ablations: {args.data.name}, train {args.train}, test "
                       f"{args.test}, config {args.config} x{args.epochs_scale:g}\n\n"
                       + "\n".join(verdicts))
    print(f"wrote {args.out}/ (verdicts.md; per study table.md/.csv/.tex, metrics.json, "
          "error_vs_time.png, verdict.json)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("chinet-ablate", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
