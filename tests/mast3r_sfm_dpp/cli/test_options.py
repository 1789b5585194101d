"""Command-line options generated from the config dataclasses: one source for names, defaults and help."""
from __future__ import annotations

import argparse
import dataclasses

import pytest

from mast3r_sfm_dpp.cli import app, common
from mast3r_sfm_dpp.cli.options import (
    add_config_options,
    apply_options,
    dest_of,
    option_name,
    plain_text,
)
from mast3r_sfm_dpp.core.config import field_docs, resolve_path
from mast3r_sfm_dpp.sfm.pipeline import RunConfig

ALL = [*common.PAIRWISE_OPTIONS, *common.FILTER_OPTIONS, *common.ALIGN_OPTIONS, *common.EXPORT_OPTIONS]


def _parser(paths) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_config_options(p, RunConfig, paths)
    return p


def _field_default(path: str):
    owner, name = resolve_path(RunConfig, path)
    f = next(f for f in dataclasses.fields(owner) if f.name == name)
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


@pytest.mark.parametrize("path", ALL)
def test_each_option_has_the_field_default_and_docstring(path):
    p = _parser([path])
    args = p.parse_args([])
    assert getattr(args, dest_of(path)) == _field_default(path)
    action = next(a for a in p._actions if a.dest == dest_of(path))
    owner, name = resolve_path(RunConfig, path)
    assert plain_text(field_docs(owner)[name])[:30] in " ".join(action.help.split())
    assert f"--{option_name(path)}" in action.option_strings


def test_option_names_are_unique():
    names = [option_name(p) for p in ALL]
    assert len(names) == len(set(names))


def test_only_given_options_override_a_base_config():
    p = _parser(ALL)
    base = RunConfig(tau=0.9, glb=True, align=dataclasses.replace(RunConfig().align, niter2=7))
    cfg = apply_options(base, p.parse_args(["--level", "coarse", "--no-filter", "--tau", "0.8"]), ALL)
    assert cfg.align.level == "coarse" and cfg.align.niter2 == 7 and cfg.glb      # untouched fields kept
    assert cfg.tau == 0.8 and not cfg.filter_enabled  # given one = default value
    assert apply_options(base, p.parse_args([]), ALL) == base


def test_types_and_choices_come_from_the_annotations(capsys):
    p = _parser(ALL)
    args = p.parse_args(["--batch-size", "3", "--device", "cpu", "--threads", "none", "--autocast", "bf16"])
    cfg = apply_options(RunConfig(), args, ALL)
    assert (cfg.pairwise.batch_size, cfg.pairwise.device, cfg.align.num_threads, cfg.pairwise.autocast) == (
        3, "cpu", None, "bf16")
    for bad in (["--vote", "three"], ["--batch-size", "x"], ["--level", "fine"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)
    assert "invalid choice" in capsys.readouterr().err


def test_run_and_pairwise_share_their_options():
    def options(command):
        parser = app.build_parser(command)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
        return {s for a in sub._actions for s in a.option_strings}

    shared = {f"--{option_name(p)}" for p in [*common.PAIRWISE_OPTIONS, *common.FILTER_OPTIONS]}
    assert shared <= options("run") and shared <= options("pairwise")
    assert {"--min-matches", "--geometry", "--dist-timeout-s"} <= options("run")
    assert {f"--{option_name(p)}" for p in common.ALIGN_OPTIONS} <= options("align")
