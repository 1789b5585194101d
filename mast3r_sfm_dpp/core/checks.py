"""Checks of option values shared by the config dataclasses (called from their ``__post_init__``).

Each raises :class:`~mast3r_sfm_dpp.core.errors.UserError` with the option's meaning and the value,
so the command line, the library and saved configs are refused with the same message.
"""
from __future__ import annotations

import math
from typing import Any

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
