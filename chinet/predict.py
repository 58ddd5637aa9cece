"""Inference: a stateful streaming predictor and whole-sequence prediction."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from chinet import ChiNetError
from chinet.checkpoint import build_model, load_checkpoint, lwir_norm
from chinet.data import to_tensor
from chinet.model import ChiNet
from labkit.core import geometry as geo


def outputs_to_poses(t: torch.Tensor, r6: torch.Tensor) -> np.ndarray:
    """(..., 3) positions and (..., 6) 6D rotations -> (..., 4, 4) T_ct (Gram-Schmidt)."""
    R = geo.sixd_to_matrix(r6.detach().cpu().numpy().astype(np.float64))
    return geo.make_transform(R, t.detach().cpu().numpy().astype(np.float64))


@torch.no_grad()
def predict_frames(model: ChiNet, x: torch.Tensor | Iterable[torch.Tensor], chunk: int = 64,
                   head: str | None = None) -> np.ndarray:
    """Run a sequence statefully from a reset state; returns (T, 4, 4) T_ct.  x: the
    sequence (T, C, H, W), or its consecutive pieces (t_k, C, H, W) one after another (a
    long sequence need not be in memory at once).  head: the model's heads to read ('cls'
    gives positions with identity rotations)."""
    model.eval()
    device = next(model.parameters()).device
    pieces = (x[a:a + chunk] for a in range(0, len(x), chunk)) \
        if isinstance(x, torch.Tensor) else x
    state, out = None, []
    for piece in pieces:
        o = model(piece[None].to(device), state=state, head=head)
        state = o["state"]
        r6 = o.get("r6")
        if r6 is None:
            r6 = torch.tensor([1.0, 0, 0, 0, 1.0, 0]).expand(*o["t"].shape[:-1], 6)
        out.append(outputs_to_poses(o["t"][0], r6[0]))
    return np.concatenate(out) if out else np.zeros((0, 4, 4))


class Predictor:
    """``Predictor(checkpoint)``; ``reset()`` at a sequence start, then ``step(rgb, lwir)``
    per frame (uint8 RGB (H, W, 3) and uint16 thermal (H, W) at the training input size, or
    any size: they are resized) -> T_ct (4, 4).  Deterministic (evaluation mode).

    head: which pose heads to read; None: the model's own (after the LSTM for a DRCNN);
    'cnn': the per-frame CNN heads Stage 2 trained, which a DRCNN keeps (what the LSTM
    adds, without training a CNN of its own)."""

    def __init__(self, checkpoint: str | Path, head: str | None = None):
        from chinet.config import STAGES

        self.ckpt = load_checkpoint(checkpoint)
        self.model = build_model(self.ckpt).eval()
        if head not in (None, "cnn", "rnn"):
            raise ChiNetError(f"heads {head!r}: use cnn or rnn")
        if head == "rnn" and self.model.rnn is None:
            raise ChiNetError(f"{checkpoint}: a per-frame CNN has no heads after an LSTM "
                              "(use cnn)")
        if head == "cnn" and STAGES.index(self.ckpt.get("stage", "s3")) < 1:
            raise ChiNetError(f"{checkpoint}: trained through {self.ckpt['stage']} only; its "
                              "CNN pose heads are trained in Stage 2")
        self.head = head
        self.size = tuple(self.ckpt["input_size"])
        self.modality = self.ckpt["modality"]
        self.lwir_norm = lwir_norm(self.ckpt)
        self.state = None

    def reset(self) -> None:
        self.state = None

    def _input(self, rgb, lwir) -> torch.Tensor:
        import cv2

        if rgb.shape[1::-1] != self.size:
            rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA)
            lwir = cv2.resize(lwir, self.size, interpolation=cv2.INTER_AREA)
        return to_tensor(rgb, lwir, self.modality, self.lwir_norm)

    @torch.no_grad()
    def step(self, rgb: np.ndarray, lwir: np.ndarray) -> np.ndarray:
        o = self.model(self._input(rgb, lwir)[None, None], state=self.state, head=self.head)
        self.state = o["state"]
        return outputs_to_poses(o["t"][0, 0], o["r6"][0, 0])

    def predict_sequence(self, rgb: np.ndarray, lwir: np.ndarray) -> np.ndarray:
        """(T, H, W, 3) and (T, H, W) -> (T, 4, 4), from a reset state."""
        x = torch.stack([self._input(a, b) for a, b in zip(rgb, lwir, strict=True)])
        return predict_frames(self.model, x, head=self.head)
