"""Outputs of an optimised component: dense depth maps and sparse points (docs/method.md §4.8)."""
from __future__ import annotations

import numpy as np
import torch

from mast3r_sfm_dpp.core.geometry import pixel_grid
from mast3r_sfm_dpp.core.types import GREY, SparsePoints
from mast3r_sfm_dpp.sfm.align.canonical import CanonicalView, cell_index
from mast3r_sfm_dpp.sfm.align.matches import MatchSet
from mast3r_sfm_dpp.sfm.align.model import Cameras, lift, pixel_depth


@torch.no_grad()
def dense_depths(cams: Cameras, views: list[CanonicalView], starts: np.ndarray, subsample: int) -> list[np.ndarray]:
    """Per image the (H, W) depth of every pixel: its anchor's depth times its (focal-compensated)
    canonical relative depth."""
    out = []
    for i, view in enumerate(views):
        H, W = view.conf.shape
        anchor = starts[i] + cell_index(pixel_grid(H, W).reshape(-1, 2), W, H, subsample)
        dev, dt = cams.anchor_depth.device, cams.anchor_depth.dtype
        img = torch.full((H * W,), i, dtype=torch.long, device=dev)
        depth = pixel_depth(cams, img, torch.as_tensor(anchor, device=dev),
                            torch.as_tensor(view.rel_depth.reshape(-1), dtype=dt, device=dev))
        out.append(depth.reshape(H, W).cpu().numpy().astype(np.float64))
    return out


@torch.no_grad()
def sparse_points(cams: Cameras, m: MatchSet, sizes: np.ndarray, colors: list[np.ndarray | None],
                  unit: float) -> SparsePoints:
    """One point per matched (image, pixel), lifted from that image's depth and multiplied by ``unit``.

    Observations: the pixel itself first, then every pixel matched to it (sorted by image, x, y).
    ``sizes`` (n, 2) are the image (W, H), ``colors`` per image an (H, W, 3) uint8 image or ``None``.
    """
    img = torch.cat([m.img_a, m.img_b])
    uv = torch.cat([m.uv_a, m.uv_b])
    anchor, offset = torch.cat([m.anchor_a, m.anchor_b]), torch.cat([m.offset_a, m.offset_b])
    img_np, uv_np = img.cpu().numpy(), uv.cpu().numpy().astype(np.int64)
    widths = sizes[:, 0].astype(np.int64)
    key = img_np * int((sizes[:, 0] * sizes[:, 1]).max()) + uv_np[:, 1] * widths[img_np] + uv_np[:, 0]
    uniq, first, node = np.unique(key, return_index=True, return_inverse=True)
    xyz = lift(cams, img[first], anchor[first], offset[first], uv[first]).cpu().numpy() * unit
    rgb = np.full((len(uniq), 3), GREY, np.uint8)
    for i, col in enumerate(colors):
        sel = np.flatnonzero(img_np[first] == i)
        if col is not None and len(sel):
            rgb[sel] = col[uv_np[first[sel], 1], uv_np[first[sel], 0]]
    half = len(m)
    src = np.concatenate([node[:half], node[half:]])
    dst = np.concatenate([node[half:], node[:half]])
    links = np.unique(np.stack([src, dst], 1), axis=0)
    bounds = np.searchsorted(links[:, 0], np.arange(len(uniq) + 1))
    own = [(int(i), float(x), float(y)) for i, (x, y) in zip(img_np[first], uv_np[first])]
    observations = [[own[p]] + [own[q] for q in links[bounds[p]:bounds[p + 1], 1]] for p in range(len(uniq))]
    return SparsePoints(xyz=xyz.astype(np.float32), rgb=rgb, observations=observations)
