"""ChiNet: shapes, the LN-LSTM, statefulness, training behaviour, checkpoints."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from chinet import ChiNetError
from chinet.augment import perturb_rotation, rotation_homography, zoom
from chinet.checkpoint import load_checkpoint, load_config
from chinet.data import to_tensor
from chinet.losses import UncertaintyWeights, stage2_loss
from chinet.model import ChiNet, LNLSTMCell, NetConfig
from chinet.predict import Predictor, outputs_to_poses
from chinet.stages import stage_list
from chinet.train import Trainer
from chinet.viewsphere import balanced_plan, viewing_directions, viewsphere_cells
from labkit.core import geometry as geo

TINY = NetConfig(width=0.125, hidden=16, n_classes=5)


@pytest.mark.parametrize("modality, channels", [("rgbt", 4), ("rgb", 3), ("lwir", 1)])
@pytest.mark.parametrize("arch", ["drcnn", "cnn"])
@pytest.mark.parametrize("hw", [(48, 64), (77, 101)])
def test_any_input_size_gives_the_right_shapes(modality, channels, arch, hw):
    m = ChiNet(NetConfig(modality=modality, arch=arch, width=0.125, hidden=16, n_classes=5))
    x = torch.randn(2, 3, channels, *hw)
    out = m(x)
    assert out["t"].shape == (2, 3, 3) and out["r6"].shape == (2, 3, 6)
    assert m(x, head="cls")["logits"].shape == (2, 3, 5)
    T = outputs_to_poses(out["t"], out["r6"])
    np.testing.assert_allclose(T[..., :3, :3] @ np.swapaxes(T[..., :3, :3], -1, -2),
                               np.broadcast_to(np.eye(3), (2, 3, 3, 3)), atol=1e-6)


def test_ln_lstm_zoneout_is_deterministic_in_eval_and_random_in_training():
    torch.manual_seed(0)
    cell = LNLSTMCell(8, 16, 0.15, 0.15)
    x = torch.randn(4, 8)
    s = (torch.randn(4, 16), torch.randn(4, 16))
    cell.eval()
    np.testing.assert_array_equal(cell(x, s)[0].detach(), cell(x, s)[0].detach())
    cell.train()
    assert not torch.equal(cell(x, s)[0], cell(x, s)[0])
    # Evaluation uses the expectation of the zoneout mask: h = p h_old + (1 - p) h_new.
    cell.eval()
    cell.zh = 0.0
    h_new = cell(x, s)[0]
    cell.zh = 0.15
    torch.testing.assert_close(cell(x, s)[0], 0.15 * s[0] + 0.85 * h_new)


def test_windows_with_carried_state_equal_the_whole_sequence():
    torch.manual_seed(1)
    m = ChiNet(TINY).eval()
    x = torch.randn(1, 12, 4, 48, 64)
    whole = m(x)
    state, parts = None, []
    for a in range(0, 12, 4):
        o = m(x[:, a:a + 4], state=state)
        state = o["state"]
        parts.append(o["t"])
    torch.testing.assert_close(torch.cat(parts, 1), whole["t"])
    # keep_state_at gives the state after `stride` steps of an overlapping window.
    o = m(x[:, :8], keep_state_at=4)
    o2 = m(x[:, 4:8], state=o["kept"])
    torch.testing.assert_close(o2["t"], o["t"][:, 4:8])


def test_position_skip_head_starts_at_the_per_frame_position():
    torch.manual_seed(3)
    m = ChiNet(NetConfig(width=0.125, hidden=16, n_classes=5, position_skip=True)).eval()
    x = torch.randn(1, 5, 4, 48, 64)
    assert not torch.allclose(m(x)["t"], m(x, head="cnn")["t"])
    m.position_head_from_cnn()
    rnn = m(x)
    torch.testing.assert_close(rnn["t"], m(x, head="cnn")["t"])
    # The LSTM's share is zero, not frozen: its weights get a gradient at the first step.
    rnn["t"].sum().backward()
    assert m.heads["rnn_t"].weight.grad[:, :16].abs().sum() > 0


@pytest.mark.integration  # trains for several seconds
def test_tiny_overfits_32_frames_and_uncertainty_weights_move():
    torch.manual_seed(2)
    rng = np.random.default_rng(0)
    m = ChiNet(NetConfig(width=0.125, hidden=16, arch="cnn", dropout=0.0))
    x = torch.randn(32, 1, 4, 48, 64)
    R = geo.axis_angle_to_matrix(rng.normal(0, 0.5, (32, 3)))
    r6 = torch.tensor(geo.matrix_to_sixd(R), dtype=torch.float32)[:, None]
    t = torch.tensor(rng.uniform([-0.3, -0.3, 1], [0.3, 0.3, 4], (32, 3)),
                     dtype=torch.float32)[:, None]
    w = UncertaintyWeights(2)
    opt = torch.optim.Adam(list(m.parameters()) + list(w.parameters()), lr=3e-3)
    first = None
    for _ in range(250):
        out = m(x, head="cnn")
        loss, parts = stage2_loss(out["r6"], r6, out["t"], t, w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        plain = parts["rot6"] + parts["pos_m"]
        first = first or plain
    assert plain < first / 10
    assert (w.s.detach().abs() > 0.01).all()


def test_rotation_augmentation_keeps_labels_consistent():
    rng = np.random.default_rng(3)
    K = np.array([[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])
    T = geo.make_transform(geo.axis_angle_to_matrix(np.array([0.2, -0.3, 0.1])),
                           [0.05, -0.02, 2.0])
    pts = rng.uniform(-0.3, 0.3, (10, 3))
    img = np.zeros((48, 64, 3), np.uint8)
    img[20:28, 28:36] = 255
    rgb, _, T2 = perturb_rotation(img, np.zeros((48, 64), np.uint16), T, K, 3.0, rng)
    R_p = T2[:3, :3] @ T[:3, :3].T
    H = rotation_homography(K, R_p)
    uv = geo.project_points(geo.transform_points(T, pts), K)
    uv_h = np.column_stack([uv, np.ones(10)]) @ H.T
    uv_new = geo.project_points(geo.transform_points(T2, pts), K)
    np.testing.assert_allclose(uv_h[:, :2] / uv_h[:, 2:], uv_new, atol=1e-9)
    # The bright square moved where the homography sends its centre.
    c = H @ [31.5, 23.5, 1.0]
    ys, xs = np.nonzero(rgb[..., 0] > 128)
    assert abs(xs.mean() - c[0] / c[2]) < 1.0 and abs(ys.mean() - c[1] / c[2]) < 1.0


def test_zoom_augmentation_moves_the_target_along_its_line_of_sight():
    """Exact for a flat target facing the camera: the new label projects every point to
    u0 + s (u - u0), and the warped image agrees; the viewing direction is unchanged."""
    K = np.array([[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])
    T = geo.make_transform(np.eye(3), [0.1, -0.05, 2.0])
    pts = np.random.default_rng(5).uniform(-0.2, 0.2, (10, 3)) * [1, 1, 0]
    img = np.zeros((48, 64, 3), np.uint8)
    u0 = K @ (T[:3, 3] / T[2, 3])
    img[int(u0[1]) - 4:int(u0[1]) + 4, int(u0[0]) - 4:int(u0[0]) + 4] = 255
    s = 1.5
    rgb, _, T2 = zoom(img, np.zeros((48, 64), np.uint16), T, K, s)
    uv = geo.project_points(geo.transform_points(T, pts), K)
    uv2 = geo.project_points(geo.transform_points(T2, pts), K)
    np.testing.assert_allclose(uv2, u0[:2] + s * (uv - u0[:2]), atol=1e-9)
    np.testing.assert_allclose(viewing_directions(T2[None]), viewing_directions(T[None]))
    assert abs((rgb[..., 0] > 128).sum() / (img[..., 0] > 128).sum() - s * s) < 0.3


def test_augmentation_keeps_the_thermal_background_at_its_level():
    """Borders brought in by zoom and rotation, dropped pixels and the contrast change all
    leave the masked background at its recorded level (here 5000, not 0)."""
    from chinet.augment import augment

    K = np.array([[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])
    T = geo.make_transform(np.eye(3), [0.0, 0.0, 2.0])
    lwir = np.full((48, 64), 5000, np.uint16)
    lwir[20:28, 28:36] = 7000  # the target
    rgb = np.zeros((48, 64, 3), np.uint8)
    cfg = {"contrast": 0.4, "dropout_p": 0.05, "rot_deg": 5.0}
    for seed in range(5):
        _, out, _ = augment(rgb, lwir, T, K, cfg, np.random.default_rng(seed), scale=0.6,
                            lwir_background=5000)
        # Nothing colder than the background (a 0 border or dropout would be), and the
        # background itself stays exactly at its level; the target survives.
        assert out.min() == 5000 and (out == 5000).sum() > 40 * 50 and out.max() > 6500


def test_rgb_drop_blanks_the_visible_image_and_leaves_the_rest_alone():
    from chinet.augment import photometric

    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    lwir = rng.integers(5000, 8000, (24, 32), dtype=np.uint16)
    cfg = {"brightness": 0.2, "contrast": 0.2, "noise": 0.02, "dropout_p": 0.01}
    _, kept_lwir = photometric(rgb, lwir, cfg, np.random.default_rng(9))
    out_rgb, out_lwir = photometric(rgb, lwir, {**cfg, "rgb_drop_p": 1.0},
                                    np.random.default_rng(9))
    # The same draws as without the key, then the drop's own.
    assert not out_rgb.any()
    np.testing.assert_array_equal(out_lwir, kept_lwir)
    drops = [not photometric(rgb, lwir, {**cfg, "rgb_drop_p": 0.3},
                             np.random.default_rng(seed))[0].any() for seed in range(60)]
    assert 0.15 < np.mean(drops) < 0.45
    kept = [photometric(rgb, lwir, {**cfg, "rgb_drop_p": 0.3}, np.random.default_rng(seed))[0]
            for seed in range(60)]
    assert all(np.array_equal(k, photometric(rgb, lwir, cfg, np.random.default_rng(seed))[0])
               for seed, k in enumerate(kept) if k.any())


def test_rgb_gamma_is_one_tone_curve_per_frame_drawn_on_both_sides_of_one():
    from chinet.augment import photometric

    rgb = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    lwir = np.full((16, 16), 6000, np.uint16)
    gammas = []
    for seed in range(40):
        out, out_lwir = photometric(rgb, lwir, {"rgb_gamma": 1.0}, np.random.default_rng(seed))
        # The curve's exponent, read from one mid-grey pixel, must explain every pixel.
        gamma = np.log(out[8, 0, 0] / 255.0) / np.log(128 / 255.0)
        expected = 255.0 * (rgb / 255.0) ** gamma
        assert np.abs(out - expected).max() <= 1.5
        np.testing.assert_array_equal(out_lwir, lwir)
        gammas.append(gamma)
    assert 0.49 < min(gammas) < 0.8 and 1.3 < max(gammas) < 2.01
    cfg = {"brightness": 0.2, "noise": 0.02}
    bright = photometric(rgb, lwir, cfg, np.random.default_rng(3))[1]
    np.testing.assert_array_equal(
        photometric(rgb, lwir, {**cfg, "rgb_gamma": 1.0}, np.random.default_rng(3))[1], bright)


def test_temporal_loss_costs_the_jumps_not_a_constant_error():
    from chinet.losses import temporal_loss

    rng = np.random.default_rng(2)
    r6, t = rng.normal(size=(3, 8, 6)), rng.normal(size=(3, 8, 3)) + [0, 0, 3]
    offset = torch.tensor(r6 + 0.3), torch.tensor(t + [0.1, -0.2, 0.5])
    assert float(temporal_loss(*offset, torch.tensor(r6), torch.tensor(t))) < 1e-12
    r6_hat, t_hat = r6.copy(), t.copy()
    r6_hat[:, 5:] *= -1  # a flip for the window's last three frames
    t_hat[:, 5:, 2] += 0.4  # and a range step with it
    expected = np.mean([np.linalg.norm((r6_hat[b, k + 1] - r6_hat[b, k]) - (r6[b, k + 1]
                                       - r6[b, k])) for b in range(3) for k in range(7)])
    expected += 0.4 * 3 / 21 / 2.0
    got = temporal_loss(torch.tensor(r6_hat), torch.tensor(t_hat), torch.tensor(r6),
                        torch.tensor(t), position_scale=2.0)
    assert float(got) == pytest.approx(expected, rel=1e-9)


def test_viewsphere_balanced_plan():
    rng = np.random.default_rng(4)
    ang = rng.uniform(0, 2 * np.pi, 400)
    T = geo.make_transform(geo.axis_angle_to_matrix(np.stack([0 * ang, 0 * ang, ang], 1)),
                           np.stack([0 * ang, 0 * ang, rng.uniform(1, 4, 400)], 1))
    idx, labels, classes = balanced_plan(T, 600, 30, 30, 3, rng)
    assert len(np.unique(labels)) == len(classes) and np.bincount(labels).std() <= 1
    assert set(np.unique(viewsphere_cells(T[idx], 30, 30))) == set(classes)


@pytest.fixture(scope="module")
def trainable(tmp_path_factory, mini_masked):
    """A copy of the mini dataset with truth poses and the masking done on them."""
    return shutil.copytree(mini_masked, tmp_path_factory.mktemp("chinet") / "CITY")


def test_resume_reproduces_the_next_epoch_exactly(trainable, tmp_path):
    cfg = load_config("tiny", {"stage2.epochs_cnn": 2, "stage2.epochs_rnn": 2})
    stages = stage_list("2", "drcnn")
    full = Trainer(trainable, ["00", "02"], cfg, tmp_path / "a", progress=False).run(stages)
    t = Trainer(trainable, ["00", "02"], cfg, tmp_path / "b", progress=False)
    assert t.run(stages, stop_after=3)["stopped"]
    resumed = Trainer(trainable, ["00", "02"], cfg, tmp_path / "b", progress=False).run(
        stages, resume=True)
    assert resumed["history"][0]["loss"] == full["history"][3]["loss"]
    # Another config would not continue this run's training: refused, naming the key.
    other = load_config("tiny", {"stage2.epochs_cnn": 2, "stage2.epochs_rnn": 2,
                                 "stage2.window": cfg["stage2"]["window"] + 1})
    with pytest.raises(ChiNetError, match="stage2.window"):
        Trainer(trainable, ["00", "02"], other, tmp_path / "b", progress=False).run(
            stages, resume=True)
    p = Predictor(tmp_path / "b" / "model.pt")
    from chinet.data import load_sequence

    seq = load_sequence(trainable, "03", tuple(p.size))
    T = p.predict_sequence(seq.rgb, seq.lwir)
    p.reset()
    T1 = np.stack([p.step(a, b) for a, b in zip(seq.rgb, seq.lwir, strict=True)])
    np.testing.assert_allclose(T1, T, atol=1e-5)
    # The DRCNN's per-frame CNN heads: each frame on its own, through Stage 2's heads.
    cnn = Predictor(tmp_path / "b" / "model.pt", head="cnn")
    T_cnn = cnn.predict_sequence(seq.rgb, seq.lwir)
    with torch.no_grad():
        x = torch.stack([cnn._input(a, b) for a, b in zip(seq.rgb[:5], seq.lwir[:5],
                                                           strict=True)])
        f = cnn.model.cnn(x)
        t = cnn.model.heads["cnn_t"](f) * cnn.model.position_scale_m
        R = geo.sixd_to_matrix(cnn.model.heads["cnn_r6"](f).double().numpy())
    np.testing.assert_allclose(T_cnn[:5, :3, 3], t.double().numpy(), atol=1e-5)
    np.testing.assert_allclose(T_cnn[:5, :3, :3], R, atol=1e-5)
    assert np.abs(T_cnn[:, :3, 3] - T[:, :3, 3]).max() > 1e-3
    with pytest.raises(ChiNetError, match="heads"):
        Predictor(tmp_path / "b" / "model.pt", head="lstm")


def test_frame_store_and_workers_leave_the_training_bit_exact(trainable, tmp_path):
    """Frames decoded into memory and made in the training process, or mapped from the
    frame store and made by 2 DataLoader workers: the same weights, bit for bit, through
    every stage (Stage 3 with a trainable CNN, whose windows the workers make too)."""
    import torch

    from chinet.data import DataOptions

    cfg = load_config("tiny", {"stage1.epochs": 1, "stage2.epochs_cnn": 1,
                               "stage2.epochs_rnn": 1, "stage3.epochs": 1,
                               "stage3.train_cnn": True})
    stages = stage_list("1,2,3", "drcnn")
    runs = {}
    for name, data in (("memory", DataOptions(0, None)),
                       ("store", DataOptions(2, tmp_path / "store"))):
        t = Trainer(trainable, ["00", "02"], cfg, tmp_path / f"run_{name}", progress=False,
                    data=data)
        assert isinstance(t.seqs[0].rgb, np.memmap) == (name == "store")
        t.run(stages)
        runs[name] = torch.load(tmp_path / f"run_{name}" / "model.pt", weights_only=True)["model"]
    assert len(list((tmp_path / "store").iterdir())) == 2  # one entry per sequence
    a, b = runs["memory"], runs["store"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_after_an_interrupt_anywhere_is_bit_exact(trainable, tmp_path, monkeypatch):
    """Ctrl-C at a random step of every stage, then --resume, each time from a fresh
    process state: the final weights equal an uninterrupted run's bit for bit (the
    interrupted epoch is redone from the last epoch-end checkpoint, RNG included)."""
    import torch

    from chinet.stages import StageSteps

    cfg = load_config("tiny")
    stages = stage_list("1,2,3", "drcnn")
    Trainer(trainable, ["00", "02"], cfg, tmp_path / "full", progress=False).run(stages)
    rng = np.random.default_rng(7)
    calls = {"stage": None, "n": 0, "at": None}
    originals = {m: getattr(StageSteps, m) for m in ("_frame_loss", "_sequence_step")}

    def counting(method):
        def step(self, stage, *args):
            if stage == calls["stage"]:
                calls["n"] += 1
                if calls["n"] == calls["at"]:
                    raise KeyboardInterrupt
            return originals[method](self, stage, *args)
        return step

    for m in originals:
        monkeypatch.setattr(StageSteps, m, counting(m))
    for stage in stages:
        calls.update(stage=stage, n=0, at=int(rng.integers(1, 4)))
        with pytest.raises(KeyboardInterrupt):
            Trainer(trainable, ["00", "02"], cfg, tmp_path / "cut", progress=False).run(
                stages, resume=True)
    calls["stage"] = None
    Trainer(trainable, ["00", "02"], cfg, tmp_path / "cut", progress=False).run(
        stages, resume=True)
    a = torch.load(tmp_path / "full" / "model.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "cut" / "model.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("change", [{"net.position_skip": True, "net.hidden": 24},
                                    {"stage3.lr": 0.003}])
def test_a_run_started_after_a_shared_stage_equals_training_it_from_the_start(
        trainable, tmp_path, change):
    """A config that changes only later stages, started from another run's end of the
    last stage it shares, trains bit for bit what it trains from scratch: each epoch's
    draws depend only on (seed, stage, epoch), and the recurrent part's sizes leave the
    CNN's initial weights alone."""
    from chinet.config import first_changed_stage

    base_cfg, cfg = load_config("tiny"), load_config("tiny", change)
    stages = stage_list("1,2,3", "drcnn")
    first = first_changed_stage(base_cfg, cfg)
    assert first == ("s2_rnn" if "net.hidden" in change else "s3")
    Trainer(trainable, ["00", "02"], base_cfg, tmp_path / "base", progress=False,
            keep_stage_ends=True).run(stages)
    Trainer(trainable, ["00", "02"], cfg, tmp_path / "full", progress=False).run(stages)
    shared = Trainer(trainable, ["00", "02"], cfg, tmp_path / "shared", progress=False)
    last_shared = stages[stages.index(first) - 1]
    shared.start_after(tmp_path / "base" / f"end_{last_shared}.pt")
    shared.run(stages, resume=True)
    a = torch.load(tmp_path / "full" / "model.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "shared" / "model.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    import pandas as pd

    log_full = pd.read_csv(tmp_path / "full" / "metrics.csv")
    log_shared = pd.read_csv(tmp_path / "shared" / "metrics.csv")
    np.testing.assert_array_equal(log_shared["loss"], log_full["loss"])
    # A run whose earlier stages differ is refused, naming the module.
    other = Trainer(trainable, ["00", "02"], load_config("tiny", {"net.width": 0.25}),
                    tmp_path / "other", progress=False)
    with pytest.raises(ChiNetError, match="shape"):
        other.start_after(tmp_path / "base" / "end_s2_cnn.pt")


def test_all_stages_run_and_bad_checkpoints_are_refused(trainable, tmp_path):
    from tests.conftest import run_cli

    r = run_cli(["chinet.cli", "--data", str(trainable), "--config", "tiny", "--out",
                 str(tmp_path / "run"), "--train", "00,01,02", "-q"])
    assert r.returncode == 0, r.stderr
    run = tmp_path / "run"
    assert (run / "model.pt").is_file() and (run / "loss_s3.png").is_file()
    # Each stage's fit to its own training frames: in metrics.csv (the stage's last row)
    # and the summary line; the tiny config does not fit them, and says so.
    import pandas as pd

    m = pd.read_csv(run / "metrics.csv")
    last = m.groupby("stage").tail(1).set_index("stage")
    assert last.train_dtr.notna().all() and last.train_att_deg.drop("s1").notna().all()
    assert "training frames after s3: dt_r" in r.stdout
    assert "does not fit its own training frames" in r.stdout
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x80\x04garbage")
    with pytest.raises(ChiNetError, match="bad.pt"):
        load_checkpoint(bad)
    import pickle

    class Evil:
        def __reduce__(self):
            return (print, ("executed",))

    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps({"model": Evil(), "net": {}}))
    with pytest.raises(ChiNetError, match="evil.pt"):
        load_checkpoint(evil)
    r = run_cli(["chinet.cli", "--data", str(trainable), "--config", "nope", "--out",
                 str(tmp_path / "x")])
    assert r.returncode == 2 and "nope" in r.stderr and "Traceback" not in r.stderr
    r = run_cli(["chinet.cli", "--data", str(trainable), "--config", "tiny", "--modality",
                 "rgb", "--set", "augment.rgb_drop_p=0.2", "--out", str(tmp_path / "x")])
    assert r.returncode == 2 and "rgb_drop_p" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_matches_the_streaming_predictor(trainable, tmp_path, fmt):
    """The exported step, driven by hand with its state carried, reproduces Predictor.step
    frame by frame on real frames (an independent path through the same weights)."""
    from chinet.cli import export_main
    from chinet.data import load_sequence

    # The position head reads the CNN features too, as in the demo's config.
    cfg = load_config("tiny", {"stage2.epochs_cnn": 1, "stage2.epochs_rnn": 1,
                               "net.position_skip": True})
    Trainer(trainable, ["00"], cfg, tmp_path / "run", progress=False).run(
        stage_list("2", "drcnn"))
    ckpt = tmp_path / "run" / "model.pt"
    out = tmp_path / f"model.{fmt}"
    assert export_main(["--checkpoint", str(ckpt), "--format", fmt, "--out", str(out)]) == 0
    p = Predictor(ckpt)
    seq = load_sequence(trainable, "03", tuple(p.size))
    # The exported model takes the network input: the thermal normalised with the
    # checkpoint's own offset and scale (chinet-export prints them).
    x = to_tensor(seq.rgb[:5], seq.lwir[:5], "rgbt", p.lwir_norm)
    hidden, layers = p.model.rnn.hidden, len(p.model.rnn.cells)
    h = c = np.zeros((layers, 1, hidden), np.float32)
    if fmt == "torchscript":
        step = torch.jit.load(str(out))

        def run(img, h, c):
            return [o.detach().numpy() for o in step(torch.from_numpy(img), torch.from_numpy(h),
                                            torch.from_numpy(c))]
    else:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])

        def run(img, h, c):
            return sess.run(None, {"image": img, "h": h, "c": c})
    for k in range(5):
        t, r6, h, c = run(x[k:k + 1].numpy(), h, c)
        T = p.step(seq.rgb[k], seq.lwir[k])
        np.testing.assert_allclose(t[0], T[:3, 3], atol=1e-4)
        np.testing.assert_allclose(geo.sixd_to_matrix(r6[0].astype(np.float64)), T[:3, :3],
                                   atol=1e-4)
    assert export_main(["--checkpoint", str(tmp_path / "none.pt"), "--out",
                        str(tmp_path / "x.ts")]) == 2
    assert not (tmp_path / "x.ts").exists()


def test_distributed_training_under_torchrun(trainable, tmp_path):
    """Two CPU processes (gloo) under torchrun: rank 0 alone writes the run folder, one
    metrics row per epoch, and the result loads."""
    out = tmp_path / "ddp"
    r = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
         "2", "-m", "chinet.cli", "--data", str(trainable), "--config", "tiny", "--train",
         "00,02", "--stages", "2", "--device", "cpu", "--out", str(out), "-q"],
        capture_output=True, text=True, timeout=600,
        env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 + 2  # header, s2_cnn and s2_rnn epochs of the tiny config
    Predictor(out / "model.pt")


def test_training_labels_follow_the_refined_poses(trainable):
    """load_sequence: 'auto' takes SS/poses_refined.csv (labkit mask --refine cut the
    masks at those poses) over poses.csv; 'refined' without the file is a clear error."""
    from chinet.data import load_sequence
    from labkit.core.dataset import read_poses, write_poses

    refined = trainable / "03" / "poses_refined.csv"
    with pytest.raises(ChiNetError, match="mask --refine"):
        load_sequence(trainable, "03", (64, 48), poses="refined")
    track = read_poses(trainable / "03" / "poses.csv")
    track.T_ct[:, 0, 3] += 0.01
    write_poses(refined, track)
    try:
        seq = load_sequence(trainable, "03", (64, 48))
        np.testing.assert_allclose(seq.T_ct, track.T_ct)
        plain = load_sequence(trainable, "03", (64, 48), poses="ingest")
        np.testing.assert_allclose(seq.T_ct[:, 0, 3] - plain.T_ct[:, 0, 3], 0.01, atol=1e-6)
    finally:
        refined.unlink()


def test_seeds_train_one_run_each_and_eval_reports_their_spread(trainable, tmp_path):
    import json

    from tests.conftest import run_cli

    run = tmp_path / "runs" / "s"
    r = run_cli(["chinet.cli", "--data", str(trainable), "--config", "tiny", "--out", str(run),
                 "--train", "00", "--stages", "2", "--seeds", "0,1", "--set",
                 "stage2.epochs_cnn=1", "--set", "stage2.epochs_rnn=1", "-q"])
    assert r.returncode == 0, r.stderr
    assert (run / "seed0" / "model.pt").is_file() and (run / "seed1" / "model.pt").is_file()
    assert load_config(run / "seed1" / "config.yaml")["seed"] == 1
    out = tmp_path / "res"
    r = run_cli(["eval.cli", "--seq", f"{trainable.name}/03", "--run", str(run), "--data-root",
                 str(trainable.parent), "--out", str(out)])
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    key = f"{trainable.name}/03"
    per_seed = [m[f"{key} [seed{s}]"]["dq_mean_deg"] for s in (0, 1)]
    assert per_seed[0] != per_seed[1]  # the seed took effect
    assert m[key]["seeds"] == [0, 1]
    assert m[key]["dq_mean_deg_mean_over_seeds"] == pytest.approx(np.mean(per_seed))
    assert m[key]["dq_mean_deg_std_over_seeds"] == pytest.approx(np.std(per_seed, ddof=1))
    assert "mean over seeds" in (out / "table.md").read_text()
    assert " ± " in (out / "table.md").read_text() and "\\pm" in (out / "table.tex").read_text()
    # Each seed's row is what evaluating that seed's checkpoint alone gives.
    r = run_cli(["eval.cli", "--seq", key, "--checkpoint", str(run / "seed1" / "model.pt"),
                 "--data-root", str(trainable.parent), "--out", str(tmp_path / "one")])
    one = json.loads((tmp_path / "one" / "metrics.json").read_text())[key]
    assert one["dq_mean_deg"] == pytest.approx(per_seed[1], abs=1e-9)


def test_a_repeated_seed_is_refused(tmp_path):
    from tests.conftest import run_cli

    r = run_cli(["chinet.cli", "--data", str(tmp_path), "--config", "tiny", "--out",
                 str(tmp_path / "run"), "--seeds", "0,1,0"])
    assert r.returncode == 2 and "named twice" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


def test_the_paper_config_trains_one_short_epoch_of_each_stage_on_cpu(trainable, tmp_path):
    """The paper's network (Darknet-19 at full width, 2 x 1000 LSTM units) and stage
    settings, on a small input and a few samples, so the GPU config cannot rot unseen."""
    cfg = load_config("paper", {"device": "cpu", "input.width": 64, "input.height": 42,
                                "stage1.epochs": 1, "stage1.samples": 16, "stage1.batch": 8,
                                "stage2.epochs_cnn": 1, "stage2.epochs_rnn": 1,
                                "stage2.batch": 8, "stage2.chunk_lengths": [8],
                                "stage3.epochs": 1})
    assert cfg["net"]["width"] == 1.0 and cfg["net"]["hidden"] == 1000
    result = Trainer(trainable, ["00"], cfg, tmp_path / "paper", progress=False).run(
        stage_list("1,2,3", "drcnn"))
    stages = [h["stage"] for h in result["history"]]
    assert {"s1", "s3"} <= set(stages) and any(s.startswith("s2") for s in stages)
    assert all(np.isfinite(h["loss"]) for h in result["history"])
    p = Predictor(tmp_path / "paper" / "model.pt")
    from chinet.data import load_sequence

    seq = load_sequence(trainable, "03", tuple(p.size))
    T = p.predict_sequence(seq.rgb[:4], seq.lwir[:4])
    assert T.shape == (4, 4, 4) and np.isfinite(T).all()


def _scaled_copy(src, dst, factor):
    """The dataset with every length times ``factor`` (poses, the CAD's keypoints): the
    images are the same, since a camera cannot tell a 1:4 mock-up at 3 m from a full-size
    target at 12 m."""
    import json

    from labkit.core.dataset import PoseTrack, read_poses, write_poses

    shutil.copytree(src, dst)
    for s in ("00", "01", "02", "03"):
        for f in ("poses.csv", "poses_lwir.csv"):
            tr = read_poses(dst / s / f)
            T = tr.T_ct.copy()
            T[:, :3, 3] *= factor
            write_poses(dst / s / f, PoseTrack(tr.frame, tr.t, T, tr.valid))
    kp = json.loads((dst / "cad" / "keypoints.json").read_text())
    kp["points"] = {k: [v * factor for v in p] for k, p in kp["points"].items()}
    (dst / "cad" / "keypoints.json").write_text(json.dumps(kp))
    return dst


def _fit(ds, out):
    from chinet.data import load_sequence
    from eval.metrics import frame_errors
    from labkit.core.dataset import read_poses

    Trainer(ds, ["00"], load_config("tiny"), out, progress=False).run(
        stage_list("1,2,3", "drcnn"))
    p = Predictor(out / "model.pt")
    seq = load_sequence(ds, "03", tuple(p.size))
    T = p.predict_sequence(seq.rgb, seq.lwir)
    gt = read_poses(ds / "03" / "poses.csv")
    ok = gt.valid & seq.has_image
    err = frame_errors(T[ok], gt.T_ct[ok])
    return float(err["dtr"].mean()), float(err["dq"].mean()), float(err["dt"].mean())


def test_any_scale_trains_to_the_same_range_normalised_errors(trainable, tmp_path):
    """Positions are learned in units of the training set's median range, and every loss,
    clamp and stopping rule is range-normalised: the mini capture (targets at 1-4 m) with
    every length x8 and x64 (up to 250 m; the original is then the x1/64 of the last)
    trains the tiny config to exactly the original's range-normalised errors.  Powers of
    two, so that no float rounds differently: poses.csv keeps 9 decimals, which x8 keeps
    exact and x1/8 would not, and a rounding difference grows through training into a
    seed-sized spread.  (Before, the position head started 2 m ahead and Stage 2 weighed
    metres, whatever the scale.)"""
    base = _fit(trainable, tmp_path / "x1")
    for factor in (8.0, 64.0):
        ds = _scaled_copy(trainable, tmp_path / f"x{factor:g}" / trainable.name, factor)
        dtr, dq, dt = _fit(ds, tmp_path / f"run{factor:g}")
        assert dtr == pytest.approx(base[0], rel=1e-5), factor
        assert dq == pytest.approx(base[1], rel=1e-5), factor
        assert dt == pytest.approx(base[2] * factor, rel=1e-5), factor


def test_summary_line_warns_only_when_the_training_frames_are_not_fitted():
    from chinet.cli import _summary_line

    fitted = {"history": [], "model": "m.pt", "fit": {"s3": {"train_dtr": 0.02,
                                                             "train_att_deg": 1.5}}}
    assert "dt_r 2.0 %, dq 1.50 deg" in _summary_line(fitted)
    assert "warning" not in _summary_line(fitted)
    fitted["fit"]["s3"]["train_dtr"] = 0.5
    assert "does not fit its own training frames" in _summary_line(fitted)


def test_input_size_keeps_the_camera_aspect_and_K_follows():
    from chinet.data import input_camera, input_size
    from labkit.core.camera import Camera

    cfg = load_config("cpu")
    square = Camera(640, 640, np.array([[800.0, 0, 319.5], [0, 800, 319.5], [0, 0, 1]]))
    assert input_size(cfg, square) == (186, 186)
    assert input_size({"input": {**cfg["input"], "keep_aspect": False}}, square) == (186, 122)
    city = Camera(744, 490, np.array([[900.0, 0, 371.5], [0, 900, 244.5], [0, 0, 1]]))
    assert input_size(cfg, city) == (186, 122)
    # K at the input size projects a point where the full-size K does, scaled.
    K, s = input_camera(square, (186, 186))
    p = np.array([0.1, -0.2, 2.0])
    full = square.K @ p / p[2]
    small = K @ p / p[2]
    np.testing.assert_allclose(small[:2], (full[:2] + 0.5) * s - 0.5)
