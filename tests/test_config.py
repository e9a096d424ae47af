from dataclasses import dataclass, field
from typing import Literal

import pytest

from di2_trl.config import Config, ConfigError, load_yaml, save_yaml


@dataclass
class Inner(Config):
    width: int = 8
    act: Literal["gelu", "relu"] = "gelu"


@dataclass
class Outer(Config):
    lr: float = 1e-4
    name: str = "x"
    cams: tuple[str, ...] = ("front", "wrist")
    inner: Inner = field(default_factory=Inner)
    maybe: int | None = None


def test_roundtrip_yaml(tmp_path):
    cfg = Outer(lr=3e-4, inner=Inner(width=4))
    save_yaml(cfg, tmp_path / "c.yaml")
    assert load_yaml(Outer, tmp_path / "c.yaml") == cfg


def test_overrides_parse_types():
    cfg = Outer().with_overrides(["inner.width=16", "lr=0.01", "cams=[front]", "maybe=3"])
    assert cfg.inner.width == 16 and cfg.lr == 0.01 and cfg.cams == ("front",) and cfg.maybe == 3


def test_unknown_key_names_file_and_key(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("inner:\n  widht: 3\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*inner.widht.*did you mean 'inner.width'"):
        load_yaml(Outer, p)


@pytest.mark.parametrize(
    "override, match",
    [
        ("inner.width=abc", "must be an integer"),
        ("inner.act=tanh", "not one of"),
        ("nope=1", "unknown key 'nope'"),
        ("lr", "key=value"),
        ("inner.width.x=1", "unknown key"),
    ],
)
def test_bad_overrides(override, match):
    with pytest.raises(ConfigError, match=match):
        Outer().with_overrides([override])


def test_diff_lists_changed_keys():
    assert Outer().diff(Outer(inner=Inner(width=2))) == ["inner.width: 8 != 2"]
