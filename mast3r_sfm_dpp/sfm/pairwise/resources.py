"""What the pairwise stage will take on disk, estimated and printed before it starts."""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

log = logging.getLogger(__name__)

SCORE_ONLY_BYTES = 1200
"""Size of a score-only artefact (metadata and the four probabilities; measured about 1 KB)."""
MATCH_BYTES = 20
"""Bytes per stored match (two int32 pixels and a float32 confidence)."""


def geometry_pair_bytes(shape_i: tuple[int, int], shape_j: tuple[int, int], stride: int = 8,
                        precision: str = "float16", matches: int | None = None) -> int:
    """Bytes of one artefact with geometry: two full-resolution self maps (points in ``precision``,
    float32 confidences), two partner maps at ``stride`` and the matches (default: one per partner-map
    cell of the smaller image, a typical count)."""
    point = 6 if precision == "float16" else 12
    full = sum(h * w for h, w in (shape_i, shape_j)) * (point + 4)
    cells = [(h // stride) * (w // stride) for h, w in (shape_i, shape_j)]
    partner = sum(cells) * (point + 4)
    m = min(cells) if matches is None else matches
    return full + partner + m * MATCH_BYTES + SCORE_ONLY_BYTES


def log_disk_estimate(root: str | Path, pairs_to_compute: int, shape: tuple[int, int], stride: int,
                      precision: str, geometry: str) -> tuple[int, int]:
    """Log (and return) the lower and upper estimates of the bytes the stage will write into ``root``,
    with the free space there; warns when the upper estimate does not fit."""
    per_geo = geometry_pair_bytes(shape, shape, stride, precision)
    low = pairs_to_compute * (per_geo if geometry == "all" else SCORE_ONLY_BYTES)
    high = pairs_to_compute * (SCORE_ONLY_BYTES if geometry == "none" else per_geo)
    probe = Path(root)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    what = {"kept": "only pairs kept at tau get geometry", "all": "every pair gets geometry",
            "none": "scores only"}[geometry]
    log.info("pairwise stage: %d pair(s) to compute into %s: about %s to %s on disk (%.2f MB per pair with "
             "geometry at %dx%d, %s); %s free", pairs_to_compute, root, _size(low), _size(high), per_geo / 1e6,
             shape[1], shape[0], what, _size(free))
    if high > free:
        log.warning("the artefacts may need up to %s but only %s are free at %s", _size(high), _size(free), probe)
    return low, high


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"
