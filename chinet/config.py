"""The training config's schema: every key a config (shipped or a user's YAML) and ``--set``
may give, its type and its range.  An unknown key, a wrong type or a value out of range is
refused with the key's name (and the nearest valid key for a typo), before anything runs.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

from chinet import ChiNetError

REQUIRED = object()  # a Key's default where every config must give the key


@dataclass(frozen=True)
class Key:
    """kind: 'int', 'float', 'bool', 'str' or 'ints' (a non-empty list of ints); lo, hi:
    inclusive bounds (None: open); default: the value of a key a config leaves out (REQUIRED:
    it may not; None: derived from other keys where it is used)."""

    kind: str
    lo: float | None = None
    hi: float | None = None
    default: object = REQUIRED

    @property
    def required(self) -> bool:
        return self.default is REQUIRED


_POS_INT, _RATE, _EPOCHS = Key("int", 1), Key("float", 0.0, 1.0), Key("int", 0)
# An augmentation left out is off.
_LR, _SCALE = Key("float", 1e-12, 10.0), Key("float", 0.0, 1.0, default=0.0)
SCHEMA: dict[str, dict[str, Key] | Key] = {
    "input": {"width": Key("int", 8, 8192), "height": Key("int", 8, 8192),
              "keep_aspect": Key("bool", default=True)},
    "net": {"width": Key("float", 0.01, 8.0), "hidden": _POS_INT, "lstm_layers": _POS_INT,
            "dropout": _RATE, "zoneout_h": _RATE, "zoneout_c": _RATE,
            "position_skip": Key("bool", default=False)},
    "stage1": {"epochs": _EPOCHS, "samples": _POS_INT, "az_step": Key("float", 1.0, 180.0),
               "el_step": Key("float", 1.0, 90.0), "depth_bins": _POS_INT, "batch": _POS_INT,
               "lr": _LR, "cycles": Key("int", 1, default=5)},
    "stage2": {"epochs_cnn": _EPOCHS, "epochs_rnn": _EPOCHS, "batch": _POS_INT, "lr": _LR,
               "cycles": Key("int", 1, default=5), "window": Key("int", 2),
               "stride": _POS_INT, "chunk_lengths": Key("ints", 2),
               "chunks": Key("int", 1, default=None),  # None: a quarter of the batch
               "feature_copies": Key("int", 0, default=4),
               "temporal_weight": Key("float", 0.0, 100.0, default=0.0)},
    "stage3": {"epochs": _EPOCHS, "lr": _LR, "step_every": Key("int", 1, default=9),
               "gamma": Key("float", 1e-6, 1.0, default=0.5),
               "patience": Key("int", 1, default=3),
               "train_cnn": Key("bool", default=False)},
    "augment": {"zoom": Key("float", 0.0, 0.9, default=0.0), "brightness": _SCALE,
                "contrast": _SCALE, "blur_p": _SCALE, "noise": _SCALE, "dropout_p": _SCALE,
                "rgb_drop_p": _SCALE, "rgb_gamma": Key("float", 0.0, 3.0, default=0.0),
                "rot_deg": Key("float", 0.0, 45.0, default=0.0)},
    "val_fraction": Key("float", 0.0, 0.9, default=0.15),
    "seed": Key("int", 0, default=0),
    "device": Key("str", default="auto"),
    "amp": Key("bool", default=True),
}


STAGES = ("s1", "s2_cnn", "s2_rnn", "s3")

# Keys whose effect begins after Stage 1, and the stage it begins in.  Every other key
# (the data split, the input, the CNN's width and dropout, the augmentation, the seed, the
# device) changes Stage 1 already.  The network builds its recurrent part after the CNN's
# heads, so the recurrent sizes leave the earlier stages' initial weights alone.
_RNN_KEYS = ("stage2.epochs_rnn", "stage2.window", "stage2.stride", "stage2.chunk_lengths",
             "stage2.chunks", "stage2.feature_copies", "stage2.temporal_weight", "net.hidden",
             "net.lstm_layers", "net.zoneout_h", "net.zoneout_c", "net.position_skip")
FIRST_STAGE = {**{k: "s2_cnn" for k in ("stage2.epochs_cnn", "stage2.batch", "stage2.lr",
                                        "stage2.cycles")},
               **{k: "s2_rnn" for k in _RNN_KEYS},
               **{f"stage3.{k}": "s3" for k in SCHEMA["stage3"]}}


def _spec(key: str) -> Key | None:
    node = SCHEMA
    for k in key.split("."):
        node = node.get(k) if isinstance(node, dict) else None
    return node if isinstance(node, Key) else None


def config_value(cfg: dict, key: str):
    """The value of dotted ``key`` in ``cfg``: where it is not set, the schema's default (so
    a config that leaves a key out trains as one that gives its default), else None."""
    node = cfg
    for k in key.split("."):
        if not isinstance(node, dict) or k not in node:
            spec = _spec(key)
            return None if spec is None or spec.required else spec.default
        node = node[k]
    return node


def with_defaults(cfg: dict) -> dict:
    """A copy of ``cfg`` with every key it leaves out set to the schema's default (keys
    whose default is derived, such as stage2.chunks, stay out)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg.items()}
    for name, spec in SCHEMA.items():
        keys = spec.items() if isinstance(spec, dict) else [(name, spec)]
        node = out.setdefault(name, {}) if isinstance(spec, dict) else out
        for key, k_spec in keys:
            if key not in node and not k_spec.required and k_spec.default is not None:
                node[key] = k_spec.default
    return out


def changed_keys(a: dict, b: dict) -> list[str]:
    """The dotted keys whose values differ between configs ``a`` and ``b``."""
    return [k for k in config_keys() if config_value(a, k) != config_value(b, k)]


def first_changed_stage(a: dict, b: dict) -> str | None:
    """The first stage whose training differs between configs ``a`` and ``b`` (None: they
    train the same).  Stages before it train bit for bit the same under both."""
    changed = [FIRST_STAGE.get(k, "s1") for k in changed_keys(a, b)]
    return min(changed, key=STAGES.index) if changed else None


def config_keys(schema=SCHEMA, prefix: str = "") -> list[str]:
    """Every valid dotted key, e.g. 'stage1.epochs'."""
    out = []
    for k, v in schema.items():
        out += config_keys(v, f"{prefix}{k}.") if isinstance(v, dict) else [prefix + k]
    return out


def suggest_key(key: str) -> str:
    """'; did you mean X?' for the nearest valid key, else the list of them."""
    near = difflib.get_close_matches(key, config_keys(), n=1, cutoff=0.6)
    return f"; did you mean {near[0]}?" if near else f" (valid keys: {', '.join(config_keys())})"


def _check_value(key: str, spec: Key, value, where: str):
    ok = {"int": isinstance(value, int) and not isinstance(value, bool),
          "float": isinstance(value, (int, float)) and not isinstance(value, bool),
          "bool": isinstance(value, bool), "str": isinstance(value, str),
          "ints": isinstance(value, list) and bool(value) and all(
              isinstance(v, int) and not isinstance(v, bool) for v in value)}[spec.kind]
    if not ok:
        kind = {"ints": "a list of whole numbers", "int": "a whole number", "float": "a number",
                "bool": "true or false", "str": "text"}[spec.kind]
        raise ChiNetError(f"{where}: {key} must be {kind}, got {value!r}")
    for v in value if spec.kind == "ints" else [value]:
        if spec.kind in ("int", "float", "ints") and not math.isfinite(v):
            raise ChiNetError(f"{where}: {key} must be finite, got {v!r}")
        if spec.lo is not None and v < spec.lo or spec.hi is not None and v > spec.hi:
            bounds = (f"at least {spec.lo:g}" if spec.hi is None else
                      f"between {spec.lo:g} and {spec.hi:g}")
            raise ChiNetError(f"{where}: {key} must be {bounds}, got {v!r}")


def check_config(cfg, where: str) -> dict:
    """``cfg`` itself when it matches SCHEMA; ``where`` names the config in messages."""
    if not isinstance(cfg, dict):
        raise ChiNetError(f"{where}: a config is a YAML mapping of sections, got "
                          f"{type(cfg).__name__}")
    for name, spec in SCHEMA.items():
        if isinstance(spec, dict):
            section = cfg.get(name)
            if not isinstance(section, dict):
                raise ChiNetError(f"{where}: section {name} is missing or not a mapping")
            unknown = [k for k in section if k not in spec]
            if unknown:
                raise ChiNetError(f"{where}: unknown key {name}.{unknown[0]}"
                                  + suggest_key(f"{name}.{unknown[0]}"))
            items = spec.items()
            values = section
            prefix = f"{name}."
        else:
            items, values, prefix = [(name, spec)], cfg, ""
        for key, k_spec in items:
            if key not in values:
                if k_spec.required:
                    raise ChiNetError(f"{where}: missing key {prefix}{key}")
                continue
            _check_value(prefix + key, k_spec, values[key], where)
    unknown = [k for k in cfg if k not in SCHEMA]
    if unknown:
        raise ChiNetError(f"{where}: unknown key {unknown[0]}" + suggest_key(unknown[0]))
    return cfg
