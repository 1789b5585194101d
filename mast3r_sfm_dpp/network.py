"""Loading the network for the pipeline: weights by name or path, and a content id for cache keys."""
from __future__ import annotations

import hashlib
import logging
import os
import re
import zipfile
from pathlib import Path

from backbone.checkpoint import load_model
from backbone.model import MASt3R
from backbone.weights import default_cache_dir, resolve_weights
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.core.jsonsafe import JsonFileError, read_json, write_json

log = logging.getLogger(__name__)

DEFAULT_WEIGHTS = "dgpp"
"""The Doppelgangers++ checkpoint trained on Doppelgangers + VisymScenes (checkpoint-dg+visym.pth)."""


def weights_id(path: str | os.PathLike) -> str:
    """SHA-256 of a weights file's content, remembered per content fingerprint in the cache folder.

    Hashing a 2.9 GB checkpoint takes seconds; the id keys every pair artefact, so changing the weights
    can never reuse stale predictions. The memo is keyed by :func:`content_fingerprint` (never by path or
    timestamp): a retrained checkpoint copied over the old one with its timestamp kept gets a new id.
    """
    path = Path(path).resolve()
    fingerprint = content_fingerprint(path)
    if fingerprint is None:
        return file_sha256(path)
    memo = default_cache_dir() / "weights_ids.json"
    try:
        known = read_json(memo, "weights-id memo")
    except JsonFileError:  # missing or damaged: the hash is recomputed and the memo rewritten
        known = {}
    known = known if isinstance(known, dict) else {}
    if not re.fullmatch(r"[0-9a-f]{64}", str(known.get(fingerprint, ""))):  # absent or not a SHA-256
        known[fingerprint] = file_sha256(path)
        try:
            write_json(memo, known)
        except OSError as exc:  # a read-only cache only costs the hash next time
            log.debug("could not remember the weights id: %s", exc)
    return known[fingerprint]


def content_fingerprint(path: Path) -> str | None:
    """A cheap digest of a zip checkpoint's content: every member's name, size and CRC-32 (from the zip
    directory, which ``torch.save`` writes from the data), plus the file size. ``None`` for other files
    (the legacy pickle format), which are then hashed in full every time."""
    try:
        with zipfile.ZipFile(path) as zf:
            members = sorted((i.filename, i.file_size, i.CRC) for i in zf.infolist())
    except (zipfile.BadZipFile, OSError):
        return None
    digest = hashlib.sha256(repr((path.stat().st_size, members)).encode()).hexdigest()
    return f"zip-crc:{digest}"


def load_network(weights: str | os.PathLike = DEFAULT_WEIGHTS, require_dg_heads: bool = True,
                 device: str = "cpu", progress: bool = True) -> tuple[MASt3R, str]:
    """The model (eval mode) and its weights id, from a known weights name or a file path.

    Known names are downloaded into the cache on first use (``progress``: the download's progress bar).
    """
    path = resolve_weights(weights, progress=progress)
    model = load_model(path, device=device, require_dg_heads=require_dg_heads)
    return model, weights_id(path)
