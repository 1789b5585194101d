"""JSON files of every stage: one writer, one bounded reader, and plain-JSON views of numpy values.

One policy for every JSON file the package writes (:func:`write_json`): the value goes through
:func:`json_safe` (numpy scalars and arrays become plain types, non-finite floats ``null``, anything else JSON
cannot hold its ``str``), is written with :data:`INDENT` and never as ``NaN`` / ``Infinity``, atomically (a
temporary file, fsync, rename: a failed write leaves the previous file). Every JSON file read
(:func:`read_json`) is size-checked first and fails with :class:`JsonFileError` naming the file and the
problem, never with a traceback; a caller that reads the text itself parses it with :func:`parse_json`.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes

INDENT = 1
"""Indentation of every JSON file written."""
MAX_JSON_BYTES = 64 * 2**20
"""Default size limit of a JSON file read (64 MiB)."""


class JsonFileError(UserError, ValueError):
    """A JSON file that is missing, unreadable, too large or not valid JSON (the message names the file)."""


def json_safe(value):
    """``value`` with numpy scalars/arrays turned into plain JSON types: dict keys become strings, tuples
    lists, non-finite floats ``None``; anything else that JSON cannot hold is stringified."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


def write_json(path: str | os.PathLike, value: Any) -> Path:
    """Write :func:`json_safe` of ``value`` to ``path`` atomically (:data:`INDENT`, never ``NaN``); returns the
    path."""
    path = Path(path)
    data = json.dumps(json_safe(value), indent=INDENT, allow_nan=False).encode("utf-8")
    atomic_write_bytes(path, lambda f: f.write(data))
    return path


def read_json(path: str | os.PathLike, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The content of the JSON file ``path`` (``what`` names it in errors), refused above ``max_bytes``.

    Raises:
        JsonFileError: missing or unreadable file, larger than ``max_bytes``, not UTF-8, or not valid JSON;
            the message names the file (and the line of a syntax error).
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            data = f.read(max_bytes + 1) if size <= max_bytes else b""
    except FileNotFoundError:
        raise JsonFileError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise JsonFileError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    if size > max_bytes or len(data) > max_bytes:
        raise JsonFileError(f"{path}: {what} of {max(size, len(data))} bytes, more than the {max_bytes} read")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise JsonFileError(f"{path}: {what} is not UTF-8 text") from None
    return parse_json(text, path, what)


def parse_json(text: str, path: str | os.PathLike, what: str = "JSON file") -> Any:
    """The JSON value of ``text``, the content of ``path`` (for a caller that reads the file itself).

    Raises:
        JsonFileError: not valid JSON (naming the file and the line) or nested too deeply.
    """
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise JsonFileError(f"{path}:{exc.lineno}: {what} is not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise JsonFileError(f"{path}: {what} is nested too deeply") from None
