"""Config dataclasses as data: documented fields, JSON round trips with checked keys and types.

Every config of the package is a dataclass whose fields carry a docstring (the string literal right after
the field). These helpers read those docstrings (for the command-line help), turn a config into JSON-ready
dicts and back, and reject unknown keys and mistyped values with a message naming the key, so a saved
``config.json`` can be read back and reproduces the run.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import textwrap
import types
import typing
from functools import cache
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

from mast3r_sfm_dpp.core.errors import UserError

T = TypeVar("T")


@cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its docstring (whitespace folded), for a dataclass and its bases."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body
        for stmt, nxt in zip(body, body[1:]):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


@cache
def field_types(cls: type) -> dict[str, Any]:
    """Field name -> resolved type annotation."""
    return get_type_hints(cls)


def config_to_dict(config: Any) -> dict:
    """A dataclass config as a JSON-ready dict (nested configs as dicts, tuples as lists)."""
    return dataclasses.asdict(config)


def config_from_dict(cls: type[T], data: dict, source: str = "config") -> T:
    """Build ``cls`` from ``data`` (as written by :func:`config_to_dict`), checking every key and value.

    Missing keys take the field's default. Raises :class:`UserError` naming ``source`` and the dotted key
    for an unknown key or a value of the wrong type.
    """
    if not isinstance(data, dict):
        raise UserError(f"{source}: expected an object, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{source}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(names))})")
    hints = field_types(cls)
    values = {name: coerce(hints[name], value, f"{source}.{name}") for name, value in data.items()}
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{source}: {exc}") from None


def coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` checked against (and converted to) the annotation ``tp``; :class:`UserError` if it does not fit."""
    origin, args = get_origin(tp), get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return coerce(arg, value, where)
            except UserError as exc:
                errors.append(str(exc))
        raise UserError(errors[0] if len(errors) == 1 else f"{where}: {value!r} fits none of {tp}")
    if origin is Literal:
        if value not in args:
            raise UserError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if dataclasses.is_dataclass(tp):
        return config_from_dict(tp, value, where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            items = [coerce(args[0], v, f"{where}[{k}]") for k, v in enumerate(value)]
        elif origin is tuple and args:
            if len(args) != len(value):
                raise UserError(f"{where}: expected {len(args)} values, got {len(value)}")
            items = [coerce(a, v, f"{where}[{k}]") for k, (a, v) in enumerate(zip(args, value))]
        else:
            items = [coerce(args[0], v, f"{where}[{k}]") if args else v for k, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise UserError(f"{where}: expected an object, got {value!r}")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise UserError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(float(value)):
            raise UserError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise UserError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise UserError(f"{where}: cannot read a {getattr(tp, '__name__', tp)} from {value!r}")


def replace_path(config: T, path: str, value: Any) -> T:
    """A copy of ``config`` with the (dotted) field ``path`` set to ``value``, e.g. ``"align.level"``."""
    head, _, rest = path.partition(".")
    if rest:
        value = replace_path(getattr(config, head), rest, value)
    return dataclasses.replace(config, **{head: value})


def resolve_path(cls: type, path: str) -> tuple[type, str]:
    """The dataclass that owns the dotted field ``path`` of ``cls``, and the field's own name."""
    head, _, rest = path.partition(".")
    if not rest:
        if head not in {f.name for f in dataclasses.fields(cls)}:
            raise KeyError(f"{cls.__name__} has no field {head!r}")
        return cls, head
    return resolve_path(typing.cast(type, field_types(cls)[head]), rest)


class FieldTypeError(UserError, TypeError):
    """A config field of the wrong type: a ``TypeError`` for library callers, a :class:`UserError` (message,
    no traceback) on the command line."""


def check_field_types(config: Any) -> None:
    """Check every field of the dataclass instance ``config`` against its annotation (call it first thing in
    ``__post_init__``).

    The simple annotations are checked: ``str``, ``int`` (not ``bool``), ``float`` (an int or float, not
    ``bool``, not NaN), ``bool``, ``Literal[...]``, a nested dataclass, and unions of these with ``None``;
    others (containers, ``Any``) are left to the class. Raises :class:`FieldTypeError` (a ``TypeError``) naming
    ``Class.field`` for a value of the wrong type, :class:`UserError` for a value of the right type outside a
    ``Literal``'s choices or a NaN. Call it before anything uses the values (the ``check_*`` helpers of
    :mod:`mast3r_sfm_dpp.core.checks` check types themselves and may come first, for their own messages).
    """
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"check_field_types expects a dataclass instance, got {config!r}")
    hints = field_types(type(config))
    for f in dataclasses.fields(config):
        where = f"{type(config).__name__}.{f.name}"
        problem = _type_problem(hints[f.name], getattr(config, f.name))
        if problem is not None:
            kind, expected = problem
            value = getattr(config, f.name)
            message = f"{where} must be {expected}, got {value!r:.80} ({type(value).__name__})"
            raise (UserError(message) if kind == "value" else FieldTypeError(message))


def _type_problem(tp: Any, value: Any) -> tuple[str, str] | None:
    """``None`` if ``value`` fits ``tp`` (or ``tp`` is not a simple annotation), else ``(kind, expected)`` with
    kind ``"type"`` (wrong type) or ``"value"`` (right type, not one of a Literal's choices)."""
    origin, args = get_origin(tp), get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        problems = [_type_problem(arg, value) for arg in args if arg is not type(None)]
        if any(p is None for p in problems):
            return None
        expected = " or ".join(p[1] for p in problems) + (" or None" if type(None) in args else "")
        return ("value" if any(p[0] == "value" for p in problems) else "type"), expected
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return None
        expected = "one of " + ", ".join(map(repr, args))
        return ("value" if any(type(value) is type(a) for a in args) else "type"), expected
    if dataclasses.is_dataclass(tp):
        return None if isinstance(value, tp) else ("type", f"a {tp.__name__}")
    simple = {bool: (lambda v: isinstance(v, bool), "true or false"),
              int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
              float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
              str: (lambda v: isinstance(v, str), "a string")}
    if tp in simple:
        fits, expected = simple[tp]
        if not fits(value):
            return "type", expected
        return ("value", "a number, not NaN") if tp is float and math.isnan(value) else None
    return None
