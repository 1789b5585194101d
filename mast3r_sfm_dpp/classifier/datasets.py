"""Labelled image-pair sets for training and evaluating the Doppelgangers++ heads.

The safe ``.npy`` object-array reader, the CSV reader and the torch dataset share one row validation and one
image-resolution rule, which is what keeps the two formats equivalent.

Label convention: **1 = true match** (same surface), **0 = doppelganger** (different surfaces
that look alike), matching the classifier's output index 1 = true match.

Accepted pair files (one row per pair, rows *start with* ``image1, image2, label``; further
columns such as the published number of matches are ignored):

* ``.npy`` -- the Doppelgangers ``pairs_metadata`` files (``train_pairs_flip.npy``,
  ``train_pairs_noflip.npy``, ``train_pairs_megadepth.npy``, ``test_pairs.npy``) and the VisymScenes
  train/test files (same row layout as far as documented; the released files could not be fetched
  here, so this reader is tested on files written in that layout). The published files are NumPy *object*
  arrays, which NumPy can only read with ``allow_pickle=True`` -- a full, code-executing unpickler. We do
  not do that: the pickle stream is read with the package's allow-list unpickler
  (:mod:`mast3r_sfm_dpp.core.unpickle`), which only resolves the globals NumPy itself needs to rebuild an array
  (``_reconstruct``, ``ndarray``, ``dtype``, ``scalar``); anything else is refused before
  it is called, with an error naming the file and the global. Cells must then be plain ``str`` (image
  names), ``int``/``float`` (label, extra numbers); any other value is rejected. Plain string
  arrays (no pickle) are read as well.
* ``.csv`` -- ``image1,image2,label`` with an optional header row of exactly those names; blank lines
  and lines starting with ``#`` are skipped.

Image names are relative to an image root (default: the pair file's folder) unless absolute.

:class:`PairDataset` yields preprocessed pairs (through :mod:`backbone.preprocess`), optionally with
the training augmentations of :class:`~mast3r_sfm_dpp.classifier.augment.AugmentConfig` (random crop to one
of the 512-wide training aspect ratios, colour jitter).
"""
from __future__ import annotations

import csv
import logging
import math
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from backbone.preprocess import PreprocessConfig, normalize, open_rgb, sfm_target_shapes
from mast3r_sfm_dpp.classifier.augment import AugmentConfig, color_jitter, random_resized_crop
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.npz import read_npy_header, read_plain_npy
from mast3r_sfm_dpp.core.unpickle import RefusedGlobal, load_allowed

log = logging.getLogger(__name__)

PAIR_FILE_SUFFIXES = (".npy", ".csv")
MAX_LISTED = 5
"""How many offending entries an error message lists before counting the rest."""


@dataclass(frozen=True)
class LabelledPair:
    """One labelled pair of images."""

    image1: Path
    """Absolute path of the first image."""
    image2: Path
    """Absolute path of the second image."""
    label: int
    """1 = true match, 0 = doppelganger."""
    subset: str = ""
    """Name of the pair set it came from (per-subset metrics)."""


@dataclass(frozen=True)
class PairSet:
    """The pairs of one pair file, with resolved image paths."""

    name: str
    """Subset name (the pair file's stem unless given)."""
    source: Path
    """The pair file."""
    image_root: Path
    """Folder the image names are relative to."""
    pairs: tuple[LabelledPair, ...]

    def __len__(self) -> int:
        return len(self.pairs)


def _listing(items: list[str]) -> str:
    shown = ", ".join(items[:MAX_LISTED])
    return shown + (f" and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


# ---------------------------------------------------------------------- .npy (no code execution)
def _load_npy(path: Path) -> np.ndarray:
    try:
        with open(path, "rb") as f:
            shape, _, dtype = read_npy_header(f)
            if not dtype.hasobject:
                f.seek(0)
                return read_plain_npy(f, path.name)
            array = load_allowed(f)
    except RefusedGlobal as exc:
        raise UserError(f"{path}: refused to load the pickled global {exc.module}.{exc.name} (a pair file may only "
                        "hold NumPy arrays of strings and numbers); nothing from the file was executed") from None
    except (ValueError, EOFError, pickle.UnpicklingError, OSError) as exc:
        raise UserError(f"{path}: not a readable .npy pair file ({type(exc).__name__}: {exc})") from None
    if not isinstance(array, np.ndarray) or array.shape != shape:
        raise UserError(f"{path}: the pickled content is not the array announced by the header {shape}")
    return array


def _plain(value, path: Path, row: int):
    """A cell as a plain Python str/int/float, or a UserError."""
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, (np.str_, np.integer, np.floating)):
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise UserError(f"{path}: row {row} holds a {type(value).__name__} ({value!r:.60}); pair files may only "
                        "hold image names (str) and numbers")
    return value


def _rows_of(array: np.ndarray, path: Path) -> list[list]:
    if array.ndim == 2:
        rows = [list(r) for r in array]
    elif array.ndim == 1 and array.dtype == object:
        rows = []
        for i, r in enumerate(array):
            if not isinstance(r, (list, tuple, np.ndarray)):
                raise UserError(f"{path}: row {i} is a {type(r).__name__}, expected a sequence "
                                "(image1, image2, label, ...)")
            rows.append(list(r))
    else:
        raise UserError(f"{path}: expected a 2-D array or a 1-D array of rows, got shape {array.shape} "
                        f"dtype {array.dtype}")
    return [[_plain(v, path, i) for v in r] for i, r in enumerate(rows)]


def read_pairs_npy(path: str | Path) -> list[tuple[str, str, int]]:
    """``(image1, image2, label)`` rows of a Doppelgangers / VisymScenes ``.npy`` pair file."""
    path = Path(path)
    return _check_rows(_rows_of(_load_npy(path), path), path, first_row=0)


# ---------------------------------------------------------------------- .csv
def read_pairs_csv(path: str | Path) -> list[tuple[str, str, int]]:
    """``(image1, image2, label)`` rows of a CSV pair file (optional header ``image1,image2,label``)."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            lines = [(n, row) for n, row in enumerate(csv.reader(f), start=1)
                     if row and not row[0].lstrip().startswith("#") and any(c.strip() for c in row)]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise UserError(f"{path}: not a readable CSV pair file ({exc})") from None
    if lines and [c.strip().lower() for c in lines[0][1][:3]] == ["image1", "image2", "label"]:
        lines = lines[1:]
    rows = [[c.strip() for c in row] for _, row in lines]
    return _check_rows(rows, path, line_numbers=[n for n, _ in lines])


def _label_value(value) -> int | None:
    """0 or 1 from an int, a float or a string holding one; ``None`` for anything else."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value in (0, 1):
        return int(value)
    return None


def _check_rows(rows: list[list], path: Path, first_row: int = 0,
                line_numbers: list[int] | None = None) -> list[tuple[str, str, int]]:
    where = (lambda i: f"line {line_numbers[i]}") if line_numbers else (lambda i: f"row {i + first_row}")
    out, bad_labels = [], []
    for i, row in enumerate(rows):
        if len(row) < 3:
            raise UserError(f"{path}: {where(i)} has {len(row)} columns, expected at least image1, image2, label")
        a, b, label = row[:3]
        if not isinstance(a, str) or not isinstance(b, str) or not a or not b:
            raise UserError(f"{path}: {where(i)} does not start with two image names: {row[:3]!r}")
        value = _label_value(label)
        if value is None:
            bad_labels.append(f"{where(i)}: {label!r}")
            continue
        out.append((a, b, value))
    if bad_labels:
        raise UserError(f"{path}: labels must be 1 (true match) or 0 (doppelganger); {len(bad_labels)} rows have "
                        f"other values: {_listing(bad_labels)}")
    if not out:
        raise UserError(f"{path}: no pairs in the file")
    return out


def read_pairs(path: str | Path) -> list[tuple[str, str, int]]:
    """Rows of any supported pair file, chosen by suffix (:data:`PAIR_FILE_SUFFIXES`)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: pair file not found")
    if path.suffix.lower() == ".npy":
        return read_pairs_npy(path)
    if path.suffix.lower() == ".csv":
        return read_pairs_csv(path)
    raise UserError(f"{path}: unknown pair file type {path.suffix!r}; expected one of {PAIR_FILE_SUFFIXES}")


def load_pair_set(pairs_file: str | Path, image_root: str | Path | None = None, name: str | None = None,
                  check_images: bool = True) -> PairSet:
    """Read a pair file and resolve its image names against ``image_root``.

    ``image_root`` defaults to the pair file's folder. With ``check_images`` every image must exist
    (the error lists the first few missing ones and counts the rest).
    """
    pairs_file = Path(pairs_file)
    root = Path(image_root) if image_root is not None else pairs_file.parent
    rows = read_pairs(pairs_file)
    name = name or pairs_file.stem
    pairs = tuple(LabelledPair((root / a).absolute(), (root / b).absolute(), label, name) for a, b, label in rows)
    if check_images:
        if not root.is_dir():
            raise UserError(f"{pairs_file}: image folder {root} not found")
        images = {p for pair in pairs for p in (pair.image1, pair.image2)}
        missing = sorted(str(p.relative_to(root.absolute()) if p.is_relative_to(root.absolute()) else p)
                         for p in images if not p.is_file())
        if missing:
            raise UserError(f"{pairs_file}: {len(missing)} of {len(images)} images not found under {root}: "
                            f"{_listing(missing)}")
    log.info("%s: %d pairs (%d true matches, %d doppelgangers)", name, len(pairs),
             sum(p.label for p in pairs), sum(1 - p.label for p in pairs))
    return PairSet(name=name, source=pairs_file, image_root=root, pairs=pairs)


def load_pair_sets(pairs_files: list[str | Path], image_roots: list[str | Path] | None = None,
                   check_images: bool = True) -> list[PairSet]:
    """Several pair sets; ``image_roots`` is empty (each file's folder), one for all, or one per file.

    Subset names are the file stems, made unique with a numeric suffix when two files share a stem.
    """
    roots = list(image_roots or [])
    if len(roots) not in (0, 1, len(pairs_files)):
        raise UserError(f"got {len(roots)} image folders for {len(pairs_files)} pair files; give none, one for "
                        "all, or one per pair file")
    sets, seen = [], {}
    for k, path in enumerate(pairs_files):
        root = roots[k] if len(roots) == len(pairs_files) else (roots[0] if roots else None)
        stem = Path(path).stem
        seen[stem] = seen.get(stem, 0) + 1
        name = stem if seen[stem] == 1 else f"{stem}_{seen[stem]}"
        sets.append(load_pair_set(path, root, name=name, check_images=check_images))
    return sets


# ---------------------------------------------------------------------- torch dataset
@dataclass
class PairSample:
    """One preprocessed pair."""

    index: int
    """Index of the pair in the dataset."""
    img1: torch.Tensor
    """(1, 3, H1, W1) float32 in [-1, 1]."""
    img2: torch.Tensor
    """(1, 3, H2, W2) float32 in [-1, 1]."""
    label: int
    """1 = true match, 0 = doppelganger."""


class PairDataset(torch.utils.data.Dataset):
    """Labelled pairs as preprocessed image tensors, optionally augmented.

    Args:
        pairs: the pairs (e.g. ``PairSet.pairs`` of one or more sets).
        preprocess: front-end and size (default: the ``'loader'`` front-end at 512).
        augment: training augmentations (default: none).
        seed: seed of the augmentation draws; call :meth:`set_epoch` to draw anew each epoch.
    """

    def __init__(self, pairs: list[LabelledPair] | tuple[LabelledPair, ...],
                 preprocess: PreprocessConfig | None = None, augment: AugmentConfig | None = None, seed: int = 0):
        self.pairs = list(pairs)
        self.preprocess = preprocess or PreprocessConfig()
        self.augment = augment or AugmentConfig()
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch``."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> PairSample:
        pair = self.pairs[index]
        if not self.augment.enabled:
            return PairSample(index, self.preprocess.load(pair.image1).img, self.preprocess.load(pair.image2).img,
                              pair.label)
        rng = np.random.default_rng([self.seed, self.epoch, index])
        target = None
        if self.augment.random_crop:
            targets = [shape for _, shape in sfm_target_shapes(self.preprocess.size) if min(shape) > 0]
            target = targets[int(rng.integers(len(targets)))]
        imgs = [self._augmented(path, target, rng) for path in (pair.image1, pair.image2)]
        return PairSample(index, imgs[0], imgs[1], pair.label)

    def _augmented(self, path: Path, target: tuple[int, int] | None, rng: np.random.Generator) -> torch.Tensor:
        if target is None:
            img = self.preprocess.load(path).img
        else:
            rgb = np.asarray(open_rgb(path, self.preprocess.use_exif))
            img = random_resized_crop(normalize(rgb), target, self.augment.crop_scale, rng)
        if self.augment.color_jitter:
            a = self.augment
            img = color_jitter(img, *(1 + rng.uniform(-v, v) for v in (a.brightness, a.contrast, a.saturation)),
                               rng.uniform(-a.hue, a.hue))
        return img
