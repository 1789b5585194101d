"""Plain-JSON views of values that hold numpy scalars and arrays (reports, caches)."""
from __future__ import annotations

import math

import numpy as np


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
