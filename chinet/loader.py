"""Training batches: augmentation in DataLoader workers, and each rank's shard of the frames.

A stage plans each epoch in the main process, from its (seed, stage, epoch, rank) generator:
which frames each batch holds and, per item, the seed of its augmentation.  The workers only
carry the plan out (item -> augmented frame and label, drawn from the item's own seed), so a
batch is the same with 0 or N workers, whatever order they finish in.

Under torchrun each rank trains on one contiguous part of every sequence's training frames
(:func:`shard`), so it reads and maps only its share of the frame store; windows of
consecutive frames stay inside a part.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from chinet.augment import augment
from chinet.data import Sequence, to_tensor


@dataclass(frozen=True)
class Item:
    """One planned frame: sequence index, frame index, whether to augment it, its zoom (None:
    drawn), and the entropy of its augmentation generator."""

    seq: int
    frame: int
    aug: bool
    scale: float | None
    seed: tuple[int, ...]


def plan(frames, rng: np.random.Generator | None, aug: bool, scales=None,
         seeds=None) -> list[Item]:
    """Items of (sequence, frame) pairs; each item's seed is drawn from ``rng`` unless
    ``seeds`` gives them (tuples of ints)."""
    scales = [None] * len(frames) if scales is None else scales
    if seeds is None:
        seeds = [(int(v),) for v in rng.integers(0, 2**63, len(frames))]
    return [Item(int(si), int(i), aug, z, tuple(s))
            for (si, i), z, s in zip(frames, scales, seeds, strict=True)]


def shard(n: int, world: int, rank: int) -> tuple[int, int]:
    """Rank's contiguous part [a, b) of range(n): the parts are disjoint and cover it."""
    edges = np.linspace(0, n, world + 1).round().astype(int)
    return int(edges[rank]), int(edges[rank + 1])


class AugmentedFrames(Dataset):
    """Item -> (rgb (H, W, 3) uint8, lwir (H, W) uint16, T_ct (4, 4)), augmented as the
    item says; :meth:`collate` makes the network input (B, 1, C, H, W) float32 and the labels
    (B, 4, 4).  Memory-mapped frames travel to spawned workers as their file names."""

    def __init__(self, seqs: list[Sequence], K_in: np.ndarray, augment_cfg: dict,
                 modality: str, lwir_norm: tuple[float, float]):
        self.seqs, self.K_in, self.augment_cfg = seqs, K_in, augment_cfg
        self.modality, self.lwir_norm = modality, lwir_norm

    def __getitem__(self, item: Item):
        s = self.seqs[item.seq]
        rgb, lwir, T = s.rgb[item.frame], s.lwir[item.frame], s.T_ct[item.frame]
        if item.aug:
            rgb, lwir, T = augment(rgb, lwir, T, self.K_in, self.augment_cfg,
                                   np.random.default_rng(list(item.seed)), item.scale,
                                   self.lwir_norm[1], s.lwir_background)
        return np.asarray(rgb), np.asarray(lwir), T

    def collate(self, samples):
        rgb, lwir, T = zip(*samples, strict=True)
        x = to_tensor(np.stack(rgb), np.stack(lwir), self.modality, self.lwir_norm)[:, None]
        return x, np.stack(T)

    def batch(self, items: list[Item]):
        """The batch of ``items``, made in this process."""
        return self.collate([self[it] for it in items])

    def __getstate__(self):
        state = dict(self.__dict__)
        state["seqs"] = [_mapped_by_name(s) for s in self.seqs]
        return state

    def __setstate__(self, state):
        state["seqs"] = [_remapped(s) for s in state["seqs"]]
        self.__dict__.update(state)


def _mapped_by_name(s: Sequence) -> Sequence:
    def name(a):
        return ("npy", a.filename) if isinstance(a, np.memmap) and a.filename else a

    return replace(s, rgb=name(s.rgb), lwir=name(s.lwir))


def _remapped(s: Sequence) -> Sequence:
    def array(a):
        return np.load(a[1], mmap_mode="r") if isinstance(a, tuple) else a

    return replace(s, rgb=array(s.rgb), lwir=array(s.lwir))


def _worker_init(_worker_id: int) -> None:
    # Each worker is one process of many: OpenCV's and torch's own thread pools would
    # oversubscribe the cores.
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


class _Plan:
    """The batch sampler of a persistent DataLoader: the batches set before each pass."""

    def __init__(self):
        self.planned: list[list[Item]] = []

    def __iter__(self):
        return iter(self.planned)

    def __len__(self) -> int:
        return len(self.planned)


class Batches:
    """``Batches(frames, workers)(planned)`` iterates the planned batches in order, as
    (x, T).  With workers, one DataLoader of that many processes serves every pass (2
    batches ahead each) until :meth:`close`.  The workers are spawned, not forked: a fork of
    a process whose OpenMP and OpenCV thread pools have run can deadlock in the child, and a
    spawned worker gets the memory-mapped frames as file names, not copies."""

    def __init__(self, frames: AugmentedFrames, workers: int = 0):
        self.frames, self._plan = frames, _Plan()
        self._loader = None if workers <= 0 else DataLoader(
            frames, batch_sampler=self._plan, num_workers=workers, collate_fn=frames.collate,
            worker_init_fn=_worker_init, prefetch_factor=2, persistent_workers=True,
            multiprocessing_context="spawn",
            # Each pass draws the workers' base seed from this generator: from torch's own,
            # it would shift the training's dropout and zoneout with the worker count.
            generator=torch.Generator())

    def __call__(self, planned: list[list[Item]]):
        if self._loader is None:
            return (self.frames.batch(items) for items in planned)
        self._plan.planned = planned
        return iter(self._loader)

    def close(self) -> None:
        """Stop the workers (they also stop with this process)."""
        if self._loader is not None:
            it = getattr(self._loader, "_iterator", None)
            if it is not None:
                it._shutdown_workers()
            self._loader = None
