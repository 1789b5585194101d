"""All matches of a component as flat index tensors (docs/method.md §3.6, each unordered pair once)."""
from __future__ import annotations

import logging
from dataclasses import dataclass, fields

import numpy as np
import torch

from mast3r_sfm_dpp.sfm.align.canonical import CanonicalView, cell_index
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

log = logging.getLogger(__name__)


@dataclass
class MatchSet:
    """``M`` matches between pixel ``uv_a`` of image ``img_a`` and ``uv_b`` of ``img_b``."""

    img_a: torch.Tensor
    """(M,) long: image index of side a."""
    img_b: torch.Tensor
    """(M,) long."""
    uv_a: torch.Tensor
    """(M, 2) pixel (x, y) in image a."""
    uv_b: torch.Tensor
    """(M, 2)."""
    anchor_a: torch.Tensor
    """(M,) long: global anchor index (see :func:`anchor_starts`) of the pixel's cell."""
    anchor_b: torch.Tensor
    """(M,) long."""
    offset_a: torch.Tensor
    """(M,) canonical depth relative to the anchor."""
    offset_b: torch.Tensor
    """(M,)."""
    own_a: torch.Tensor
    """(M,) depth of ``uv_a`` in the pair's own self point map of image a (one pass: its own scale)."""
    own_b: torch.Tensor
    """(M,)."""
    conf: torch.Tensor
    """(M,) match confidence (loss weight)."""
    pair: torch.Tensor
    """(M,) long: index of the pair the match comes from."""
    pair_images: torch.Tensor
    """(P, 2) long: images ``(a, b)`` of every pair (not indexed by match)."""

    def __len__(self) -> int:
        return len(self.conf)

    def select(self, mask: torch.Tensor) -> MatchSet:
        """The matches where ``mask`` (M,) is true."""
        return MatchSet(**{f.name: getattr(self, f.name) if f.name == "pair_images" else getattr(self, f.name)[mask]
                           for f in fields(self)})


def anchor_starts(sizes: list[tuple[int, int]], subsample: int) -> np.ndarray:
    """(n + 1,) first global anchor index of each image (images of sizes (W, H)), and the total."""
    counts = [(w // subsample) * (h // subsample) for w, h in sizes]
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


COLUMNS = ("img_a", "img_b", "uv_a", "uv_b", "anchor_a", "anchor_b", "offset_a", "offset_b", "own_a", "own_b", "conf",
           "pair")
"""The per-match columns of a :class:`MatchSet`."""
_COMPACT = {"img_a": np.int32, "img_b": np.int32, "uv_a": np.int32, "uv_b": np.int32, "anchor_a": np.int64,
            "anchor_b": np.int64, "offset_a": np.float32, "offset_b": np.float32, "own_a": np.float32,
            "own_b": np.float32, "conf": np.float32, "pair": np.int32}
"""Storage dtypes of the columns while pairs are collected (22 + 24 bytes per match)."""


def pair_columns(k: int, i: int, j: int, art: PairArtefact, views: list[CanonicalView], starts: np.ndarray,
                 subsample: int) -> dict[str, np.ndarray]:
    """The match columns (compact dtypes) of pair number ``k``, the artefact seen as ``(i, j)``."""
    g = art.geometry
    xy_a, xy_b = g["xy_i"].astype(np.int64), g["xy_j"].astype(np.int64)
    ok = _inside(xy_a, views[i].conf.shape) & _inside(xy_b, views[j].conf.shape)
    if not ok.all():
        log.warning("%s / %s: %d matches outside the images ignored", art.image_i, art.image_j, (~ok).sum())
    m = int(ok.sum())
    cols = {}
    for side, img, xy, own in (("a", i, xy_a[ok], g["pts_ii"]), ("b", j, xy_b[ok], g["pts_jj"])):
        H, W = views[img].conf.shape
        cols[f"own_{side}"] = np.asarray(own[xy[:, 1], xy[:, 0], 2], np.float32)
        cols[f"img_{side}"] = np.full(m, img)
        cols[f"uv_{side}"] = xy
        cols[f"anchor_{side}"] = starts[img] + cell_index(xy, W, H, subsample)
        cols[f"offset_{side}"] = views[img].rel_depth[xy[:, 1], xy[:, 0]]
    cols["conf"] = g["match_conf"][ok]
    cols["pair"] = np.full(m, k)
    return {key: np.asarray(v, _COMPACT[key]) for key, v in cols.items()}


def match_set(parts: list[dict[str, np.ndarray]], pair_images: np.ndarray, dtype: torch.dtype,
              device: str | torch.device) -> MatchSet:
    """A :class:`MatchSet` from the columns of :func:`pair_columns` (in pair order) and the (P, 2) images."""
    out = {"pair_images": torch.as_tensor(np.asarray(pair_images, np.int64).reshape(-1, 2), device=device)}
    for key in COLUMNS:
        arr = np.concatenate([p[key] for p in parts]) if parts else \
            np.zeros((0, 2) if key.startswith("uv") else (0,), _COMPACT[key])
        integer = key.startswith(("img", "anchor", "pair"))
        out[key] = torch.as_tensor(arr, device=device).to(torch.long if integer else dtype)
    return MatchSet(**out)


def condense(pairs: list[tuple[int, int, PairArtefact]], views: list[CanonicalView], starts: np.ndarray,
             subsample: int, dtype: torch.dtype, device: str) -> MatchSet:
    """Flatten the matches of ``pairs`` ``(i, j, artefact seen as (i, j))`` (a loop over pairs, setup only)."""
    parts = [pair_columns(k, i, j, art, views, starts, subsample) for k, (i, j, art) in enumerate(pairs)]
    return match_set(parts, np.array([(i, j) for i, j, _ in pairs], np.int64), dtype, device)


def _inside(xy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return (xy[:, 0] >= 0) & (xy[:, 0] < shape[1]) & (xy[:, 1] >= 0) & (xy[:, 1] < shape[0])
