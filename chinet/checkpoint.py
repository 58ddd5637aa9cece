"""Run configs, checkpoints and models: what training, prediction, export and evaluation share.

Importing this module loads torch and the network, nothing of training (no augmentation,
no sampler, no progress bars).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import torch
import yaml

from chinet import ChiNetError
from chinet.config import (
    changed_keys,
    check_config,
    config_keys,
    config_value,
    suggest_key,
    with_defaults,
)
from chinet.model import ChiNet, NetConfig
from labkit.core.fileio import atomic_path


def load_config(name_or_path: str, overrides: dict | None = None) -> dict:
    """A shipped config (tiny, cpu, paper) or a YAML file, with dotted overrides
    (``{"stage1.epochs": 3}``), checked against :data:`chinet.config.SCHEMA`, with every key
    it leaves out at the schema's default."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        if not p.is_file():
            raise ChiNetError(f"{p}: config file not found")
        text, where = p.read_text(), str(p)
    else:
        f = resources.files("chinet") / "configs" / f"{name_or_path}.yaml"
        if not f.is_file():
            raise ChiNetError(f"config {name_or_path!r}: not a YAML file nor one of tiny, cpu, "
                              "paper")
        text, where = f.read_text(), f"config {name_or_path}"
    try:
        cfg = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ChiNetError(f"{where}: not valid YAML ({str(e).splitlines()[0]})") from None
    check_config(cfg, where)
    for key, value in (overrides or {}).items():
        if key not in config_keys():
            raise ChiNetError(f"--set {key}: unknown key" + suggest_key(key))
        node = cfg
        *path, last = key.split(".")
        for k in path:
            node = node.setdefault(k, {})
        node[last] = value
    return with_defaults(check_config(cfg, f"{where} with --set" if overrides else where))




def require_same_training(path: Path, ckpt: dict, cfg: dict, modality: str) -> None:
    """Refuse to continue (or reuse) the run saved in ``path`` under another config or
    modality: its weights would not be what this config trains.  Only 'device' may
    change, since a run is the same on every device."""
    if ckpt.get("modality", modality) != modality:
        raise ChiNetError(f"{path}: trained on {ckpt['modality']} input, not {modality}; "
                          "use the same --modality, or another --out")
    changed = [k for k in changed_keys(ckpt.get("config", {}), cfg) if k != "device"]
    if changed:
        k = changed[0]
        raise ChiNetError(f"{path}: trained with {k}={config_value(ckpt['config'], k)!r}, "
                          f"this config has {config_value(cfg, k)!r}"
                          + (f" (and {len(changed) - 1} more keys)" if len(changed) > 1 else "")
                          + "; use the run's own config, or another --out/--runs")


def save_checkpoint(path: Path, state: dict) -> None:
    """Write a checkpoint atomically (a crash or a full disk never leaves half a file)."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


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
    state = dict(ckpt["model"])
    # Checkpoints from before the range scale learned positions in metres.
    state.setdefault("position_scale_m", torch.tensor(1.0))
    model.load_state_dict(state)
    return model


def lwir_norm(ckpt: dict) -> tuple[float, float]:
    """The thermal (offset, scale) the checkpoint was trained with (older ones: the fixed
    constants of 14-bit counts)."""
    from chinet.data import LWIR_OFFSET, LWIR_SCALE

    offset, scale = ckpt.get("lwir_norm", (LWIR_OFFSET, LWIR_SCALE))
    return float(offset), float(scale)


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


