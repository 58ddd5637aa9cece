"""ChiNet's three training stages (docs/chinet.md says what is trained and frozen when).

* ``s1``: CNN + class/position heads on the Stage 1 set (balanced viewsphere classes).
* ``s2_cnn``: CNN + CNN pose heads, frame by frame (6D + position, learned weights).
* ``s2_rnn`` (drcnn only): CNN frozen; LSTM + its heads by truncated BPTT on windows of
  ``window`` frames with ``stride``, state carried (detached) from window to window through
  chunks of random length, reset at chunk starts.
* ``s3``: keypoint reprojection refinement of the pose output; step LR decay, early
  stopping on the held-out tail of each training sequence.

Each epoch ends with an atomic checkpoint (model, optimiser, scheduler, stage, epoch, torch
RNG, config, data fingerprint); ``resume`` continues from it exactly.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import math
import os
import time
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import yaml
from tqdm import tqdm

from chinet import ChiNetError
from chinet import losses as L
from chinet.augment import augment
from chinet.data import Sequence, calibration, fingerprint, input_camera, load_sequence, to_tensor
from chinet.model import ChiNet, NetConfig
from chinet.viewsphere import balanced_plan
from labkit import geometry as geo

log = logging.getLogger(__name__)

STAGES = ("s1", "s2_cnn", "s2_rnn", "s3")


def load_config(name_or_path: str, overrides: dict | None = None) -> dict:
    """A shipped config (tiny, cpu, paper) or a YAML file, with dotted overrides."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        text = p.read_text()
    else:
        f = resources.files("chinet") / "configs" / f"{name_or_path}.yaml"
        if not f.is_file():
            raise ChiNetError(f"config {name_or_path!r}: not a YAML file nor one of tiny, cpu, "
                              "paper")
        text = f.read_text()
    cfg = yaml.safe_load(text)
    for key, value in (overrides or {}).items():
        node = cfg
        *path, last = key.split(".")
        for k in path:
            node = node.setdefault(k, {})
        node[last] = value
    return cfg


def save_checkpoint(path: Path, state: dict) -> None:
    """Write a checkpoint atomically (a crash never leaves half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint as data only (``weights_only=True``: a checkpoint is never code)."""
    path = Path(path)
    if not path.is_file():
        raise ChiNetError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for corrupt or unsafe files
        raise ChiNetError(f"{path}: not a readable ChiNet checkpoint ({type(e).__name__}: "
                          f"{str(e).splitlines()[0][:200]})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "net" not in ckpt:
        raise ChiNetError(f"{path}: not a ChiNet checkpoint (no model or net config)")
    return ckpt


def build_model(ckpt: dict) -> ChiNet:
    model = ChiNet(NetConfig(**ckpt["net"]))
    model.load_state_dict(ckpt["model"])
    return model


class Trainer:
    """Runs the stages for one run folder.  Pure training logic; files: the run folder."""

    def __init__(self, dataset: Path, train: list[str], cfg: dict, out: Path,
                 modality: str = "rgbt", arch: str = "drcnn", progress: bool = True):
        self.dataset, self.train, self.cfg, self.out = Path(dataset), train, cfg, Path(out)
        self.modality, self.arch, self.progress = modality, arch, progress
        self.size = (int(cfg["input"]["width"]), int(cfg["input"]["height"]))
        calib = calibration(self.dataset)
        self.K_in, _ = input_camera(calib.rgb, self.size)
        self.seqs: list[Sequence] = [load_sequence(self.dataset, s, self.size) for s in train]
        self.fingerprint = fingerprint(self.dataset, train, self.size)
        from labkit.cad import load_cad

        cad_path = self.dataset / "cad" / "jason1.obj"
        cad = load_cad(cad_path if cad_path.is_file() else "jason1.obj")
        # Under torchrun: one process per device, gradients averaged by DDP; rank 0 writes.
        self.rank, self.world = ((dist.get_rank(), dist.get_world_size())
                                 if dist.is_available() and dist.is_initialized() else (0, 1))
        self.device = resolve_device(cfg.get("device", "auto"))
        if self.world > 1 and self.device.type == "cuda":
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        # bfloat16 autocast on CUDA (no loss scaling needed); full precision on the CPU.
        self.amp = self.device.type == "cuda" and bool(cfg.get("amp", True))
        self.keypoints = torch.tensor(cad.keypoints, dtype=torch.float32, device=self.device)
        # Held-out tail of every training sequence (early stopping, validation metrics).
        vf = float(cfg.get("val_fraction", 0.15))
        self.split = {s.name: int(len(s) * (1 - vf)) for s in self.seqs}
        all_T = np.concatenate([s.T_ct[:self.split[s.name]][s.valid[:self.split[s.name]]]
                                for s in self.seqs])
        if len(all_T) < 8:
            raise ChiNetError("fewer than 8 valid training frames")
        s1 = cfg["stage1"]
        rng = np.random.default_rng(cfg.get("seed", 0))
        self.s1_idx, self.s1_labels, self.classes = balanced_plan(
            all_T, int(s1["samples"]), s1["az_step"], s1["el_step"], int(s1["depth_bins"]), rng)
        self.frames = [(si, i) for si, s in enumerate(self.seqs)
                       for i in range(self.split[s.name]) if s.valid[i]]
        self.val_frames = [(si, i) for si, s in enumerate(self.seqs)
                           for i in range(self.split[s.name], len(s)) if s.valid[i]]
        net = {**cfg["net"], "modality": modality, "arch": arch,
               "n_classes": int(len(self.classes))}
        self.net = net
        torch.manual_seed(cfg.get("seed", 0))
        self.model = ChiNet(NetConfig(**net)).to(self.device)
        if self.device.type == "cuda":
            self.model = self.model.to(memory_format=torch.channels_last)
        self.weights = {"s1": L.UncertaintyWeights(2).to(self.device),
                        "s2": L.UncertaintyWeights(2).to(self.device)}
        self.forward = self.model
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            # Each stage leaves some heads (and the frozen CNN) out of the graph.
            self.forward = DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda"
                else None, find_unused_parameters=True)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out / "checkpoint.pt"
        self._cache: list[tuple[torch.Tensor, np.ndarray]] | None = None

    # -- batches ---------------------------------------------------------------------------
    def _sample(self, si: int, i: int, rng, aug: bool, scale: float | None = None):
        s = self.seqs[si]
        T, rgb, lwir = s.T_ct[i], s.rgb[i], s.lwir[i]
        if aug:
            rgb, lwir, T = augment(rgb, lwir, T, self.K_in, self.cfg["augment"], rng, scale)
        return rgb, lwir, T

    def _frame_batch(self, items, rng, aug: bool, scales=None):
        """Images (B, 1, C, H, W) and labels T_ct (B, 4, 4) of (sequence, frame) items."""
        scales = [None] * len(items) if scales is None else scales
        rgb, lwir, T = zip(*(self._sample(si, i, rng, aug, z) for (si, i), z in
                             zip(items, scales, strict=True)), strict=True)
        x = to_tensor(np.stack(rgb), np.stack(lwir), self.modality)[:, None]
        return x.to(self.device, non_blocking=True), np.stack(T)

    def _labels(self, T: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 4, 4) T_ct -> positions (..., 3) and 6D rotations (..., 6), float32."""
        return (torch.tensor(T[..., :3, 3], dtype=torch.float32, device=self.device),
                torch.tensor(geo.matrix_to_sixd(T[..., :3, :3]), dtype=torch.float32,
                             device=self.device))

    def _autocast(self):
        return torch.autocast("cuda", dtype=torch.bfloat16) if self.amp else \
            contextlib.nullcontext()

    # -- frozen-CNN feature cache ----------------------------------------------------------
    def _cnn_frozen(self, stage: str) -> bool:
        return self.model.rnn is not None and (
            stage == "s2_rnn" or (stage == "s3" and not self.cfg["stage3"].get("train_cnn",
                                                                                 False)))

    @torch.no_grad()
    def _feature_cache(self) -> list[tuple[torch.Tensor, np.ndarray]]:
        """Per sequence: CNN features (copies, N, F) float32 and labels (copies, N, 4, 4).
        Copy 0 is the clean frame, copies 1.. are augmented (``stage2.feature_copies``).  A
        copy's zoom varies slowly along the sequence (a sinusoid of random phase and period),
        so each copy is a plausible capture with another range profile, not frame-to-frame
        jumps in range that no real sequence has.  While the CNN is frozen its features
        never change, so the recurrent stages train on these instead of re-running the CNN:
        hundreds of times cheaper per step, which is what lets the LSTM see enough windows
        on a CPU."""
        if self._cache is not None:
            return self._cache
        copies = 1 + int(self.cfg["stage2"].get("feature_copies", 4))
        rng = np.random.default_rng([self.cfg.get("seed", 0), 7919])
        self.model.cnn.eval()
        cache = []
        z = float(self.cfg["augment"].get("zoom", 0.0))
        for si, s in enumerate(self.seqs):
            feats, labels = [], []
            for c in range(copies):
                f_c, T_c = [], []
                period = rng.uniform(50, 300)
                log_s = np.log1p(z) * rng.uniform(0.3, 1.0) * np.sin(
                    2 * np.pi * np.arange(len(s)) / period + rng.uniform(0, 2 * np.pi))
                for a in range(0, len(s), 64):
                    idx = range(a, min(a + 64, len(s)))
                    x, T = self._frame_batch([(si, i) for i in idx], rng, aug=c > 0,
                                             scales=[float(np.exp(log_s[i])) for i in idx])
                    with self._autocast():
                        f_c.append(self.model.cnn(x[:, 0]).float())
                    T_c.append(T)
                feats.append(torch.cat(f_c))
                labels.append(np.concatenate(T_c))
            cache.append((torch.stack(feats), np.stack(labels)))
        self._cache = cache
        return cache

    # -- stage runners ---------------------------------------------------------------------
    def _scheduler(self, opt, kind: str, steps: int, stage_cfg: dict):
        if kind == "cyclic":
            cycles = int(stage_cfg.get("cycles", 5))
            half = max(1, steps // (2 * cycles))
            return torch.optim.lr_scheduler.CyclicLR(
                opt, base_lr=stage_cfg["lr"] / 10, max_lr=stage_cfg["lr"], step_size_up=half,
                cycle_momentum=False)
        return torch.optim.lr_scheduler.StepLR(opt, stage_cfg.get("step_every", 9),
                                               stage_cfg.get("gamma", 0.5))

    def _params(self, stage: str):
        m = self.model
        if stage == "s1":
            return list(m.cnn.parameters()) + list(m.heads["cls_logits"].parameters()) + \
                list(m.heads["cls_t"].parameters()) + list(self.weights["s1"].parameters())
        if stage == "s2_cnn":
            return list(m.cnn.parameters()) + list(m.heads["cnn_t"].parameters()) + \
                list(m.heads["cnn_r6"].parameters()) + list(self.weights["s2"].parameters())
        if stage == "s2_rnn":
            return list(m.rnn.parameters()) + list(m.heads["rnn_t"].parameters()) + \
                list(m.heads["rnn_r6"].parameters()) + list(self.weights["s2"].parameters())
        head = m.default_head
        ps = list(m.heads[f"{head}_t"].parameters()) + list(m.heads[f"{head}_r6"].parameters())
        if m.rnn is not None:
            ps += list(m.rnn.parameters())
        if self.cfg["stage3"].get("train_cnn", False) or m.rnn is None:
            ps += list(m.cnn.parameters())
        return ps

    def _steps_per_epoch(self, stage: str) -> int:
        c = self.cfg
        if stage == "s1":
            return math.ceil(len(self.s1_idx) / c["stage1"]["batch"])
        if stage == "s2_cnn":
            return math.ceil(len(self.frames) / c["stage2"]["batch"])
        return max(1, math.ceil(len(self.frames) / (self._chunks_per_step() *
                                                    np.mean(c["stage2"]["chunk_lengths"]))))

    def _epoch(self, stage: str, epoch: int, opt, sched) -> dict:
        rng = np.random.default_rng([self.cfg.get("seed", 0), STAGES.index(stage), epoch] +
                                    ([self.rank] if self.world > 1 else []))
        m = self.model
        m.train()
        frozen_cnn = self._cnn_frozen(stage)
        if frozen_cnn:
            m.cnn.eval()  # frozen: batch-norm statistics stay as trained
        totals: dict = {}
        n = 0
        steps = math.ceil(self._steps_per_epoch(stage) / self.world)
        bar = tqdm(range(steps), desc=f"{stage} epoch {epoch + 1}", leave=False,
                   disable=not self.progress or self.rank > 0)
        for _ in bar:
            opt.zero_grad()
            if stage in ("s1", "s2_cnn"):
                loss, parts = self._frame_step(stage, rng)
                if torch.isfinite(loss.detach()):
                    loss.backward()
            else:  # back-propagates window by window itself
                loss, parts = self._sequence_step(stage, rng, frozen_cnn)
            loss = loss.detach()
            if not torch.isfinite(loss):
                raise ChiNetError(f"loss became {float(loss)} in {stage}, epoch {epoch + 1}; "
                                  f"the last good checkpoint is {self.ckpt_path} (lower the "
                                  "learning rate)")
            if self.world > 1:  # the task weights live outside the DDP module
                for w in self.weights.values():
                    if w.s.grad is not None:
                        dist.all_reduce(w.s.grad)
                        w.s.grad /= self.world
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]],
                                           10.0)
            opt.step()
            if isinstance(sched, torch.optim.lr_scheduler.CyclicLR):
                sched.step()
            n += 1
            for k, v in {"loss": float(loss), **parts}.items():
                totals[k] = totals.get(k, 0.0) + v
            bar.set_postfix(loss=f"{float(loss):.3f}")
        if not isinstance(sched, torch.optim.lr_scheduler.CyclicLR):
            sched.step()
        return {k: v / max(n, 1) for k, v in totals.items()}

    def _frame_step(self, stage: str, rng):
        if stage == "s1":
            b = self.cfg["stage1"]["batch"]
            pick = rng.integers(0, len(self.s1_idx), b)
            # s1_idx indexes the training frames in the order of self.frames.
            items = [self.frames[j] for j in self.s1_idx[pick]]
            x, T = self._frame_batch(items, rng, aug=True)
            t, _ = self._labels(T[:, None])
            labels = torch.tensor(self.s1_labels[pick], dtype=torch.long,
                                  device=self.device)[:, None]
            with self._autocast():
                out = self.forward(x, head="cls")
            return L.stage1_loss(out["logits"].float(), labels, out["t"].float(), t,
                                 self.weights["s1"])
        b = self.cfg["stage2"]["batch"]
        items = [self.frames[j] for j in rng.integers(0, len(self.frames), b)]
        x, T = self._frame_batch(items, rng, aug=True)
        t, r6 = self._labels(T[:, None])
        with self._autocast():
            out = self.forward(x, head="cnn")
        return L.stage2_loss(out["r6"].float(), r6, out["t"].float(), t, self.weights["s2"])

    def _chunk(self, rng, length: int):
        """A random chunk: (sequence index, start) whose frames are all valid, within the
        training part."""
        for _ in range(100):
            si = int(rng.integers(0, len(self.seqs)))
            s = self.seqs[si]
            end = self.split[s.name]
            if end <= length:
                length = max(2, end)
            start = int(rng.integers(0, max(1, end - length + 1)))
            if s.valid[start:start + length].all():
                return si, start, length
        return si, start, length

    def _sequence_step(self, stage: str, rng, frozen_cnn: bool):
        """One step over chunks of consecutive frames, window by window with the LSTM state
        carried (detached).  Back-propagates itself; returns (mean loss, parts)."""
        c = self.cfg["stage2"]
        length = int(rng.choice(c["chunk_lengths"]))
        chunks = [self._chunk(rng, length) for _ in range(self._chunks_per_step())]
        length = min(ch[2] for ch in chunks)
        win, stride = int(c["window"]), int(c["stride"])
        cache = self._feature_cache() if frozen_cnn else None
        copies = ([int(rng.integers(0, len(cache[si][0]))) for si, _, _ in chunks]
                  if cache is not None else None)
        state = None
        total, parts_sum = torch.zeros(()), {}
        starts = list(range(0, max(1, length - win + 1), stride))
        n = len(starts)
        for k, w0 in enumerate(starts):
            # The windows' graphs are independent (the carried state is detached), so the
            # gradient of the mean is the sum of per-window gradients: back-propagating each
            # window at once frees its graph, and under DDP only the last one synchronises
            # (one all-reduce per step, whatever the window count of each process).
            sync = self.world == 1 or k == n - 1
            with contextlib.nullcontext() if sync else self.forward.no_sync():
                loss, parts, state = self._window(stage, chunks, copies, cache, w0, state, rng)
                if torch.isfinite(loss.detach()):
                    (loss / n).backward()
            total = total + loss.detach().cpu()
            for key, v in parts.items():
                parts_sum[key] = parts_sum.get(key, 0.0) + v
        return total / n, {key: v / n for key, v in parts_sum.items()}

    def _window(self, stage, chunks, copies, cache, w0, state, rng):
        """Loss of one window of ``stage2.window`` frames at offset w0 of every chunk, from
        ``state``; returns (loss, parts, the state after ``stride`` frames, detached)."""
        c = self.cfg["stage2"]
        win, stride = int(c["window"]), int(c["stride"])
        if cache is not None:
            # Each chunk from one copy: clean or one of its augmented versions.
            feats, T = [], []
            for (si, st, _), copy in zip(chunks, copies, strict=True):
                f_all, T_all = cache[si]
                frames = np.arange(st + w0, st + w0 + win)
                feats.append(f_all[copy, frames])
                T.append(T_all[copy, frames])
            with self._autocast():
                out = self.forward(features=self.model.dropout(torch.stack(feats)),
                                   state=state, keep_state_at=stride)
            t, r6 = self._labels(np.stack(T))
        else:
            items = [(si, st + w0 + j) for si, st, _ in chunks for j in range(win)]
            x, T = self._frame_batch(items, rng, aug=True)
            with self._autocast():
                out = self.forward(x.view(len(chunks), win, *x.shape[2:]), state=state,
                                   keep_state_at=stride)
            t, r6 = self._labels(T.reshape(len(chunks), win, 4, 4))
        r6_hat, t_hat = out["r6"].float(), out["t"].float()
        if stage == "s2_rnn":
            loss, parts = L.stage2_loss(r6_hat, r6, t_hat, t, self.weights["s2"])
        else:
            loss, parts = L.stage3_loss(r6_hat, t_hat, r6, t, self.keypoints, self.K_in)
        kept = out.get("kept")
        state = None if kept is None else [(h.detach().float(), cc.detach().float())
                                           for h, cc in kept]
        return loss, parts, state

    def _chunks_per_step(self) -> int:
        return int(self.cfg["stage2"].get("chunks", max(1, self.cfg["stage2"]["batch"] // 4)))

    @torch.no_grad()
    def validate(self, stage: str) -> dict:
        """Mean position error (m) and attitude error (deg) on the held-out tails, through
        the heads the stage trains (Stage 1: position only), each tail run statefully from
        its first frame."""
        from chinet.predict import outputs_to_poses, predict_frames

        m = self.model
        m.eval()
        head = {"s1": "cls", "s2_cnn": "cnn"}.get(stage, m.default_head)
        cache = self._feature_cache() if self._cnn_frozen(stage) else None
        dt, dq = [], []
        for si, s in enumerate(self.seqs):
            a = self.split[s.name]
            if a >= len(s):
                continue
            # Frames without an image are not fed (they would reset what the LSTM holds).
            idx = a + np.flatnonzero(s.has_image[a:])
            if cache is not None:
                o = m(features=cache[si][0][0, idx][None])
                T_hat = outputs_to_poses(o["t"][0], o["r6"][0])
            else:
                T_hat = predict_frames(m, to_tensor(s.rgb[idx], s.lwir[idx], self.modality),
                                       head=head)
            ok = s.valid[idx]
            T_gt = s.T_ct[idx][ok]
            dt.append(np.linalg.norm(T_hat[ok, :3, 3] - T_gt[:, :3, 3], axis=1))
            R = np.swapaxes(T_hat[ok, :3, :3], 1, 2) @ T_gt[:, :3, :3]
            dq.append(np.degrees(geo.rotation_angle(R)))
        if not dt:
            return {}
        out = {"val_pos_m": float(np.concatenate(dt).mean())}
        if head != "cls":
            out["val_att_deg"] = float(np.concatenate(dq).mean())
        return out

    # -- driver ----------------------------------------------------------------------------
    def run(self, stages: list[str], resume: bool = False, stop_after: int | None = None
            ) -> dict:
        """Train the stages in order.  resume: continue from the run's checkpoint.
        stop_after: end after this many epochs in this call (a time box; a later ``resume``
        carries on where it stopped)."""
        start_stage, start_epoch, ckpt = 0, 0, None
        done = 0
        if resume and self.ckpt_path.is_file():
            ckpt = load_checkpoint(self.ckpt_path)
            if ckpt.get("fingerprint") != self.fingerprint:
                raise ChiNetError(f"{self.ckpt_path}: trained on other data (fingerprint "
                                  f"{ckpt.get('fingerprint')} vs {self.fingerprint})")
            self.model.load_state_dict(ckpt["model"])
            for k, w in self.weights.items():
                w.load_state_dict(ckpt["weights"][k])
            start_stage = stages.index(ckpt["stage"]) if ckpt["stage"] in stages else 0
            start_epoch = ckpt["epoch"] + 1
        history = []
        for si_, stage in enumerate(stages):
            if si_ < start_stage:
                continue
            epochs = self._epochs(stage)
            opt = torch.optim.Adam(self._params(stage), lr=self._stage_cfg(stage)["lr"])
            kind = "step" if stage == "s3" else "cyclic"
            sched = self._scheduler(opt, kind, epochs * self._steps_per_epoch(stage),
                                    self._stage_cfg(stage))
            e0 = 0
            best, bad = math.inf, 0
            if ckpt is not None and si_ == start_stage:
                if ckpt["epoch"] + 1 >= epochs:
                    ckpt = None
                    continue
                opt.load_state_dict(ckpt["optimizer"])
                sched.load_state_dict(ckpt["scheduler"])
                torch.set_rng_state(ckpt["torch_rng"])
                best, bad = ckpt.get("best", math.inf), ckpt.get("bad", 0)
                e0 = start_epoch
                ckpt = None
            for epoch in range(e0, epochs):
                t0 = time.perf_counter()
                metrics = self._epoch(stage, epoch, opt, sched)
                metrics.update(self.validate(stage))
                metrics["seconds"] = time.perf_counter() - t0
                metrics.update(stage=stage, epoch=epoch + 1, lr=opt.param_groups[0]["lr"],
                               s_weights=[float(v) for w in self.weights.values()
                                          for v in w.s.detach()])
                history.append(metrics)
                if self.rank == 0:
                    self._log(metrics)
                improved = False
                if stage == "s3" and "val_pos_m" in metrics:
                    # Early stopping on the held-out score (m + rad, the ESA-style sum).
                    score = float(metrics["val_pos_m"] + np.radians(metrics["val_att_deg"]))
                    improved = score < best - 1e-6
                    best, bad = (score, 0) if improved else (best, bad + 1)
                state = {
                    "model": self.model.state_dict(),
                    "weights": {k: w.state_dict() for k, w in self.weights.items()},
                    "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "stage": stage, "epoch": epoch, "torch_rng": torch.get_rng_state(),
                    "config": self.cfg, "net": self.net, "fingerprint": self.fingerprint,
                    "classes": self.classes.tolist(), "best": best, "bad": bad,
                    "input_size": list(self.size), "modality": self.modality,
                    "K_input": self.K_in.tolist()}
                if self.rank == 0:
                    save_checkpoint(self.ckpt_path, state)
                    if improved:
                        save_checkpoint(self.out / "best.pt", state)
                done += 1
                if stage == "s3" and bad >= self.cfg["stage3"].get("patience", 3):
                    log.info("early stopping after epoch %d", epoch + 1)
                    break
                if stop_after is not None and done >= stop_after:
                    return {"history": history, "model": None, "stopped": True}
            if self.rank == 0:
                self._plot(stage)
        if self.rank == 0:
            best = self.out / "best.pt"
            final = best if best.is_file() else self.ckpt_path
            save_checkpoint(self.out / "model.pt", torch.load(final, weights_only=True))
        if self.world > 1:
            dist.barrier()
        return {"history": history, "model": str(self.out / "model.pt")}

    def _stage_cfg(self, stage):
        return self.cfg["stage1"] if stage == "s1" else (
            self.cfg["stage3"] if stage == "s3" else self.cfg["stage2"])

    def _epochs(self, stage):
        c = self.cfg
        return int({"s1": c["stage1"]["epochs"], "s2_cnn": c["stage2"]["epochs_cnn"],
                    "s2_rnn": c["stage2"]["epochs_rnn"], "s3": c["stage3"]["epochs"]}[stage])

    def _log(self, metrics: dict) -> None:
        path = self.out / "metrics.csv"
        keys = ["stage", "epoch", "lr", "loss", "ce", "pos_rel", "rot6", "pos_m", "reproj_px",
                "val_pos_m", "val_att_deg", "s_weights", "seconds"]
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

    def _plot(self, stage: str) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import pandas as pd

        df = pd.read_csv(self.out / "metrics.csv")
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
        fig.savefig(self.out / f"loss_{stage}.png", dpi=100, bbox_inches="tight")
        plt.close(fig)


def resolve_device(name: str) -> torch.device:
    """'auto' (CUDA when present, else CPU), 'cpu', 'cuda' or 'cuda:N'."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ChiNetError(f"device {name!r}: this machine has no CUDA device (use cpu)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ChiNetError(f"device {name!r}: use auto, cpu or cuda[:N]") from None


def stage_list(stages: str, arch: str) -> list[str]:
    """'1,2,3' -> the stage runners for the architecture."""
    out = []
    for s in stages.split(","):
        s = s.strip()
        if s == "1":
            out.append("s1")
        elif s == "2":
            out += ["s2_cnn"] + (["s2_rnn"] if arch == "drcnn" else [])
        elif s == "3":
            out.append("s3")
        elif s:
            raise ChiNetError(f"--stages: unknown stage {s!r} (use 1, 2, 3)")
    return out


