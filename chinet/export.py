"""Export a trained ChiNet for deployment: TorchScript or ONNX, checked against PyTorch.

The exported graph is one streaming step, the form a navigation filter calls once per frame:

* drcnn: ``(image (B, C, H, W), h (L, B, hidden), c (L, B, hidden)) ->
  (t (B, 3) metres, r6 (B, 6), h', c')``; zeros for h and c at a sequence start.
* cnn: ``image (B, C, H, W) -> (t (B, 3), r6 (B, 6))``.

Images are the network's normalised input (``chinet.data.to_tensor`` with the checkpoint's
``lwir_norm``, which ``chinet-export`` prints) at the training input size; r6 is the 6D
rotation (first two columns of R_ct), Gram-Schmidt left to the caller.
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from chinet import ChiNetError
from chinet.model import MODALITY_CHANNELS, ChiNet
from labkit.core.fileio import atomic_path

TOLERANCE = 1e-4


class StreamingStep(nn.Module):
    """One frame through the model in evaluation mode, the LSTM state as explicit tensors."""

    def __init__(self, model: ChiNet):
        super().__init__()
        self.model = model
        # The wrapper's own mode matters too: exporters restore every submodule to it.
        self.eval()

    def forward(self, image, h=None, c=None):
        if self.model.rnn is None:
            o = self.model(image[:, None], head="cnn")
            return o["t"][:, 0], o["r6"][:, 0]
        state = [(h[i], c[i]) for i in range(h.shape[0])]
        o = self.model(image[:, None], state=state)
        return (o["t"][:, 0], o["r6"][:, 0], torch.stack([s[0] for s in o["state"]]),
                torch.stack([s[1] for s in o["state"]]))


def example_inputs(model: ChiNet, size: tuple[int, int], batch: int = 1,
                   seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random inputs of the step's shapes: image (B, C, H, W) and, for drcnn, h and c."""
    g = torch.Generator().manual_seed(seed)
    W, H = size
    image = torch.randn(batch, MODALITY_CHANNELS[model.cfg.modality], H, W, generator=g)
    if model.rnn is None:
        return (image,)
    L, n = len(model.rnn.cells), model.rnn.hidden
    return (image, 0.5 * torch.randn(L, batch, n, generator=g),
            0.5 * torch.randn(L, batch, n, generator=g))


def _names(model: ChiNet) -> tuple[list[str], list[str]]:
    if model.rnn is None:
        return ["image"], ["t", "r6"]
    return ["image", "h", "c"], ["t", "r6", "h_out", "c_out"]


def export_model(model: ChiNet, size: tuple[int, int], out: Path, fmt: str) -> float:
    """Write the streaming step of ``model`` to ``out`` (atomically) as 'torchscript' or
    'onnx', then run the written file on fresh random inputs and compare with PyTorch.
    Returns the max abs difference; raises ChiNetError (and writes nothing) above 1e-4."""
    step = StreamingStep(model)
    inputs = example_inputs(model, size)
    out = Path(out)
    if fmt not in ("torchscript", "onnx"):
        raise ChiNetError(f"--format {fmt!r}: use onnx or torchscript")
    if not out.parent.is_dir():
        raise ChiNetError(f"{out.parent}: no such folder for --out")
    _check_free_space(model, out)
    # The file goes to a temporary name and is renamed only once it matches PyTorch; any
    # failure (a full disk mid-write included) removes the temporary file.
    with atomic_path(out) as tmp, torch.no_grad(), warnings.catch_warnings():
        # torch.jit is deprecated upstream (still the format C++ deployments load) and the
        # exporters warn about internals a user cannot act on.
        warnings.simplefilter("ignore")
        if fmt == "torchscript":
            torch.jit.trace(step, inputs, check_trace=False).save(str(tmp))
        else:
            try:
                import onnxruntime  # noqa: F401  (needed below to check the export)
            except ImportError:
                raise ChiNetError("--format onnx needs onnx, onnxscript and onnxruntime: "
                                  "pip install 'chinet-lab[onnx]'") from None
            ins, outs = _names(model)
            batch = torch.export.Dim("batch")
            dynamic = ({0: batch},) if model.rnn is None else ({0: batch}, {1: batch},
                                                               {1: batch})
            torch.onnx.export(step, inputs, str(tmp), input_names=ins, output_names=outs,
                              dynamic_shapes=dynamic, dynamo=True, verbose=False)
        diff = max_difference(step, tmp, fmt, example_inputs(model, size, batch=2, seed=1))
        if diff > TOLERANCE:
            raise ChiNetError(f"{out}: exported model differs from PyTorch by {diff:.2e} "
                              f"(> {TOLERANCE:g}); nothing written")
    return diff


def _check_free_space(model: ChiNet, out: Path) -> None:
    """Refuse before writing when the folder has not room for twice the weights (the
    exporters abort in C++ on a full disk, past any Python handler)."""
    need = 2 * sum(p.numel() * p.element_size() for p in model.parameters()) + (1 << 20)
    free = shutil.disk_usage(out.parent).free
    if free < need:
        raise ChiNetError(f"{out.parent}: {free / 1e6:.1f} MB free, the export needs about "
                          f"{need / 1e6:.1f} MB; free some space or choose another --out")


def max_difference(step: StreamingStep, path: Path, fmt: str, inputs) -> float:
    """Largest abs difference over all outputs between PyTorch and the exported file."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = [o.numpy() for o in step.eval()(*inputs)]
        if fmt == "torchscript":
            got = [o.numpy() for o in torch.jit.load(str(path))(*inputs)]
        else:
            import onnxruntime as ort

            sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
            names = [i.name for i in sess.get_inputs()]
            got = sess.run(None, {n: x.numpy() for n, x in zip(names, inputs, strict=True)})
    return float(max(np.abs(a - b).max() for a, b in zip(ref, got, strict=True)))
