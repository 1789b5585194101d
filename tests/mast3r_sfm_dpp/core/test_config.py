"""Config dataclasses as data: field docstrings, JSON round trips, checked keys and types."""
from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Literal, Union

import pytest

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.config import (
    check_field_types,
    config_from_dict,
    config_to_dict,
    field_docs,
    field_types,
    replace_path,
    resolve_path,
)
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.pairwise.matching import MatchingConfig
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig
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
    assert back.tau == 0.9 and back.pairwise.geometry == "all"  # no filter -> every pair needs its geometry
    assert not hasattr(back.pairwise, "tau")  # one tau: the run's
    with pytest.raises(UserError, match="level"):
        config_from_dict(RunConfig, {"align": {"level": "fine"}})


def test_paths_into_nested_configs():
    assert resolve_path(RunConfig, "align.level") == (AlignConfig, "level")
    cfg = replace_path(RunConfig(), "align.niter2", 0)
    assert cfg.align.niter2 == 0 and RunConfig().align.niter2 != 0
    with pytest.raises(KeyError):
        resolve_path(RunConfig, "align.speed")


# --- every config of a run checks its fields on construction --------------------------------------------------

CONFIGS = (RunConfig, AlignConfig, PairwiseConfig, MatchingConfig, PreprocessConfig)


def bad_values(tp) -> list:
    """Values that do not fit the annotation ``tp`` (derived from it, not from the class)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return [v for v in bad_values(inner[0]) if v is not None] if len(inner) == 1 else []
    if origin is Literal:
        return ["nonsense", 64, None]
    if dataclasses.is_dataclass(tp):
        return [64, "coarse", None]
    return {str: [5, None, b"x"], int: ["1", 1.5, True, None], float: ["0.5", True, math.nan, None],
            bool: [1, "yes", None]}.get(tp, [])


TYPE_CASES = [(cls, name, value) for cls in CONFIGS for name, tp in field_types(cls).items()
              for value in bad_values(tp)]


@pytest.mark.parametrize("cls, name, value", TYPE_CASES, ids=lambda v: repr(v)[:20])
def test_every_field_of_the_wrong_type_is_refused_naming_it(cls, name, value):
    with pytest.raises((TypeError, UserError, ValueError), match=name):
        cls(**{name: value})


RANGE_CASES = [
    (RunConfig, "tsdf_voxel", 0), (RunConfig, "tsdf_voxel", -1.0), (RunConfig, "tsdf_voxel", math.inf),
    (RunConfig, "graph", "swin"), (RunConfig, "graph", "swin-0"), (RunConfig, "graph", "coarse"),
    (RunConfig, "seed", -1), (RunConfig, "conf_threshold", math.inf), (RunConfig, "tau", 1.5),
    (RunConfig, "min_matches", -1), (RunConfig, "timeout_s", 0),
    (AlignConfig, "coarse_loss", "huber"), (AlignConfig, "fine_loss", "gamma-0"), (AlignConfig, "fine_loss", "gamma-x"),
    (AlignConfig, "coarse_scale", 0), (AlignConfig, "fine_scale", -3.0), (AlignConfig, "ba_loss_scale", 0.0),
    (AlignConfig, "fine_step_px", 0.0),
    (AlignConfig, "weiszfeld_iters", -1), (AlignConfig, "focal_prior", -0.01), (AlignConfig, "depth_prior", 0),
    (AlignConfig, "pp_prior", math.inf), (AlignConfig, "coarse_anneal", 0.5), (AlignConfig, "niter1", -1),
    (AlignConfig, "fine_depth_weight", -1), (AlignConfig, "fine_outlier_factor", 0), (AlignConfig, "subsample", 0),
    (PairwiseConfig, "partner_stride", 0), (PairwiseConfig, "batch_size", 0),
    (PairwiseConfig, "encoding_budget_mb", -1),
    (MatchingConfig, "min_conf", -1.0), (MatchingConfig, "border", -1), (MatchingConfig, "block_size", 0),
    (MatchingConfig, "max_iter", 0), (MatchingConfig, "pixel_tol", math.inf),
]


@pytest.mark.parametrize("cls, name, value", RANGE_CASES, ids=lambda v: repr(v)[:20])
def test_values_out_of_range_are_refused_naming_the_field(cls, name, value):
    with pytest.raises(UserError, match=name):
        cls(**{name: value})


def test_good_values_are_accepted_and_ints_stand_for_floats():
    assert RunConfig(tau=1, tsdf_voxel=1, graph="swin-3", seed=5).tsdf_voxel == 1
    assert AlignConfig(coarse_loss="gamma-1.5", fine_step_px=1).fine_step_px == 1
    assert MatchingConfig(pixel_tol=2).pixel_tol == 2


def test_check_field_types_messages():
    @dataclasses.dataclass
    class Small:
        mode: Literal["a", "b"] | None = "a"
        count: int = 1

    with pytest.raises(UserError, match=r"Small.mode must be one of 'a', 'b' or None, got 'c' \(str\)"):
        check_field_types(Small(mode="c"))
    with pytest.raises(TypeError, match=r"Small.count must be an integer, got True \(bool\)"):
        check_field_types(Small(count=True))
    with pytest.raises(TypeError, match="dataclass instance"):
        check_field_types(Small)
