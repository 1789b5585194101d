"""Checks of option values shared by the config dataclasses (called from their ``__post_init__``).

Each raises :class:`~mast3r_sfm_dpp.core.errors.UserError` with the option's meaning and the value,
so the command line, the library and saved configs are refused with the same message.
"""
from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError

MAX_BATCH_SIZE = 1024
"""Largest batch size accepted (pairs or images per network call)."""


def check_tau(tau: Any) -> None:
    """``tau`` is a finite number in [0, 1] (a pair is kept iff its score >= tau)."""
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not math.isfinite(tau) or not 0 <= tau <= 1:
        raise UserError(f"tau (keep a pair iff its score >= tau) must be a finite number in [0, 1], got {tau!r}")


def check_int(name: str, meaning: str, value: Any, low: int, high: int) -> None:
    """``value`` is an integer in ``low..high``; ``name`` and ``meaning`` say which option it is."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise UserError(f"{name} ({meaning}) must be an integer in {low}..{high}, got {value!r}")


def check_finite(name: str, meaning: str, value: Any, low: float = -math.inf, high: float = math.inf) -> None:
    """``value`` is a finite number in ``[low, high]``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not low <= value <= high:
        bounds = "" if (low, high) == (-math.inf, math.inf) else f" in [{low:g}, {high:g}]"
        raise UserError(f"{name} ({meaning}) must be a finite number{bounds}, got {value!r}")


MAX_MIN_MATCHES = 10**9
"""Largest ``min_matches`` accepted (any count of matches a pair can have)."""


def check_min_matches(value: Any) -> None:
    """A minimum number of matches per kept pair (``0..MAX_MIN_MATCHES``)."""
    check_int("min_matches", "fewest matches of a kept pair", value, 0, MAX_MIN_MATCHES)


def check_timeout_s(value: Any) -> None:
    """How long a torchrun rank waits for the others: a finite number of seconds."""
    check_finite("timeout_s", "how long a torchrun rank waits for the others, seconds", value, 1e-3, 1e9)


def check_batch_size(value: Any) -> None:
    """A batch size in ``1..MAX_BATCH_SIZE``."""
    check_int("batch_size", "pairs or images per network call", value, 1, MAX_BATCH_SIZE)


def check_positive(name: str, meaning: str, value: Any, high: float = 1e12) -> None:
    """``value`` is a finite number ``> 0`` (and ``<= high``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not 0 < value <= high:
        raise UserError(f"{name} ({meaning}) must be a finite number > 0 (at most {high:g}), got {value!r}")


# --- arguments of the library entry points (library misuse: TypeError / ValueError naming the argument) ---

def check_type(name: str, value: Any, types: type | tuple[type, ...], expected: str) -> None:
    """``TypeError`` naming the argument ``name`` unless ``value`` is an instance of ``types``."""
    if not isinstance(value, types) or (isinstance(value, bool) and bool not in _as_tuple(types)):
        raise TypeError(f"{name} must be {expected}, got {type(value).__name__} {value!r:.80}")


def _as_tuple(types: type | tuple[type, ...]) -> tuple[type, ...]:
    return types if isinstance(types, tuple) else (types,)


def check_sequence(name: str, value: Any, expected: str, allow_empty: bool = True) -> Sequence:
    """``value`` as a sequence: itself if it is one (a lazy sequence is not read), else a list of the iterable;
    ``TypeError`` naming ``name`` for a string, a path, a mapping or a non-iterable, ``ValueError`` if empty
    and ``allow_empty`` is False."""
    if isinstance(value, (str, bytes, os.PathLike)) or isinstance(value, Mapping) \
            or not isinstance(value, (Sequence, Iterable)):
        raise TypeError(f"{name} must be a list of {expected}, got {type(value).__name__} {value!r:.80}")
    items = value if isinstance(value, Sequence) else list(value)
    if not items and not allow_empty:
        raise ValueError(f"{name} is empty: expected at least one of {expected}")
    return items


def check_index_pairs(name: str, pairs: Any, n: int) -> list[tuple[int, int]]:
    """``pairs`` as a list of ``(i, j)`` with ``0 <= i, j < n`` and ``i != j`` (negative indices would wrap
    around to other images); ``TypeError`` / ``ValueError`` naming ``name`` and the first bad pair."""
    out = []
    for k, pair in enumerate(check_sequence(name, pairs, "(i, j) index pairs")):
        if isinstance(pair, (str, bytes)) or not isinstance(pair, Sequence) or len(pair) != 2 \
                or not all(isinstance(i, (int, np.integer)) and not isinstance(i, (bool, np.bool_)) for i in pair):
            raise TypeError(f"{name}[{k}] must be a pair of integer indices (i, j), got {pair!r:.80}")
        i, j = int(pair[0]), int(pair[1])
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"{name}[{k}] = {pair!r} refers to an image outside 0..{n - 1} ({n} images; "
                             "negative indices are not accepted)")
        if i == j:
            raise ValueError(f"{name}[{k}] = {pair!r} pairs an image with itself")
        out.append((i, j))
    return out
