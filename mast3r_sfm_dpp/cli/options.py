"""Command-line options generated from the config dataclasses (one source of truth for names, defaults, help).

A command lists the dotted fields of its root config that it exposes (``"tau"``, ``"pairwise.vote"``,
``"align.level"``); each becomes ``--name`` (the last part, dashes for underscores, or a rename) with the
field's type, its ``Literal`` choices, its docstring as help and its default shown. Parsed values are set on
a base config (the defaults, or a saved ``config.json``) only where the user gave the option, so
``run --config OUT/config.json --tau 0.9`` changes tau and nothing else.
"""
from __future__ import annotations

import argparse
import dataclasses
import types
from collections.abc import Sequence
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from mast3r_sfm_dpp.core.config import field_docs, field_types, replace_path, resolve_path

T = TypeVar("T")

OPTION_NAMES = {"pairs_file": "pairs", "filter_enabled": "filter", "timeout_s": "dist-timeout-s"}
"""Fields whose option name is not the field name (``--pairs``, ``--filter/--no-filter``, ...)."""


def option_name(path: str) -> str:
    """``"pairwise.batch_size"`` -> ``"batch-size"``."""
    leaf = path.rpartition(".")[2]
    return OPTION_NAMES.get(leaf, leaf.replace("_", "-"))


def dest_of(path: str) -> str:
    """The argparse destination of a field path (unique per path)."""
    return "cfg__" + path.replace(".", "__")


def add_config_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, root: type,
                       paths: Sequence[str]) -> None:
    """One option per dotted field of ``root`` in ``paths`` (defaults suppressed: see :func:`apply_options`)."""
    for path in paths:
        owner, name = resolve_path(root, path)
        default = _default(owner, name)
        tp = field_types(owner)[name]
        doc = field_docs(owner).get(name, "")
        kwargs: dict[str, Any] = {"dest": dest_of(path), "default": argparse.SUPPRESS}
        base, optional = _unwrap_optional(tp)
        if base is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
            shown = "on" if default else "off"
        else:
            if get_origin(base) is Literal:
                kwargs["choices"] = get_args(base)
            elif base in (int, float, str):
                kwargs["type"] = _nullable(base) if optional else base
            else:
                raise TypeError(f"{owner.__name__}.{name}: no command-line form for {tp}")
            shown = "none" if default is None else f"{default:g}" if isinstance(default, float) else str(default)
            kwargs["metavar"] = None if "choices" in kwargs else name.upper()
        kwargs["help"] = f"{doc} (default: {shown})".replace("%", "%%").strip()
        parser.add_argument(f"--{option_name(path)}", **kwargs)


def apply_options(config: T, args: argparse.Namespace, paths: Sequence[str]) -> T:
    """``config`` with every option of ``paths`` that was given on the command line set."""
    for path in paths:
        dest = dest_of(path)
        if hasattr(args, dest):
            config = replace_path(config, path, getattr(args, dest))
    return config


def given(args: argparse.Namespace, path: str) -> bool:
    """Whether the option of ``path`` was given on the command line."""
    return hasattr(args, dest_of(path))


def _default(owner: type, name: str) -> Any:
    field = next(f for f in dataclasses.fields(owner) if f.name == name)
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _nullable(base: type):
    def parse(text: str):
        return None if text.lower() in ("none", "") else base(text)

    parse.__name__ = base.__name__
    return parse
