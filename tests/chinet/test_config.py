from importlib import resources

import pytest
import yaml

from chinet import ChiNetError
from chinet.checkpoint import load_config, require_same_training
from chinet.config import SCHEMA, config_keys, first_changed_stage


def _shipped(name: str) -> dict:
    """A shipped config as its YAML file gives it (no defaults filled in)."""
    return yaml.safe_load((resources.files("chinet") / "configs" / f"{name}.yaml").read_text())


def test_a_loaded_config_gives_every_key_with_a_default():
    raw = _shipped("tiny")
    assert "rgb_gamma" not in raw["augment"] and "train_cnn" in raw["stage3"]
    cfg = load_config("tiny")
    for key in config_keys():
        section, _, name = key.rpartition(".")
        spec = SCHEMA[section][name] if section else SCHEMA[name]
        node = cfg[section] if section else cfg
        if spec.default is None:  # derived where it is used
            assert (name in node) == (name in raw[section]), key
        else:
            assert name in node, key
    assert cfg["augment"]["rgb_gamma"] == 0.0 and cfg["stage3"]["train_cnn"] is False


def test_a_key_left_out_trains_as_its_default_given_explicitly(tmp_path):
    """A run trained without a key in its config continues under --set KEY=default, and is
    refused under another value (the run's config is as the checkpoint saved it: no
    defaults filled in, as in runs from before the schema had them)."""
    saved = _shipped("tiny")
    ckpt = {"config": saved, "modality": "rgbt"}
    require_same_training(tmp_path, ckpt, load_config("tiny", {"augment.rgb_gamma": 0}),
                          "rgbt")
    assert first_changed_stage(saved, load_config("tiny", {"stage3.patience": 3})) is None
    with pytest.raises(ChiNetError, match=r"trained with augment.rgb_gamma=0.0, this config "
                                          r"has 0.5"):
        require_same_training(tmp_path, ckpt, load_config("tiny", {"augment.rgb_gamma": 0.5}),
                              "rgbt")
    assert first_changed_stage(saved, load_config("tiny", {"stage3.patience": 5})) == "s3"
