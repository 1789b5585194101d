"""State-dict names, order, shapes and aliases against the official listings (*_state_dict.tsv).

Full-size models are built on the ``meta`` device (no memory, no initialisation).
"""
from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from backbone.checkpoint import read_checkpoint
from backbone.config import DGPP_VITL_512, MAST3R_VITL_512, ModelConfig
from backbone.model import MASt3R


def read_listing(path: Path) -> list[dict[str, str]]:
    """Rows of an official state-dict listing (comment lines start with '#')."""
    lines = [line for line in path.read_text().splitlines() if line and not line.startswith("#")]
    return list(csv.DictReader(lines, delimiter="\t"))


def check_against_listing(config: ModelConfig, path: Path) -> int:
    with torch.device("meta"):
        model = MASt3R(config)
    rows = read_listing(path)
    state = model.state_dict()
    ours = list(state)
    theirs = [r["key"] for r in rows]
    missing, extra = sorted(set(theirs) - set(ours)), sorted(set(ours) - set(theirs))
    assert not missing and not extra, f"{path.name}: missing {missing[:10]}, unexpected {extra[:10]}"
    assert ours == theirs, f"{path.name}: same keys, different order"
    for r in rows:
        shape = tuple(int(s) for s in r["shape"].split(",")) if r["shape"] else ()
        assert tuple(state[r["key"]].shape) == shape, f"{r['key']}: {tuple(state[r['key']].shape)} != {shape}"
        assert str(state[r["key"]].dtype) == f"torch.{r['dtype']}", r["key"]
        assert r["kind"] == "parameter", f"{r['key']} is a {r['kind']} in the listing"
    params = dict(model.named_parameters(remove_duplicate=False))
    assert set(params) == set(ours) and not list(model.buffers()), "every entry must be a parameter, no buffers"
    aliases = [(r["key"], r["same_tensor_as"]) for r in rows if r["same_tensor_as"]]
    for key, other in aliases:
        assert params[key] is params[other], f"{key} is not the same tensor as {other}"
    distinct = {id(p) for p in params.values()}
    assert len(distinct) == len(rows) - len(aliases)
    return len(rows)


@pytest.mark.parametrize("name, config", [("dpp", DGPP_VITL_512), ("mast3r", MAST3R_VITL_512)])
def test_full_size_state_dicts(manifest, reference, name, config):
    n = check_against_listing(config, reference / manifest["full_size_state_dicts"][name])
    print(f"{name}: {n} entries match")


def test_full_size_parameter_count(manifest, reference):
    """Deduplicated parameter count from the listing header equals the model's."""
    path = reference / manifest["full_size_state_dicts"]["dpp"]
    header = next(line for line in path.read_text().splitlines() if "numel_unique=" in line)
    expected = int(header.split("numel_unique=")[1].split()[0])
    with torch.device("meta"):
        model = MASt3R(DGPP_VITL_512)
    assert sum(p.numel() for p in model.parameters()) == expected


def test_tiny_state_dict(manifest, reference, tiny_checkpoint):
    config = read_checkpoint(tiny_checkpoint)[1]
    n = check_against_listing(config, reference / manifest["state_dict"])
    print(f"tiny: {n} entries match")
