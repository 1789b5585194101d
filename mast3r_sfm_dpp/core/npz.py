"""Reading untrusted ``.npz`` files with bounded memory: sizes are checked before any array is allocated.

``np.load`` allocates an array from the shape in each member's header and believes the zip directory's
sizes; a small, well-formed file can therefore ask for gigabytes. :func:`read_npz` instead checks every
member's declared size against a caller-given limit, reads each ``.npy`` header alone, checks that the
shape and dtype account exactly for the member's size (no object arrays, no pickles), and only then
reads the data.
"""
from __future__ import annotations

import json
import os
import zipfile
import zlib
from collections.abc import Callable
from typing import Any

import numpy as np

HEADER_SLACK = 4096
"""Bytes allowed for a member's ``.npy`` header beyond its data."""


class NpzError(ValueError):
    """An ``.npz`` file that is not a plain, consistent archive of arrays within the given limits."""


def read_npz(path: str | os.PathLike, max_bytes: Callable[[str], int],
             names: list[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays ``names`` (default: all) of ``path``, each refused if larger than ``max_bytes(name)``.

    Raises:
        NpzError: unreadable archive, a member over its limit, a header inconsistent with its size, or
            anything else that makes the file unusable (including ``MemoryError``): callers treat it as
            "refuse" or "recompute", never as a crash.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            infos = {_array_name(info.filename): info for info in zf.infolist()}
            out = {}
            for name in infos if names is None else [n for n in names if n in infos]:
                info = infos[name]
                limit = max_bytes(name)
                if info.file_size > limit:
                    raise NpzError(f"member {name!r} declares {info.file_size} bytes, more than the "
                                   f"{limit} its shape allows")
                with zf.open(info) as f:
                    _check_header(f, name, info.file_size)
                with zf.open(info) as f:
                    out[name] = np.lib.format.read_array(f, allow_pickle=False)
            return out
    except NpzError:
        raise
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, KeyError, MemoryError,
            NotImplementedError, RuntimeError) as exc:
        raise NpzError(f"unreadable ({type(exc).__name__}: {exc})") from None


def meta_array(meta: dict[str, Any]) -> np.ndarray:
    """The 0-d string array holding ``meta`` as JSON: the ``meta`` member of the package's npz files (written
    with plain :func:`json.dumps`, so that existing files keep their bytes; ``NaN`` stays ``NaN``)."""
    return np.array(json.dumps(meta))


def read_meta_array(value: Any) -> dict[str, Any]:
    """The dict of a :func:`meta_array` member.

    Raises:
        NpzError: not a 0-d string array, not JSON, or not a JSON object.
    """
    if not isinstance(value, np.ndarray) or value.shape != () or value.dtype.kind != "U":
        raise NpzError("no readable 'meta' record (expected a 0-d string array)")
    try:
        meta = json.loads(str(value))
    except (ValueError, RecursionError) as exc:
        raise NpzError(f"'meta' is not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise NpzError("'meta' is not a JSON object")
    return meta


def archive_size_limit(path: str | os.PathLike) -> Callable[[str], int]:
    """A ``max_bytes`` for :func:`read_npz` of an uncompressed archive (``np.savez``): no member can hold
    more than the whole file, so a genuine file always fits and a deflated one cannot inflate past it."""
    size = os.path.getsize(path)
    return lambda name: size


def _array_name(filename: str) -> str:
    return filename.removesuffix(".npy")


def read_npy_header(f) -> tuple[tuple[int, ...], bool, np.dtype]:
    """``(shape, fortran_order, dtype)`` from the ``.npy`` header at the position of ``f`` (nothing else read).

    Raises:
        ValueError: not an ``.npy`` header, or a format version other than 1.0 / 2.0.
    """
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(f)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(f)
    raise ValueError(f"unsupported .npy format version {version}")


def read_plain_npy(f, name: str) -> np.ndarray:
    """The array of an open ``.npy`` file ``f`` of a plain dtype, its header checked against the file's size first
    (the same rule as for npz members: :class:`NpzError` if they disagree, so nothing larger than the file is
    allocated)."""
    start = f.tell()
    _check_header(f, name, os.fstat(f.fileno()).st_size - start)
    f.seek(start)
    return np.load(f, allow_pickle=False)


def _check_header(f, name: str, size: int) -> None:
    """The ``.npy`` header of a member: plain dtype, and shape x itemsize equal to the data after it."""
    try:
        shape, _, dtype = read_npy_header(f)
    except ValueError as exc:
        raise NpzError(f"member {name!r}: {exc}") from None
    if dtype.hasobject:
        raise NpzError(f"member {name!r}: object arrays are not accepted")
    data = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    header = f.tell()
    if header > HEADER_SLACK or header + data != size:
        raise NpzError(f"member {name!r}: header says {shape} {dtype} ({data} bytes) but the member holds "
                       f"{size - header} bytes of data")
