from dataclasses import dataclass, field

import pytest

from astrofeat.config import ConfigError, load_config, save_config


@dataclass
class Inner:
    steps: int = 10
    lr: float = 1e-3


@dataclass
class Outer:
    name: str = "x"
    train: Inner = field(default_factory=Inner)


def test_defaults_yaml_and_overrides(tmp_path):
    y = tmp_path / "c.yaml"
    y.write_text("name: y\ntrain:\n  steps: 20\n")
    cfg = load_config(Outer, y, ["train.lr=0.5"])
    assert cfg.name == "y" and cfg.train.steps == 20 and cfg.train.lr == 0.5
    save_config(cfg, tmp_path / "out.json")
    assert '"steps": 20' in (tmp_path / "out.json").read_text()


def test_unknown_key_is_an_error(tmp_path):
    y = tmp_path / "c.yaml"
    y.write_text("train:\n  stepz: 20\n")
    with pytest.raises(ConfigError, match="stepz"):
        load_config(Outer, y)
    with pytest.raises(ConfigError, match="bogus"):
        load_config(Outer, None, ["train.bogus=1"])


def test_wrong_type_is_an_error():
    with pytest.raises(ConfigError):
        load_config(Outer, None, ["train.steps=abc"])


def test_missing_file():
    with pytest.raises(ConfigError, match="not found"):
        load_config(Outer, "/nonexistent.yaml")
