"""The resume cache of ``score``: every scored pair's classifier logits on disk as soon as it is done.

A folder of append-only JSON-lines files (``scores-r<rank>.jsonl``, one per process, so ``torchrun`` ranks
never write the same file). One line per unordered pair::

    {"k": key, "l": [8 logits], "c": check}

``key`` is content-based: the two images' SHA-256 (order-free), the weights id, the preprocessing id and
the autocast precision (:meth:`ScoreCache.producer_id`); lines of other producers are simply not found.
``l`` holds the ``(2 orders, 2 heads, 2 classes)`` logits, orders as the two hashes sort, written with
``repr`` so float32 values come back bit for bit. ``check`` is a hash of key and values: a line that does
not parse, does not check or holds non-finite values (a torn write, an edit) is ignored with a warning
and its pair is scored again. The vote and tau are applied afterwards, so a rerun with another vote rule
or tau reuses every line. Lines are flushed one by one: a killed run loses at most the batch in flight.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import file_sha256

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
SUFFIX = ".cache"
"""The cache of ``scores.csv`` is the folder ``scores.csv.cache`` beside it."""


def _check(key: str, values: Sequence[float]) -> str:
    return hashlib.sha256(f"{key}|{','.join(map(repr, values))}".encode()).hexdigest()[:16]


class ScoreCache:
    """Cached logits of scored pairs, keyed by image content and producer (see the module docstring)."""

    def __init__(self, folder: str | os.PathLike, producer: str, rank: int = 0):
        self.folder = Path(folder)
        self.producer = producer
        self.rank = rank
        self._entries: dict[str, np.ndarray] | None = None
        self._hashes: dict[int, str] = {}
        self._file = None

    @staticmethod
    def producer_id(weights_id: str, preprocess: PreprocessConfig, autocast: str | None) -> str:
        """Everything the logits depend on besides the two images."""
        text = f"v{FORMAT_VERSION}|{weights_id}|{preprocess.id()}|{autocast or 'float32'}"
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @classmethod
    def beside(cls, csv_path: str | os.PathLike, producer: str, rank: int = 0) -> ScoreCache:
        """The cache folder of a scores CSV (``<csv>.cache``)."""
        csv_path = Path(csv_path)
        return cls(csv_path.with_name(csv_path.name + SUFFIX), producer, rank)

    def key(self, hash_a: str, hash_b: str) -> str:
        lo, hi = sorted((hash_a, hash_b))
        return hashlib.sha256(f"{lo}|{hi}|{self.producer}".encode()).hexdigest()[:40]

    # ------------------------------------------------------------------ reading
    def _read(self) -> dict[str, np.ndarray]:
        entries: dict[str, np.ndarray] = {}
        bad = 0
        for path in sorted(self.folder.glob("scores-r*.jsonl")) if self.folder.is_dir() else []:
            try:
                lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
            except OSError as exc:
                log.warning("%s: unreadable, its pairs are scored again (%s)", path, exc.strerror or exc)
                continue
            for line in lines:
                entry = _parse(line)
                if entry is None:
                    bad += bool(line.strip())
                else:
                    entries[entry[0]] = entry[1]
        if bad:
            log.warning("%s: %d damaged line(s) ignored; their pairs are scored again", self.folder, bad)
        return entries

    def load(self, images: Sequence, pairs: Sequence[tuple[int, int]]) -> dict[tuple[int, int], np.ndarray]:
        """Cached ``(2, 2, 2)`` logits of ``pairs`` (index pairs into ``images``, oriented as given).

        ``images`` must be file paths (their content is hashed).
        """
        needed = sorted({i for p in pairs for i in p})
        for i in needed:
            if i not in self._hashes:
                if not isinstance(images[i], (str, os.PathLike)):
                    raise UserError("the score cache needs image files (paths), not prepared images")
                self._hashes[i] = file_sha256(images[i])
        if self._entries is None:
            self._entries = self._read()
        out = {}
        for i, j in pairs:
            hi, hj = self._hashes[i], self._hashes[j]
            logits = self._entries.get(self.key(hi, hj))
            if logits is not None:
                out[(i, j)] = logits if hi <= hj else logits[::-1].copy()
        return out

    # ------------------------------------------------------------------ writing
    def save(self, i: int, j: int, logits: np.ndarray) -> None:
        """Append the ``(2, 2, 2)`` logits of pair ``(i, j)`` (indices of the last :meth:`load`)."""
        hi, hj = self._hashes[i], self._hashes[j]
        logits = np.asarray(logits, np.float32).reshape(2, 2, 2)
        stored = logits if hi <= hj else logits[::-1]
        key = self.key(hi, hj)
        values = [float(v) for v in stored.reshape(-1)]
        line = json.dumps({"k": key, "l": values, "c": _check(key, values)}) + "\n"
        if self._file is None:
            self._file = self._open()
        self._file.write(line)
        self._file.flush()
        if self._entries is not None:
            self._entries[key] = stored.copy()

    def _open(self):
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"scores-r{self.rank}.jsonl"
        f = open(path, "a+", encoding="utf-8")
        if f.tell() > 0:  # a torn last line must not swallow the next one
            f.seek(f.tell() - 1)
            if f.read(1) != "\n":
                f.write("\n")
        return f

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._file = None


def _parse(line: str) -> tuple[str, np.ndarray] | None:
    """``(key, logits)`` of a valid cache line, else ``None``."""
    try:
        record = json.loads(line)
        key, values, check = record["k"], record["l"], record["c"]
        ok = (isinstance(key, str) and isinstance(values, list) and len(values) == 8
              and all(isinstance(v, float) and math.isfinite(v) for v in values) and check == _check(key, values))
    except (ValueError, TypeError, KeyError):
        return None
    return (key, np.asarray(values, np.float32).reshape(2, 2, 2)) if ok else None
