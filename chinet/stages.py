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
from chinet.config import STAGES
from chinet.loader import Item, plan
from labkit.core import geometry as geo

TORCH_STREAM = 0x7042  # tells the epoch's torch seed from its numpy generator


class StageSteps:
    """The per-stage steps of a :class:`chinet.train.Trainer` (which sets the attributes
    they read: cfg, seqs, frames, split, s1_idx, s1_labels, model, forward, weights,
    device, amp, K_in, keypoints, modality, rank, world, progress, ckpt_path, and the rank's
    shard: parts, my_frames, my_s1; frame_data and make_batches, a
    :class:`chinet.loader.Batches`)."""

    # -- batches ---------------------------------------------------------------------------
    def _batches(self, planned: list[list[Item]]):
        """The planned batches in order, made by the DataLoader's workers, on the device."""
        for x, T in self.make_batches(planned):
            yield x.to(self.device, non_blocking=True), T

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
        copies = 1 + int(self.cfg["stage2"]["feature_copies"])
        seed = self.cfg["seed"]
        rng = np.random.default_rng([seed, 7919])
        z = float(self.cfg["augment"]["zoom"])
        planned, where = [], []
        for si, s in enumerate(self.seqs):
            # Every rank draws the same zoom profiles; each computes its own frames (its
            # training part, and its share of the held-out tail for the clean copy).
            train_part, tail_part = self.parts[si]
            for c in range(copies):
                period = rng.uniform(50, 300)
                log_s = np.log1p(z) * rng.uniform(0.3, 1.0) * np.sin(
                    2 * np.pi * np.arange(len(s)) / period + rng.uniform(0, 2 * np.pi))
                idx = list(range(*train_part)) + (list(range(*tail_part)) if c == 0 else [])
                for a in range(0, len(idx), 64):
                    block = idx[a:a + 64]
                    planned.append(plan([(si, i) for i in block], None, aug=c > 0,
                                        scales=[float(np.exp(log_s[i])) for i in block],
                                        seeds=[(seed, 7919, si, c, i) for i in block]))
                    where.append((si, c, block))
        self.model.cnn.eval()
        feats = [None] * len(self.seqs)
        labels = [np.zeros((copies, len(s), 4, 4)) for s in self.seqs]
        for (si, c, block), (x, T) in zip(where, self._batches(planned), strict=True):
            with self._autocast():
                f = self.model.cnn(x[:, 0]).float()
            if feats[si] is None:
                feats[si] = torch.zeros((copies, len(self.seqs[si]), f.shape[1]),
                                        device=f.device)
            feats[si][c, block] = f
            labels[si][c, block] = T
        for si, s in enumerate(self.seqs):
            if feats[si] is None:  # nothing of this sequence in the rank's part
                feats[si] = torch.zeros((copies, len(s), self.model.cnn.out_dim),
                                        device=self.device)
            labels[si][0] = s.T_ct  # the clean copy's labels are the poses themselves
            if self.world > 1:  # the clean copy of every frame, for validation on any rank
                dist.all_reduce(feats[si][0])
        self._cache = [(f, T) for f, T in zip(feats, labels, strict=True)]
        return self._cache

    # -- stage runners ---------------------------------------------------------------------
    def _scheduler(self, opt, kind: str, steps: int, stage_cfg: dict):
        if kind == "cyclic":
            cycles = int(stage_cfg["cycles"])
            half = max(1, steps // (2 * cycles))
            return torch.optim.lr_scheduler.CyclicLR(
                opt, base_lr=stage_cfg["lr"] / 10, max_lr=stage_cfg["lr"], step_size_up=half,
                cycle_momentum=False)
        return torch.optim.lr_scheduler.StepLR(opt, stage_cfg["step_every"],
                                               stage_cfg["gamma"])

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
        if self.cfg["stage3"]["train_cnn"] or m.rnn is None:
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
        key = [self.cfg["seed"], STAGES.index(stage), epoch] + (
            [self.rank] if self.world > 1 else [])
        rng = np.random.default_rng(key)
        # Dropout and zoneout draw from torch's generator, seeded from the same key: an
        # epoch's draws do not depend on what earlier stages consumed (a change to one stage
        # leaves the others' alone), and a resumed epoch repeats them.
        torch.manual_seed(int(np.random.SeedSequence(key + [TORCH_STREAM]).generate_state(
            1, np.uint64)[0]))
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
        if stage in ("s1", "s2_cnn"):
            # The whole epoch is planned first: the workers make its batches ahead.
            planned = [self._plan_frame_step(stage, rng) for _ in range(steps)]
            made = self._batches([items for items, _ in planned])
        for k in bar:
            opt.zero_grad()
            if stage in ("s1", "s2_cnn"):
                loss, parts = self._frame_loss(stage, next(made), planned[k][1])
                if torch.isfinite(loss.detach()):
                    loss.backward()
            else:  # back-propagates window by window itself
                loss, parts = self._sequence_step(stage, rng, frozen_cnn)
            loss = loss.detach()
            self._apply_step(stage, epoch, loss, opt, sched)
            n += 1
            for key, v in {"loss": float(loss), **parts}.items():
                totals[key] = totals.get(key, 0.0) + v
            bar.set_postfix(loss=f"{float(loss):.3f}")
        if not isinstance(sched, torch.optim.lr_scheduler.CyclicLR):
            sched.step()
        return {k: v / max(n, 1) for k, v in totals.items()}

    def _apply_step(self, stage: str, epoch: int, loss: torch.Tensor, opt, sched) -> None:
        """Refuse a non-finite loss; average the task weights' gradients over the ranks;
        clip, step the optimiser (and a cyclic schedule)."""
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

    def _plan_frame_step(self, stage: str, rng) -> tuple[list[Item], np.ndarray | None]:
        """One frame step's items, from the rank's own frames, and (Stage 1) their
        viewsphere class labels."""
        if stage == "s1":
            # my_s1 indexes the balanced plan s1_idx (positions in self.frames) at this
            # rank's frames.
            pick = self.my_s1[rng.integers(0, len(self.my_s1), self.cfg["stage1"]["batch"])]
            frames = [self.frames[j] for j in self.s1_idx[pick]]
            return plan(frames, rng, aug=True), self.s1_labels[pick]
        b = self.cfg["stage2"]["batch"]
        frames = [self.my_frames[j] for j in rng.integers(0, len(self.my_frames), b)]
        return plan(frames, rng, aug=True), None

    def _frame_loss(self, stage: str, batch, s1_labels):
        x, T = batch
        if stage == "s1":
            t, _ = self._labels(T[:, None])
            labels = torch.tensor(s1_labels, dtype=torch.long, device=self.device)[:, None]
            with self._autocast():
                out = self.forward(x, head="cls")
            return L.stage1_loss(out["logits"].float(), labels, out["t"].float(), t,
                                 self.weights["s1"])
        t, r6 = self._labels(T[:, None])
        with self._autocast():
            out = self.forward(x, head="cnn")
        return L.stage2_loss(out["r6"].float(), r6, out["t"].float(), t, self.weights["s2"],
                             self.position_scale)

    def _chunk(self, rng, length: int):
        """A random chunk: (sequence index, start, length) whose frames are all valid, within
        the rank's part of the training frames."""
        for _ in range(100):
            si = int(rng.integers(0, len(self.seqs)))
            a, b = self.parts[si][0]
            s = self.seqs[si]
            if b - a <= length:
                length = max(2, b - a)
            start = a + int(rng.integers(0, max(1, b - a - length + 1)))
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
        # A trainable CNN sees the images: the step's windows are planned first, and the
        # DataLoader's workers decode and augment them ahead, as for the frame stages.
        made = None if cache is not None else self._batches(
            [plan([(si, st + w0 + j) for si, st, _ in chunks for j in range(win)], rng,
                  aug=True) for w0 in starts])
        for k, w0 in enumerate(starts):
            # The windows' graphs are independent (the carried state is detached), so the
            # gradient of the mean is the sum of per-window gradients: back-propagating each
            # window at once frees its graph, and under DDP only the last one synchronises
            # (one all-reduce per step, whatever the window count of each process).
            sync = self.world == 1 or k == n - 1
            with contextlib.nullcontext() if sync else self.forward.no_sync():
                loss, parts, state = self._window(stage, chunks, copies, cache, w0, state,
                                                  None if made is None else next(made))
                if torch.isfinite(loss.detach()):
                    (loss / n).backward()
            total = total + loss.detach().cpu()
            for key, v in parts.items():
                parts_sum[key] = parts_sum.get(key, 0.0) + v
        return total / n, {key: v / n for key, v in parts_sum.items()}

    def _window(self, stage, chunks, copies, cache, w0, state, batch):
        """Loss of one window of ``stage2.window`` frames at offset w0 of every chunk, from
        ``state``, on the cached features or (trainable CNN) the window's ``batch`` of
        images; returns (loss, parts, the state after ``stride`` frames, detached)."""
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
            x, T = batch
            with self._autocast():
                out = self.forward(x.view(len(chunks), win, *x.shape[2:]), state=state,
                                   keep_state_at=stride)
            t, r6 = self._labels(T.reshape(len(chunks), win, 4, 4))
        r6_hat, t_hat = out["r6"].float(), out["t"].float()
        if stage == "s2_rnn":
            loss, parts = L.stage2_loss(r6_hat, r6, t_hat, t, self.weights["s2"],
                                        self.position_scale)
            if c["temporal_weight"] > 0:
                temporal = L.temporal_loss(r6_hat, t_hat, r6, t, self.position_scale)
                loss = loss + c["temporal_weight"] * temporal
                parts["temporal"] = float(temporal.detach())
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


