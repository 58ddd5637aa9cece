"""What each of ChiNet's training stages does in one step (docs/chinet.md says what is trained
and frozen when):

* ``s1``: CNN + class/position heads on the Stage 1 set (balanced viewsphere classes).
* ``s2_cnn``: CNN + CNN pose heads, frame by frame (6D + position, learned weights).
* ``s2_rnn`` (drcnn only): CNN frozen; LSTM + its heads by truncated BPTT on windows of
  ``window`` frames with ``stride``, state carried (detached) from window to window through
  chunks of random length, reset at chunk starts.
* ``s3``: keypoint reprojection refinement of the pose output; step LR decay.

:class:`StageSteps` holds the batches, the parameter groups, the schedulers and one
epoch of each stage; :class:`chinet.train.Trainer` adds the data, the model and the run
(checkpoints, resume, validation, early stopping).
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from chinet import ChiNetError
from chinet import losses as L
from chinet.augment import augment
from chinet.data import to_tensor
from labkit.core import geometry as geo

STAGES = ("s1", "s2_cnn", "s2_rnn", "s3")


class StageSteps:
    """The per-stage steps of a :class:`chinet.train.Trainer` (which sets the attributes
    they read: cfg, seqs, frames, split, s1_idx, s1_labels, model, forward, weights,
    device, amp, K_in, keypoints, modality, rank, world, progress, ckpt_path)."""

    # -- batches ---------------------------------------------------------------------------
    def _sample(self, si: int, i: int, rng, aug: bool, scale: float | None = None):
        s = self.seqs[si]
        T, rgb, lwir = s.T_ct[i], s.rgb[i], s.lwir[i]
        if aug:
            rgb, lwir, T = augment(rgb, lwir, T, self.K_in, self.cfg["augment"], rng, scale,
                                   self.lwir_norm[1])
        return rgb, lwir, T

    def _frame_batch(self, items, rng, aug: bool, scales=None):
        """Images (B, 1, C, H, W) and labels T_ct (B, 4, 4) of (sequence, frame) items."""
        scales = [None] * len(items) if scales is None else scales
        rgb, lwir, T = zip(*(self._sample(si, i, rng, aug, z) for (si, i), z in
                             zip(items, scales, strict=True)), strict=True)
        x = to_tensor(np.stack(rgb), np.stack(lwir), self.modality, self.lwir_norm)[:, None]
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
        return L.stage2_loss(out["r6"].float(), r6, out["t"].float(), t, self.weights["s2"],
                             self.position_scale)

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
            loss, parts = L.stage2_loss(r6_hat, r6, t_hat, t, self.weights["s2"],
                                        self.position_scale)
        else:
            loss, parts = L.stage3_loss(r6_hat, t_hat, r6, t, self.keypoints, self.K_in,
                                        min_depth=L.MIN_DEPTH_FRACTION * self.position_scale)
        kept = out.get("kept")
        state = None if kept is None else [(h.detach().float(), cc.detach().float())
                                           for h, cc in kept]
        return loss, parts, state

    def _chunks_per_step(self) -> int:
        return int(self.cfg["stage2"].get("chunks", max(1, self.cfg["stage2"]["batch"] // 4)))

    def _stage_cfg(self, stage):
        return self.cfg["stage1"] if stage == "s1" else (
            self.cfg["stage3"] if stage == "s3" else self.cfg["stage2"])

    def _epochs(self, stage):
        c = self.cfg
        return int({"s1": c["stage1"]["epochs"], "s2_cnn": c["stage2"]["epochs_cnn"],
                    "s2_rnn": c["stage2"]["epochs_rnn"], "s3": c["stage3"]["epochs"]}[stage])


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


