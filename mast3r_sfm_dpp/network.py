"""Loading the network for the pipeline: weights by name or path, and a content id for cache keys."""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from backbone.checkpoint import load_model
from backbone.model import MASt3R
from backbone.weights import default_cache_dir, resolve_weights
from mast3r_sfm_dpp.core.files import atomic_write_bytes, file_sha256

log = logging.getLogger(__name__)

DEFAULT_WEIGHTS = "dgpp"
"""The Doppelgangers++ checkpoint trained on Doppelgangers + VisymScenes (checkpoint-dg+visym.pth)."""


def weights_id(path: str | os.PathLike) -> str:
    """SHA-256 of a weights file, remembered per (path, size, mtime) in the cache folder.

    Hashing a 2.9 GB checkpoint takes seconds; the id keys every pair artefact, so changing the
    weights can never reuse stale predictions.
    """
    path = Path(path).resolve()
    st = path.stat()
    memo = default_cache_dir() / "weights_ids.json"
    key = f"{path}|{st.st_size}|{st.st_mtime_ns}"
    try:
        known = json.loads(memo.read_text())
    except (OSError, ValueError):
        known = {}
    if key not in known:
        known[key] = file_sha256(path)
        try:
            atomic_write_bytes(memo, lambda f: f.write(json.dumps(known, indent=1).encode()))
        except OSError as exc:  # a read-only cache only costs the hash next time
            log.debug("could not remember the weights id: %s", exc)
    return known[key]


def load_network(weights: str | os.PathLike = DEFAULT_WEIGHTS, require_dg_heads: bool = True,
                 device: str = "cpu") -> tuple[MASt3R, str]:
    """The model (eval mode) and its weights id, from a known weights name or a file path.

    Known names are downloaded into the cache on first use.
    """
    path = resolve_weights(weights)
    model = load_model(path, device=device, require_dg_heads=require_dg_heads)
    return model, weights_id(path)
