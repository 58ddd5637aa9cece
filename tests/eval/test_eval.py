"""Evaluation: metrics by hand, tables, association, chinet-eval, and the whole pipeline."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from eval import EvalError
from eval import metrics as M
from eval import report as R
from labkit.core import geometry as geo
from labkit.core.dataset import PoseTrack, read_poses, write_poses
from labkit.core.trajectory import write_tum
from tests.conftest import run_cli


def test_metrics_hand_computed_and_double_cover():
    T_gt = geo.make_transform(np.eye(3), [[0.0, 0.0, 2.0]])
    q = np.array([[np.cos(np.radians(5)), 0, np.sin(np.radians(5)), 0]])  # 10 deg about y
    T_est = geo.pose_to_transform([[0.3, 0.0, 2.4]], q)
    e = M.frame_errors(T_est, T_gt)
    assert e["dt"][0] == pytest.approx(0.5)
    assert e["dtr"][0] == pytest.approx(0.25)
    assert e["dq"][0] == pytest.approx(10.0)
    assert e["esa"][0] == pytest.approx(0.25 + np.radians(10))
    assert e["dr"][0] == pytest.approx(np.hypot(0.3, 2.4) / 2.0 - 1)  # too far: > 0
    # q and -q are the same attitude.
    T_neg = geo.pose_to_transform([[0.0, 0.0, 2.0]], -np.array([[1.0, 0, 0, 0]]))
    assert M.frame_errors(T_neg, T_gt)["dq"][0] == pytest.approx(0.0, abs=1e-6)
    s = M.summarize({"dt": np.array([1.0, 3.0]), "dtr": np.array([0.1, 0.3]),
                     "dr": np.array([-0.1, 0.05]), "dq": np.array([2.0, 4.0]),
                     "esa": np.array([0.2, 0.4])}, 5)
    assert s["dt_mean_m"] == 2.0 and s["dq_median_deg"] == 3.0 and s["excluded_frames"] == 5
    assert s["range_bias"] == pytest.approx(-0.025)
    with pytest.raises(EvalError):
        M.summarize({k: np.zeros(0) for k in ("dt", "dtr", "dr", "dq", "esa")}, 0)


def test_range_bias_is_the_line_of_sight_part_of_the_error():
    """Every estimate 5 % too far along its own line of sight: dr = +0.05 and dtr = 0.05 on
    each frame; moved across the line of sight instead, by the same distance: dr about 0
    (second order) while dtr stays 0.05."""
    rng = np.random.default_rng(0)
    t = rng.uniform([-0.5, -0.5, 1.0], [0.5, 0.5, 4.0], (50, 3))
    T_gt = geo.make_transform(np.tile(np.eye(3), (50, 1, 1)), t)
    far = M.frame_errors(geo.make_transform(T_gt[:, :3, :3], 1.05 * t), T_gt)
    np.testing.assert_allclose(far["dr"], 0.05, atol=1e-12)
    np.testing.assert_allclose(far["dtr"], 0.05, atol=1e-12)
    across = np.cross(t, rng.normal(size=(50, 3)))
    across *= 0.05 * (np.linalg.norm(t, axis=1) / np.linalg.norm(across, axis=1))[:, None]
    side = M.frame_errors(geo.make_transform(T_gt[:, :3, :3], t + across), T_gt)
    np.testing.assert_allclose(side["dtr"], 0.05, atol=1e-12)
    np.testing.assert_allclose(side["dr"], np.sqrt(1 + 0.05**2) - 1, atol=1e-12)


def test_training_coverage_is_the_nearest_attitude_at_the_frames_range():
    """Against scipy's rotation distance: training frames at 5, 20 and 50 deg from the test
    attitude, the nearest of them also twice as far away (out of the range window)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    base = Rotation.random(random_state=4)
    axes = rng.normal(size=(4, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    turns = Rotation.from_rotvec(axes * np.radians([[2.0], [20.0], [50.0], [5.0]]))
    train_rot = turns * base
    ranges = np.array([4.0, 2.1, 1.9, 2.0])  # the 2 deg frame is at twice the range
    T_train = geo.make_transform(train_rot.as_matrix(), ranges[:, None] * [[0.0, 0.0, 1.0]])
    T_test = geo.make_transform(base.as_matrix()[None], [[0.1, 0.0, 2.0]])
    near = M.training_coverage(T_test, T_train)
    expected = np.degrees((train_rot[3] * base.inv()).magnitude())
    assert near[0] == pytest.approx(expected, abs=1e-9) and near[0] == pytest.approx(5.0)
    assert M.training_coverage(T_test, T_train[:1])[0] == np.inf  # none at its range
    errors = {"dtr": np.array([0.01, 0.02, 0.05]), "dq": np.array([1.0, 2.0, 9.0]),
              "dr": np.array([0.0, -0.01, -0.04])}
    summary = M.coverage_summary(errors, np.array([3.0, 10.0, np.inf]))
    assert summary["near"] == {"frames": 1, "dtr_mean": 0.01, "dq_mean_deg": 1.0,
                               "range_bias": 0.0}
    assert summary["between"]["frames"] == 1 and summary["far"]["dq_mean_deg"] == 9.0


def test_tables_round_trip(tmp_path):
    rows = {"CITY/03": dict(zip(M.SUMMARY_KEYS,
                                [0.1, 0.2, 0.01, 0.02, -0.01, 5.0, 4.0, 0.1, 300, 3], strict=True)),
            "CITY/02": dict(zip(M.SUMMARY_KEYS,
                                [0.3, 0.2, 0.03, 0.02, 0.02, 7.0, 6.0, 0.2, 300, 0], strict=True))}
    df = R.table_frame(rows)
    R.write_tables(tmp_path, df)
    back = R.read_table_csv(tmp_path / "table.csv")
    np.testing.assert_allclose(back.loc["CITY/03"].to_numpy(float),
                               df.loc["CITY/03"].to_numpy(float), rtol=1e-5)
    assert back.loc["mean", "dt_mean_m"] == pytest.approx(0.2)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert set(m["CITY/03"]) == set(M.SUMMARY_KEYS) and m["CITY/03"]["frames"] == 300
    assert "\\toprule" in (tmp_path / "table.tex").read_text()


def test_association_with_offsets_and_gaps():
    t_gt = np.arange(0, 1, 0.1)
    t_est = np.concatenate([np.arange(0, 0.45, 0.1), np.arange(0.7, 1, 0.1)]) + 0.004
    gi, ei = M.associate(t_gt, t_est, 0.01)
    np.testing.assert_array_equal(gi, [0, 1, 2, 3, 4, 7, 8, 9])
    np.testing.assert_allclose(t_est[ei] - t_gt[gi], 0.004)
    with pytest.raises(EvalError, match="another clock"):
        M.associate(t_gt, t_est + 100, 0.01)
    with pytest.raises(EvalError, match="empty"):
        M.associate(t_gt, np.zeros(0), 0.01)


def test_external_predictions_and_bad_inputs(mini_copy, tmp_path):
    gt = read_poses(mini_copy / "truth" / "03" / "poses.csv")
    est = gt.T_ct.copy()
    est[:, 0, 3] += 0.1
    write_tum(tmp_path / "est.tum", PoseTrack(gt.frame, gt.t + 0.003, est, gt.valid))
    out = tmp_path / "res"
    r = run_cli(["eval.cli", "--seq", "CITY/03", "--predictions", str(tmp_path / "est.tum"),
                 "--data-root", str(mini_copy.parent), "--gt", "truth", "--out", str(out),
                 "--train", "00,01,02"])
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())["CITY/03"]
    assert m["dt_mean_m"] == pytest.approx(0.1, abs=1e-6) and m["dq_mean_deg"] < 1e-3
    coverage = json.loads((out / "coverage.json").read_text())["CITY/03"]
    assert sum(coverage[c]["frames"] for c in M.COVERAGE_CLASSES) == m["frames"]
    assert (out / "error_vs_time.png").is_file() and (out / "error_vs_time.pdf").is_file()
    write_poses(tmp_path / "empty.csv", PoseTrack(gt.frame[:0], gt.t[:0], est[:0],
                                                  gt.valid[:0]))
    for extra, msg in ((["--predictions", str(tmp_path / "empty.csv"), "--gt", "truth"],
                        "empty"),
                       (["--predictions", str(tmp_path / "est.tum"), "--gt", "ingest"],
                        "labkit ingest"),
                       (["--predictions", str(tmp_path / "est.tum"), "--gt", "truth",
                         "--train", "00,09"], "no sequence 09")):
        r = run_cli(["eval.cli", "--seq", "CITY/03", "--data-root", str(mini_copy.parent),
                     "--out", str(tmp_path / "x"), *extra])
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr
    r = run_cli(["eval.cli", "--seq", "CITY/09", "--predictions", str(tmp_path / "est.tum"),
                 "--data-root", str(mini_copy.parent)])
    assert r.returncode == 2 and "sequences here" in r.stderr


def test_whole_pipeline_on_mini(mini_ingested, tmp_path):
    """synth -> calibrate -> ingest (fixtures: the commands write the same bytes,
    tests/capture/test_import.py) -> align -> mask -> train (tiny) -> eval."""
    dataset = Path(shutil.copytree(mini_ingested, tmp_path / "data" / "CITY"))
    ds = str(dataset)
    for cmd in (["align", "--data", ds, "-q"], ["mask", "--data", ds, "-q"]):
        r = run_cli(["labkit.apps.cli", *cmd])
        assert r.returncode == 0, (cmd, r.stderr)
    r = run_cli(["chinet.cli", "--data", ds, "--config", "tiny", "--out",
                 str(tmp_path / "run"), "-q"])
    assert r.returncode == 0, r.stderr
    r = run_cli(["eval.cli", "--seq", "CITY/03", "--run", str(tmp_path / "run"),
                 "--data-root", str(dataset.parent), "--out", str(tmp_path / "res")])
    assert r.returncode == 0, r.stderr
    for f in ("table.md", "table.csv", "table.tex", "metrics.json", "error_vs_time.png",
              "frames.png", "predictions_CITY_03.csv"):
        assert (tmp_path / "res" / f).is_file(), f
    # The same model read through its per-frame CNN heads.
    r = run_cli(["eval.cli", "--seq", "CITY/03", "--run", str(tmp_path / "run"), "--heads",
                 "cnn", "--data-root", str(dataset.parent), "--out", str(tmp_path / "cnn")])
    assert r.returncode == 0, r.stderr
    rnn, cnn = (json.loads((tmp_path / d / "metrics.json").read_text())["CITY/03"]
                for d in ("res", "cnn"))
    assert rnn["frames"] == cnn["frames"] and rnn["dt_mean_m"] != cnn["dt_mean_m"]
    # The run recorded its training sequences: every evaluated frame is in one coverage class.
    coverage = json.loads((tmp_path / "res" / "coverage.json").read_text())["CITY/03"]
    assert sum(coverage[c]["frames"] for c in M.COVERAGE_CLASSES) == rnn["frames"]
    # The thermal input blanked to its background: the same frames, other poses; blanking
    # is refused for poses that another estimator already made.
    r = run_cli(["eval.cli", "--seq", "CITY/03", "--run", str(tmp_path / "run"), "--blank",
                 "lwir", "--data-root", str(dataset.parent), "--out", str(tmp_path / "bl")])
    assert r.returncode == 0, r.stderr
    blank = json.loads((tmp_path / "bl" / "metrics.json").read_text())["CITY/03"]
    assert blank["frames"] == rnn["frames"] and blank["dt_mean_m"] != rnn["dt_mean_m"]
    r = run_cli(["eval.cli", "--seq", "CITY/03", "--blank", "rgb", "--predictions",
                 str(tmp_path / "res" / "predictions_CITY_03.csv"), "--data-root",
                 str(dataset.parent), "--out", str(tmp_path / "bl2")])
    assert r.returncode == 2 and "--blank" in r.stderr and not (tmp_path / "bl2").exists()
    r = run_cli(["labkit.apps.cli", "score", "--data", ds, "--json", str(tmp_path / "s.json")])
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["masks"]["03"]["iou_mean"] > 0.97 and s["sync"]["time_offset_err_ms"] < 1.0
    # The paper's three comparisons (tiny config, two training sequences): every study
    # writes its table, plot and verdict; S1,S2,S3 continues from S1,S2.
    r = run_cli(["eval.ablate", "--data", ds, "--config", "tiny", "--train", "00,02",
                 "--test", "03", "--epochs-scale", "0.5", "--runs", str(tmp_path / "abl_runs"),
                 "--out", str(tmp_path / "abl"), "-q"])
    assert r.returncode == 0, r.stderr
    for study in ("stages", "recurrence", "modality"):
        for f in ("table.md", "metrics.json", "error_vs_time.png", "verdict.json"):
            assert (tmp_path / "abl" / study / f).is_file(), (study, f)
    text = (tmp_path / "abl" / "verdicts.md").read_text()
    assert "Does Stage 1 lower the error?" in text and "Does RGBT beat RGB?" in text
    stages = json.loads((tmp_path / "abl" / "stages" / "metrics.json").read_text())
    assert set(stages) == {"S2-E", "S2-2E", "S1,S2", "S1,S2,S3"}
    s123 = (tmp_path / "abl_runs" / "S1S2S3" / "metrics.csv").read_text()
    assert "s3," in s123 and s123.count("s1,") == (tmp_path / "abl_runs" / "S1S2" /
                                                   "metrics.csv").read_text().count("s1,")
    # The run's training sequences count for coverage only while their data is unchanged.
    from eval.sequences import trained_on

    model = tmp_path / "run" / "model.pt"
    assert trained_on(model, dataset) == ["00", "01", "02"]
    poses = read_poses(dataset / "01" / "poses.csv")
    poses.T_ct[0, 0, 3] += 0.001
    write_poses(dataset / "01" / "poses.csv", poses)
    assert trained_on(model, dataset) is None


def test_ablation_verdicts_follow_the_numbers():
    from eval.ablate import spike_count, verdict

    assert spike_count(np.array([1.0, 1, 1, 1, 10])) == 1
    row = {"dt_mean_m": 0.2, "dtr_mean": 0.05, "dq_mean_deg": 4.0, "esa_mean": 0.12,
           "dt_p95_m": 0.5, "spikes": 6}
    calm = dict(row, dt_mean_m=0.1, dt_p95_m=0.2, spikes=1, dq_mean_deg=4.5, esa_mean=0.1)
    v = verdict("recurrence", {"S1,S2": row, "DRCNN S1,S2": calm})
    assert v.startswith("Does the LSTM remove position-error spikes? Yes") and "6 -> 1" in v
    v = verdict("recurrence", {"S1,S2": calm, "DRCNN S1,S2": row})
    assert "spikes? No" in v and "1 -> 6" in v
    v = verdict("recurrence", {"S1,S2": dict(calm, spikes=0), "DRCNN S1,S2": calm})
    assert "spikes? Not tested" in v
    worse = dict(row, esa_mean=0.3, dt_mean_m=0.4, dq_mean_deg=8.0)
    v = verdict("modality", {"S1,S2": row, "RGBT S1,S2": worse})
    assert v.startswith("Does RGBT beat RGB? No") and "+100 %" in v
    halves = {"sunlight_dtr_mean": 0.02, "sunlight_dq_mean_deg": 1.5, "sunlight_range_bias": 0.0,
              "eclipse_dtr_mean": 0.06, "eclipse_dq_mean_deg": 9.5, "eclipse_range_bias": -0.05}
    v = verdict("modality", {"S1,S2": {**row, **halves},
                             "RGBT S1,S2": {**worse, **halves, "eclipse_dq_mean_deg": 4.0}})
    assert "In the sunlight half: dt_r 2.00 -> 2.00 %" in v
    assert ("in the eclipse half: dt_r 6.00 -> 6.00 %, dq 9.50 -> 4.00 deg, range bias "
            "-5.00 -> -5.00 %") in v


def test_ground_truth_refined_is_read_or_clearly_missing(tmp_path):
    """chinet-eval --gt refined reads SS/poses_refined.csv, and names labkit mask --refine
    when it is not there."""
    from eval.sequences import ground_truth

    (tmp_path / "03").mkdir()
    with pytest.raises(EvalError, match="mask --refine"):
        ground_truth(tmp_path, "03", "refined")
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 2, 3] = [2.0, 2.5, 3.0]
    write_poses(tmp_path / "03" / "poses_refined.csv",
                PoseTrack(np.arange(3), np.arange(3) * 0.1, T, np.ones(3, bool)))
    np.testing.assert_allclose(ground_truth(tmp_path, "03", "refined").T_ct, T)


def test_ablation_verdict_counts_a_gap_only_beyond_the_seeds_spread():
    from eval.ablate import FINDINGS, _over_seeds, spread_note

    def run(esa):
        return (None, None, {"esa_mean": esa, "spikes": 0})

    a, sa = _over_seeds([run(1.0), run(1.2), run(1.4)])
    b, sb = _over_seeds([run(1.1), run(1.3), run(1.5)])
    assert sa["esa_mean"] == pytest.approx(0.2)  # ddof 1
    rows, spread = {"S1,S2": a, "RGBT S1,S2": b}, {"S1,S2": sa, "RGBT S1,S2": sb}
    assert "not a finding" in spread_note(FINDINGS["modality"], rows, spread, 3)
    c, sc = _over_seeds([run(0.5), run(0.52), run(0.54)])
    rows["RGBT S1,S2"], spread["RGBT S1,S2"] = c, sc
    note = spread_note(FINDINGS["modality"], rows, spread, 3)
    assert "a finding" in note and "not a finding" not in note


def test_the_recurrence_verdict_weighs_each_of_the_papers_claims_against_the_spread():
    """Spikes, position and attitude each get their own verdict: here the spike gap lies
    within the seeds' spread while the position error rises beyond it."""
    from eval.ablate import FINDINGS, _over_seeds, spread_note

    def run(spikes, dtr, dq):
        return (None, None, {"spikes": spikes, "dtr_mean": dtr, "dq_mean_deg": dq})

    a, sa = _over_seeds([run(6, 0.041, 9.0), run(16, 0.046, 5.0), run(29, 0.051, 3.9)])
    b, sb = _over_seeds([run(5, 0.055, 4.6), run(7, 0.061, 4.9), run(11, 0.066, 5.1)])
    note = spread_note(FINDINGS["recurrence"], {"S1,S2": a, "DRCNN S1,S2": b},
                       {"S1,S2": sa, "DRCNN S1,S2": sb}, 3)
    spikes, dtr, dq = note.split("; ")
    assert "spikes" in spikes and "not a finding" in spikes
    assert "dtr_mean" in dtr and "not a finding" not in dtr and "a finding" in dtr
    assert "dq_mean_deg" in dq and "not a finding" in dq


def test_compare_pairs_config_changes_with_the_base_by_seed(mini_masked, tmp_path):
    """chinet-ablate --compare: the base and each change trained per seed, a change that
    begins at a later stage continuing from the base's end of the stages they share, and
    the verdict paired by seed.  Bad variants exit 2 with one line."""
    ds = str(shutil.copytree(mini_masked, tmp_path / "CITY"))
    common = ["eval.ablate", "--data", ds, "--config", "tiny", "--train", "00,02", "--test",
              "03", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "-q",
              "--epochs-scale", "0.5"]  # one epoch a stage: the pairing is what is tested
    r = run_cli([*common, "--seeds", "0,1", "--compare",
                 "skip:net.position_skip=true,stage2.chunk_lengths=[8, 12],"
                 "stage2.temporal_weight=1.0",
                 "--compare", "s3lr:stage3.lr=0.003"])
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("s1, s2_cnn shared with base") == 2
    assert r.stdout.count("s1, s2_cnn, s2_rnn shared with base") == 2
    v = json.loads((tmp_path / "out" / "compare" / "verdict.json").read_text())
    assert set(v["rows"]) == {"base", "skip", "s3lr", "base, CNN heads"}
    assert v["seeds"] == [0, 1] and v["rows"]["base, CNN heads"] != v["rows"]["base"]
    assert v["variants"]["skip"] == {"net.position_skip": True,
                                     "stage2.chunk_lengths": [8, 12],
                                     "stage2.temporal_weight": 1.0}
    assert "Paired by seed" in v["verdicts"]["skip"] and "of 2" in v["verdicts"]["s3lr"]
    assert "## compare" in (tmp_path / "out" / "verdicts.md").read_text()
    runs = tmp_path / "runs" / "compare"
    base_log = (runs / "base" / "seed1" / "metrics.csv").read_text().splitlines()
    skip_log = (runs / "skip" / "seed1" / "metrics.csv").read_text().splitlines()
    shared = [row for row in base_log if row.startswith(("s1,", "s2_cnn,"))]
    assert shared and skip_log[1:len(shared) + 1] == shared
    assert not any(row.startswith("s1,") for row in skip_log[len(shared) + 1:])
    for bad, msg in (("nocolon", "expected NAME:KEY=VALUE"), ("x:stage1.epoch=3", "epochs"),
                     ("same:stage3.lr=0.001", "changes nothing")):
        r = run_cli([*common, "--compare", bad])
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, bad
    # The same --runs with another base: the finished base runs are not this base's.
    r = run_cli([*common, "--seeds", "0,1", "--set", "stage3.lr=0.002",
                 "--compare", "s3lr:stage3.lr=0.003"])
    assert r.returncode == 2 and "stage3.lr=0.001" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
