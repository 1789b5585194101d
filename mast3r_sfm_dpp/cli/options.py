"""Command-line options generated from the config dataclasses (one source of truth for names, defaults, help).

A command lists the dotted fields of its root config that it exposes (``"tau"``, ``"pairwise.vote"``,
``"align.level"``); each becomes ``--name`` (the last part, dashes for underscores, or the root's rename in
:data:`OPTION_NAMES`) with the field's type, its ``Literal`` choices, its docstring as help and its default
shown. Parsed values are set on a base config (the defaults, or a saved ``config.json``) only where the user
gave the option, so ``run --config OUT/config.json --tau 0.9`` changes tau and nothing else.

One spelling per concept across the commands (``--size``, ``--mapper``, ``--threads``, ``--autocast``, metavar
``PAIRS``); the spellings of earlier releases in :data:`DEPRECATED` keep working for one release, with a
warning naming the new one (:func:`add_deprecated_aliases`, applied to every command's parser).
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import types
from collections.abc import Sequence
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from mast3r_sfm_dpp.core.config import (
    field_docs,
    field_types,
    replace_path,
    resolve_path,
)

T = TypeVar("T")
log = logging.getLogger(__name__)

OPTION_NAMES: dict[str, dict[str, str]] = {
    "RunConfig": {"pairs_file": "pairs", "filter_enabled": "filter", "timeout_s": "dist-timeout-s",
                  "align.device": "align-device", "align.num_threads": "threads", "tsdf_voxel": "tsdf",
                  "seed": "retrieval-seed"},
    "ColmapRunConfig": {"colmap.max_num_features": "max-features", "colmap.seed": "colmap-seed",
                        "colmap.num_threads": "threads"},
}
"""Per root config class: the fields (dotted path, else the last part) whose option is not named after the field
(``--pairs``, ``--filter/--no-filter``, ``colmap --colmap-seed``, ...)."""
DEFAULT_ROOT = "RunConfig"
"""The root config whose names :func:`option_name` gives when it is not told one."""

METAVARS = {"pairs_file": "PAIRS", "timeout_s": "SECONDS", "tsdf_voxel": "VOXEL", "ba_depth_sigma": "SIGMA",
            "encoding_budget_mb": "MIB", "size": "PX", "weights": "NAME", "masks": "DIR", "intrinsics": "FILE",
            "poses": "FILE", "blur_ratio": "RATIO", "device": "DEVICE", "graph": "GRAPH", "tau": "TAU",
            "max_image_size": "PX", "threshold": "M", "cache_dir": "DIR"}
"""Field name -> metavar, where the type's (``N`` for integers, ``VALUE`` otherwise) says too little."""

DEPRECATED: dict[str, tuple[str, ...]] = {
    "--size": ("--image-size",),
    "--mapper": ("--colmap-mapper",),
    "--threads": ("--align-threads",),
    "--no-autocast": ("--no-amp",),
    "--retrieval-seed": ("--seed",),
    "--colmap-seed": ("--seed",),
}
"""Current option -> its spellings of the previous release, accepted (with a warning) until the next one.
An old spelling is added only to a command that has the new option and not already an option of that name."""

GIVEN = "_given_options"
"""Namespace attribute: the destinations of the generated options the user gave."""


def option_name(path: str, prefix: str = "", root: type | None = None) -> str:
    """``"pairwise.batch_size"`` -> ``"batch-size"`` (renames of ``root``, default :data:`DEFAULT_ROOT`, in
    :data:`OPTION_NAMES`); ``prefix`` goes in front (``"colmap-"``: options of a second config on a command)."""
    names = OPTION_NAMES.get(DEFAULT_ROOT if root is None else root.__name__, {})
    leaf = path.rpartition(".")[2]
    return prefix + names.get(path, names.get(leaf, leaf.replace("_", "-")))


def dest_of(path: str, prefix: str = "", root: type | None = None) -> str:
    """The argparse destination of a field path (the option name with underscores: ``args.batch_size``)."""
    return option_name(path, prefix, root).replace("-", "_")


def _mark(namespace: argparse.Namespace, dest: str) -> None:
    given = getattr(namespace, GIVEN, set())
    given.add(dest)
    setattr(namespace, GIVEN, given)


class _StoreGiven(argparse.Action):
    """``store`` that remembers the option was given."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        _mark(namespace, self.dest)


class _BooleanGiven(argparse.BooleanOptionalAction):
    """``--x/--no-x`` that remembers the option was given."""

    def __call__(self, parser, namespace, values, option_string=None):
        super().__call__(parser, namespace, values, option_string)
        _mark(namespace, self.dest)


def add_config_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, root: type,
                       paths: Sequence[str], prefix: str = "") -> None:
    """One option per dotted field of ``root`` in ``paths``, with the field's default (see :func:`apply_options`)."""
    for path in paths:
        owner, name = resolve_path(root, path)
        default = _default(owner, name)
        tp = field_types(owner)[name]
        doc = plain_text(field_docs(owner).get(name, ""))
        kwargs: dict[str, Any] = {"dest": dest_of(path, prefix, root), "default": default, "action": _StoreGiven}
        base, optional = _unwrap_optional(tp)
        if base is bool:
            kwargs["action"] = _BooleanGiven
            shown = "on" if default else "off"
        else:
            if get_origin(base) is Literal:
                kwargs["choices"] = get_args(base)
            elif base in (int, float, str):
                kwargs["type"] = _nullable(base) if optional else base
            else:
                raise TypeError(f"{owner.__name__}.{name}: no command-line form for {tp}")
            shown = "none" if default is None else f"{default:g}" if isinstance(default, float) else str(default)
            kwargs["metavar"] = None if "choices" in kwargs else metavar(name, base)
        kwargs["help"] = f"{doc} (default: {shown})".replace("%", "%%").strip()
        flag = option_name(path, prefix, root)
        parser.add_argument(f"--{flag}", **kwargs)
        if optional and "choices" in kwargs:  # --autocast bf16 / --no-autocast
            parser.add_argument(f"--no-{flag}", dest=kwargs["dest"], action=_StoreNoneGiven,
                                help=f"turn --{flag} off (none)")
    add_deprecated_aliases(parser)


def metavar(name: str, tp: type) -> str:
    """A human metavar for field ``name`` of type ``tp``: :data:`METAVARS`, else ``N`` (integers) or ``VALUE``."""
    return METAVARS.get(name, "N" if tp is int else "VALUE")


class _StoreNoneGiven(argparse.Action):
    """``--no-x``: set the option of an optional field to ``None`` (and remember it was given)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, None)
        _mark(namespace, self.dest)


class _Deprecated(argparse.Action):
    """An old spelling of ``target``'s option: warns naming the new one, then does what ``target`` does."""

    def __init__(self, option_strings, dest, target: argparse.Action, new: str, **kwargs):
        super().__init__(option_strings, dest, nargs=target.nargs, type=target.type, choices=target.choices,
                         metavar=target.metavar, help=argparse.SUPPRESS)
        self.target, self.new = target, new

    def __call__(self, parser, namespace, values, option_string=None):
        log.warning("%s is deprecated and goes in the next release: use %s", option_string, self.new)
        self.target(parser, namespace, values, self.new)


def add_deprecated_aliases(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """Accept the old spellings (:data:`DEPRECATED`) of the options ``parser`` has (idempotent; hidden in --help)."""
    taken = parser._option_string_actions
    for action in list(parser._actions):
        for new in action.option_strings:
            for old in DEPRECATED.get(new, ()):
                if old not in taken:
                    parser.add_argument(old, dest=action.dest, action=_Deprecated, target=action, new=new)


def apply_options(config: T, args: argparse.Namespace, paths: Sequence[str], only_given: bool = True,
                  prefix: str = "") -> T:
    """``config`` with the options of ``paths`` set: those the user gave (``only_given``) or all of them."""
    root = type(config)
    for path in paths:
        if not only_given or given(args, path, prefix, root):
            config = replace_path(config, path, getattr(args, dest_of(path, prefix, root)))
    return config


def given(args: argparse.Namespace, path: str, prefix: str = "", root: type | None = None) -> bool:
    """Whether the option of ``path`` (a field of ``root``, default :data:`DEFAULT_ROOT`) was given."""
    return dest_of(path, prefix, root) in getattr(args, GIVEN, set())


def plain_text(doc: str) -> str:
    """A field docstring for a terminal: Sphinx roles and literals as plain words, no "Default ..." sentence
    (the generated help shows the default)."""
    doc = re.sub(r":\w+:`~?(?:[\w.]+\.)?([^`]+)`", r"\1", doc)
    doc = re.sub(r"``([^`]+)``", r"\1", doc)
    doc = re.sub(r"\s*Default:? [^.]*\.", "", doc)
    doc = re.sub(r"\s*\(default\)", "", doc)                      # "'four' (default): ..." -> "'four': ..."
    doc = re.sub(r"\(default[,;:]?\s+", "(", doc)                  # "(default, ~3 MB)" -> "(~3 MB)"
    doc = re.sub(r"[,;]\s*default\)", ")", doc)                     # "(..., default)" -> "(...)"
    return doc.strip()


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
