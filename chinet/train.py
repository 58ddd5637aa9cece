"""Training a ChiNet run: data, model and the stages in order, with exact resume.

Each epoch ends with an atomic checkpoint (model, optimiser, scheduler, stage, epoch, config,
data fingerprint); each epoch's random draws come from (seed, stage, epoch), so ``resume``
continues from it exactly.  The stages' steps are
in :mod:`chinet.stages`, the run log in :mod:`chinet.runlog`, configs and checkpoints in
:mod:`chinet.checkpoint`.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import yaml

from chinet import ChiNetError
from chinet import losses as L
from chinet.checkpoint import (
    load_checkpoint,
    require_same_training,
    resolve_device,
    save_checkpoint,
)
from chinet.config import STAGES
from chinet.data import (
    LWIR_OFFSET,
    LWIR_SCALE,
    DataOptions,
    Sequence,
    calibration,
    fingerprint,
    input_camera,
    input_size,
    load_sequence,
    thermal_norm,
    to_tensor,
)
from chinet.loader import AugmentedFrames, Batches, shard
from chinet.model import ChiNet, NetConfig
from chinet.predict import outputs_to_poses, predict_frames
from chinet.runlog import RunLog
from chinet.stages import StageSteps
from chinet.viewsphere import balanced_plan
from labkit.core import geometry as geo
from labkit.core.fileio import atomic_path, write_text
from labkit.core.options import CadSpec

log = logging.getLogger(__name__)


def _check_modality(cfg: dict, modality: str) -> None:
    if cfg["augment"]["rgb_drop_p"] > 0 and modality != "rgbt":
        raise ChiNetError(f"augment.rgb_drop_p blanks the visible image of an RGB+thermal "
                          f"input; this run's modality is {modality} (set it to 0)")


class Trainer(StageSteps):
    """Runs the stages for one run folder.  Pure training logic; files: the run folder.
    cad: the target's model, whose landmarks Stage 3's reprojection loss uses (default: the
    dataset's, lab.yaml's, else the shipped Jason-1).  keep_stage_ends: also keep each
    stage's last checkpoint as ``end_STAGE.pt``, for runs that :meth:`start_after` it."""

    def __init__(self, dataset: Path, train: list[str], cfg: dict, out: Path,
                 modality: str = "rgbt", arch: str = "drcnn", progress: bool = True,
                 data: DataOptions | None = None, cad: CadSpec | None = None,
                 keep_stage_ends: bool = False):
        self.dataset, self.train, self.cfg, self.out = Path(dataset), train, cfg, Path(out)
        self.modality, self.arch, self.progress, self.keep_stage_ends = (
            modality, arch, progress, keep_stage_ends)
        data = data or DataOptions()
        # Under torchrun: one process per device, gradients averaged by DDP; rank 0 writes.
        self.rank, self.world = ((dist.get_rank(), dist.get_world_size())
                                 if dist.is_available() and dist.is_initialized() else (0, 1))
        calib = calibration(self.dataset)
        self.size = input_size(cfg, calib.rgb)
        self.K_in, _ = input_camera(calib.rgb, self.size)
        self.seqs: list[Sequence] = self._load(data.store_for(self.dataset))
        self.fingerprint = fingerprint(self.dataset, train, self.size)
        cad = (cad or CadSpec()).resolve_or_shipped(self.dataset).load()
        self.device = resolve_device(cfg["device"])
        if self.world > 1 and self.device.type == "cuda":
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        # bfloat16 autocast on CUDA (no loss scaling needed); full precision on the CPU.
        self.amp = self.device.type == "cuda" and cfg["amp"]
        self.keypoints = torch.tensor(cad.landmarks, dtype=torch.float32, device=self.device)
        # Held-out tail of every training sequence (early stopping, validation metrics).
        vf = float(cfg["val_fraction"])
        self.split = {s.name: int(len(s) * (1 - vf)) for s in self.seqs}
        all_T = np.concatenate([s.T_ct[:self.split[s.name]][s.valid[:self.split[s.name]]]
                                for s in self.seqs])
        if len(all_T) < 8:
            raise ChiNetError("fewer than 8 valid training frames")
        _check_modality(cfg, modality)
        s1 = cfg["stage1"]
        rng = np.random.default_rng(cfg["seed"])
        self.s1_idx, self.s1_labels, self.classes = balanced_plan(
            all_T, int(s1["samples"]), s1["az_step"], s1["el_step"], int(s1["depth_bins"]), rng)
        self.frames = [(si, i) for si, s in enumerate(self.seqs)
                       for i in range(self.split[s.name]) if s.valid[i]]
        self._shard()
        self.val_frames = [(si, i) for si, s in enumerate(self.seqs)
                           for i in range(self.split[s.name], len(s)) if s.valid[i]]
        net = {**cfg["net"], "modality": modality, "arch": arch,
               "n_classes": int(len(self.classes))}
        self.net = net
        # The training set's own scales: its median range (positions are learned in that
        # unit) and its thermal level (the input's offset and scale).
        self.position_scale = float(np.median(np.linalg.norm(all_T[:, :3, 3], axis=1)))
        self.lwir_norm = thermal_norm(self.seqs) if modality != "rgb" else (
            LWIR_OFFSET, LWIR_SCALE)
        self.frame_data = AugmentedFrames(self.seqs, self.K_in, cfg["augment"], modality,
                                          self.lwir_norm)
        self.make_batches = Batches(self.frame_data, data.workers)
        torch.manual_seed(cfg["seed"])
        self.model = ChiNet(NetConfig(**net)).to(self.device)
        self.model.position_scale_m.fill_(self.position_scale)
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
        self.runlog = RunLog(self.out)
        if self.rank == 0:  # the config as run, after --set (what a reader needs to repeat it)
            write_text(self.out / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
        self._cache: list[tuple[torch.Tensor, np.ndarray]] | None = None
        self.fits: dict[str, dict] = {}

    def _load(self, store: Path | None) -> list[Sequence]:
        """The training sequences; with a frame store, rank 0 builds what is missing while
        the other ranks wait, then they map it."""
        def load(build: bool) -> list[Sequence]:
            return [load_sequence(self.dataset, s, self.size, store=store, build=build)
                    for s in self.train]

        if self.world == 1 or store is None:
            return load(True)
        if self.rank == 0:
            seqs = load(True)
            dist.barrier()
            return seqs
        dist.barrier()
        return load(False)

    def _shard(self) -> None:
        """This rank's part of every sequence: (training part, share of the held-out tail),
        its training frames (my_frames) and its entries of the Stage 1 plan (my_s1)."""
        self.parts = []
        for s in self.seqs:
            n_train = self.split[s.name]
            a, b = shard(n_train, self.world, self.rank)
            c, d = shard(len(s) - n_train, self.world, self.rank)
            self.parts.append(((a, b), (n_train + c, n_train + d)))
        mine = np.array([self.parts[si][0][0] <= i < self.parts[si][0][1]
                         for si, i in self.frames], bool)
        self.my_frames = [f for f, m in zip(self.frames, mine, strict=True) if m]
        self.my_s1 = np.flatnonzero(mine[self.s1_idx])
        if len(self.my_frames) < 2 or len(self.my_s1) == 0:
            raise ChiNetError(f"rank {self.rank} of {self.world} has {len(self.my_frames)} "
                              "training frames: too few frames for this many processes")

    def validate(self, stage: str) -> dict:
        """Mean position error (m) and attitude error (deg) on the held-out tails, through
        the heads the stage trains (Stage 1: position only), each tail run statefully from
        its first frame.  Under torchrun rank 0 computes it and every rank gets its result
        (early stopping must decide the same everywhere)."""
        out = self._held_out_errors(stage) if self.rank == 0 else None
        if self.world > 1:
            box = [out]
            dist.broadcast_object_list(box, src=0)
            out = box[0]
        return out

    @torch.no_grad()
    def _held_out_errors(self, stage: str) -> dict:
        dt, dq, _ = self._errors(stage, held_out=True)
        if not dt:
            return {}
        out = {"val_pos_m": float(np.concatenate(dt).mean())}
        if stage != "s1":
            out["val_att_deg"] = float(np.concatenate(dq).mean())
        return out

    @torch.no_grad()
    def fit(self, stage: str) -> dict:
        """How well the stage fits its own training frames: mean range-normalised position
        error and attitude error (deg) over the training part of every sequence."""
        dt, dq, rng = self._errors(stage, held_out=False)
        out = {"train_dtr": float((np.concatenate(dt) / np.concatenate(rng)).mean())}
        if stage != "s1":
            out["train_att_deg"] = float(np.concatenate(dq).mean())
        return out

    def _errors(self, stage: str, held_out: bool):
        """Per sequence: position errors (m), attitude errors (deg) and ranges (m) on the
        held-out tails or the training heads, run statefully from their first frame."""
        m = self.model
        m.eval()
        head = {"s1": "cls", "s2_cnn": "cnn"}.get(stage, m.default_head)
        cache = self._feature_cache() if self._cnn_frozen(stage) else None
        dt, dq, rng = [], [], []
        for si, s in enumerate(self.seqs):
            a, b = (self.split[s.name], len(s)) if held_out else (0, self.split[s.name])
            if a >= b:
                continue
            # Frames without an image are not fed (they would reset what the LSTM holds).
            idx = a + np.flatnonzero(s.has_image[a:b])
            if cache is not None:
                o = m(features=cache[si][0][0, idx][None])
                T_hat = outputs_to_poses(o["t"][0], o["r6"][0])
            else:  # read from the store a piece at a time
                T_hat = predict_frames(m, (to_tensor(s.rgb[idx[k:k + 64]], s.lwir[idx[k:k + 64]],
                                                     self.modality, self.lwir_norm)
                                           for k in range(0, len(idx), 64)), head=head)
            ok = s.valid[idx]
            T_gt = s.T_ct[idx][ok]
            dt.append(np.linalg.norm(T_hat[ok, :3, 3] - T_gt[:, :3, 3], axis=1))
            rng.append(np.linalg.norm(T_gt[:, :3, 3], axis=1))
            R = np.swapaxes(T_hat[ok, :3, :3], 1, 2) @ T_gt[:, :3, :3]
            dq.append(np.degrees(geo.rotation_angle(R)))
        return dt, dq, rng

    # -- driver ----------------------------------------------------------------------------
    def run(self, stages: list[str], resume: bool = False, stop_after: int | None = None
            ) -> dict:
        """Train the stages in order.  resume: continue from the run's checkpoint.
        stop_after: end after this many epochs in this call (a time box; a later ``resume``
        carries on where it stopped)."""
        try:
            return self._run(stages, resume, stop_after)
        finally:
            self.make_batches.close()

    def _run(self, stages: list[str], resume: bool, stop_after: int | None) -> dict:
        start_stage, ckpt = self._resume_point(stages) if resume else (0, None)
        history, done = [], 0
        for si_, stage in enumerate(stages):
            if si_ < start_stage:
                continue
            epochs = self._epochs(stage)
            opt, sched = self._optimiser(stage, epochs)
            e0, best, bad = 0, math.inf, 0
            if ckpt is not None:
                restore, ckpt = ckpt, None
                if restore["epoch"] + 1 >= epochs:
                    continue
                e0, best, bad = self._restore(restore, opt, sched)
            if stage == "s2_rnn" and e0 == 0 and self.model.cfg.position_skip:
                self.model.position_head_from_cnn()
            for epoch in range(e0, epochs):
                metrics = self._train_epoch(stage, epoch, opt, sched)
                history.append(metrics)
                improved, best, bad = self._early_stopping_score(stage, metrics, best, bad,
                                                                 self.position_scale)
                if self.rank == 0:
                    state = self._state(stage, epoch, opt, sched, best, bad)
                    save_checkpoint(self.ckpt_path, state)
                    if improved:
                        save_checkpoint(self.out / "best.pt", state)
                done += 1
                if stage == "s3" and bad >= self.cfg["stage3"]["patience"]:
                    log.info("early stopping after epoch %d", epoch + 1)
                    break
                if stop_after is not None and done >= stop_after:
                    return {"history": history, "model": None, "stopped": True}
            if self.rank == 0:
                if self.keep_stage_ends:
                    with atomic_path(self.out / f"end_{stage}.pt") as tmp:
                        shutil.copyfile(self.ckpt_path, tmp)
                fit = self.fit(stage)
                self.fits[stage] = fit
                self.runlog.annotate_last(stage, fit)
                self.runlog.plot(stage)
        if self.rank == 0:
            best_path = self.out / "best.pt"
            final = best_path if best_path.is_file() else self.ckpt_path
            save_checkpoint(self.out / "model.pt", torch.load(final, weights_only=True))
        if self.world > 1:
            dist.barrier()
        return {"history": history, "model": str(self.out / "model.pt"), "fit": self.fits}

    def start_after(self, stage_end: Path) -> None:
        """Make this run continue where another run on the same data ended a stage (its
        ``end_STAGE.pt``): the modules that stage and the ones before it trained, and the
        loss weights, come from there; the others keep this run's own initial weights.  When
        this run's config differs only from the next stage on
        (:func:`chinet.config.first_changed_stage`), ``run(stages, resume=True)`` then
        trains bit for bit what training it from the start would."""
        ck = load_checkpoint(stage_end)
        if ck.get("fingerprint") != self.fingerprint:
            raise ChiNetError(f"{stage_end}: trained on other data (fingerprint "
                              f"{ck.get('fingerprint')} vs {self.fingerprint})")
        done = [st for st in STAGES[:STAGES.index(ck["stage"]) + 1]
                if st != "s2_rnn" or self.model.rnn is not None]
        trained = {id(p) for stage in done for p in self._params(stage)}
        owners = {name.rsplit(".", 1)[0] for name, p in self.model.named_parameters()
                  if id(p) in trained}
        state = self.model.state_dict()
        for key, value in ck["model"].items():
            if key.rsplit(".", 1)[0] not in owners:
                continue
            if state[key].shape != value.shape:
                raise ChiNetError(f"{stage_end}: {key} has shape {tuple(value.shape)}, this "
                                  f"run's {tuple(state[key].shape)}: its config differs "
                                  f"before {ck['stage']} ends")
            state[key] = value
        self.out.mkdir(parents=True, exist_ok=True)
        save_checkpoint(self.ckpt_path, {**ck, "model": state, "config": self.cfg,
                                         "net": self.net})
        self.runlog.keep_stages(stage_end.parent / "metrics.csv", done)

    # -- run helpers: resume, optimiser, one epoch, early stopping, checkpoint state -----------
    def _resume_point(self, stages: list[str]) -> tuple[int, dict | None]:
        """(index of the stage to continue, its checkpoint) with the model and task weights
        restored; (0, None) when the run has no checkpoint yet."""
        if not self.ckpt_path.is_file():
            return 0, None
        ckpt = load_checkpoint(self.ckpt_path)
        if ckpt.get("fingerprint") != self.fingerprint:
            raise ChiNetError(f"{self.ckpt_path}: trained on other data (fingerprint "
                              f"{ckpt.get('fingerprint')} vs {self.fingerprint})")
        require_same_training(self.ckpt_path, ckpt, self.cfg, self.modality)
        self.model.load_state_dict(ckpt["model"])
        for k, w in self.weights.items():
            w.load_state_dict(ckpt["weights"][k])
        return (stages.index(ckpt["stage"]) if ckpt["stage"] in stages else 0), ckpt

    def _optimiser(self, stage: str, epochs: int):
        opt = torch.optim.Adam(self._params(stage), lr=self._stage_cfg(stage)["lr"])
        kind = "step" if stage == "s3" else "cyclic"
        return opt, self._scheduler(opt, kind, epochs * self._steps_per_epoch(stage),
                                    self._stage_cfg(stage))

    @staticmethod
    def _restore(ckpt: dict, opt, sched) -> tuple[int, float, int]:
        """Optimiser and scheduler from a checkpoint; returns (first epoch, best, bad)."""
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        return ckpt["epoch"] + 1, ckpt.get("best", math.inf), ckpt.get("bad", 0)

    def _train_epoch(self, stage: str, epoch: int, opt, sched) -> dict:
        """One epoch and its validation; the metrics are logged (rank 0) and returned."""
        t0 = time.perf_counter()
        metrics = self._epoch(stage, epoch, opt, sched)
        metrics.update(self.validate(stage))
        metrics["seconds"] = time.perf_counter() - t0
        metrics.update(stage=stage, epoch=epoch + 1, lr=opt.param_groups[0]["lr"],
                       s_weights=[float(v) for w in self.weights.values()
                                  for v in w.s.detach()])
        if self.rank == 0:
            self.runlog.append(metrics)
        return metrics

    @staticmethod
    def _early_stopping_score(stage: str, metrics: dict, best: float, bad: int,
                              position_scale: float = 1.0) -> tuple[bool, float, int]:
        """Stage 3 stops early on the held-out score (position error in range scales +
        attitude error in rad, the ESA-style sum): returns (improved, best, epochs without
        improvement)."""
        if stage != "s3" or "val_pos_m" not in metrics:
            return False, best, bad
        score = float(metrics["val_pos_m"] / position_scale + np.radians(metrics["val_att_deg"]))
        if score < best - 1e-6:
            return True, score, 0
        return False, best, bad + 1

    def _state(self, stage: str, epoch: int, opt, sched, best: float, bad: int) -> dict:
        """Everything an exact resume and the predictor need."""
        return {
            "model": self.model.state_dict(),
            "weights": {k: w.state_dict() for k, w in self.weights.items()},
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "stage": stage, "epoch": epoch,
            "config": self.cfg, "net": self.net, "fingerprint": self.fingerprint,
            "train": list(self.train),
            "classes": self.classes.tolist(), "best": best, "bad": bad,
            "input_size": list(self.size), "modality": self.modality,
            "K_input": self.K_in.tolist(), "lwir_norm": list(self.lwir_norm),
            "position_scale_m": self.position_scale}
