"""Config dataclasses as data: field docstrings, JSON round trips, checked keys and types."""
from __future__ import annotations

import dataclasses
import json
from typing import Literal

import pytest

from mast3r_sfm_dpp.core.config import (
    config_from_dict,
    config_to_dict,
    field_docs,
    replace_path,
    resolve_path,
)
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.pipeline import RunConfig


@dataclasses.dataclass
class Inner:
    mode: Literal["a", "b"] = "a"
    """The mode."""
    sizes: tuple[int, ...] = (1, 2)


@dataclasses.dataclass
class Outer:
    rate: float = 0.5
    """How fast,
    over two lines."""
    name: str | None = None
    inner: Inner = dataclasses.field(default_factory=Inner)
    """Nested."""


def test_field_docs_are_the_string_after_each_field():
    assert field_docs(Outer) == {"rate": "How fast, over two lines.", "inner": "Nested."}
    assert field_docs(Inner) == {"mode": "The mode."}


def test_round_trip_through_json():
    cfg = Outer(rate=2, name="x", inner=Inner(mode="b", sizes=(3,)))
    back = config_from_dict(Outer, json.loads(json.dumps(config_to_dict(cfg))))
    assert back == cfg and isinstance(back.inner.sizes, tuple)


def test_missing_keys_take_defaults():
    assert config_from_dict(Outer, {"inner": {}}) == Outer()


@pytest.mark.parametrize("data, message", [
    ({"speed": 1}, "cfg.json: unknown key(s) speed"),
    ({"rate": "fast"}, "cfg.json.rate: expected a number"),
    ({"rate": True}, "cfg.json.rate: expected a number"),
    ({"rate": float("nan")}, "cfg.json.rate: expected a number"),
    ({"inner": {"mode": "c"}}, "cfg.json.inner.mode: 'c' is not one of 'a', 'b'"),
    ({"inner": {"sizes": [1, "2"]}}, "cfg.json.inner.sizes[1]: expected an integer"),
    ({"inner": []}, "cfg.json.inner: expected an object"),
    ({"name": 3}, "cfg.json.name: expected a string"),
])
def test_bad_values_name_the_key(data, message):
    with pytest.raises(UserError, match=message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        config_from_dict(Outer, data, source="cfg.json")


def test_run_config_round_trip_and_validation():
    cfg = RunConfig(tau=0.9, filter_enabled=False)
    back = config_from_dict(RunConfig, json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    assert back.pairwise.tau == 0.9 and back.pairwise.geometry == "all"  # one tau; no filter -> all geometry
    with pytest.raises(UserError, match="level"):
        config_from_dict(RunConfig, {"align": {"level": "fine"}})


def test_paths_into_nested_configs():
    assert resolve_path(RunConfig, "align.level") == (AlignConfig, "level")
    cfg = replace_path(RunConfig(), "align.niter2", 0)
    assert cfg.align.niter2 == 0 and RunConfig().align.niter2 != 0
    with pytest.raises(KeyError):
        resolve_path(RunConfig, "align.speed")
