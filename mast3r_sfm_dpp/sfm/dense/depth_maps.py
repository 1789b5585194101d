"""Per-image depth and confidence maps of a component (``components/NNN/depth/NAME.npz`` and ``NAME.png``).

Each ``.npz`` (numpy, compressed) holds, at network resolution (``H x W``):

* ``depth`` (H, W) float32: z in the camera frame (OpenCV), NaN where the alignment gave none;
* ``confidence`` (H, W) float32: the aligned confidence, before the clean-up;
* ``kept`` (H, W) bool: the pixels whose points are in ``points.ply`` (valid depth, confidence after the
  clean-up > the threshold);
* ``K`` (3, 3) and ``cam2world`` (4, 4) float64, ``name`` (str), ``conf_threshold`` (float).

``K`` is the network-resolution intrinsics of ``cameras.json`` (pixel-centre convention), so
``cam2world @ [depth * K^-1 (u, v, 1), 1]`` gives back the points. The ``.png`` preview shows the
depth (turbo colours, near = red) beside the confidence (viridis), dimmed where the pixel is not kept.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backbone.preprocess import MAX_SIZE
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.npz import HEADER_SLACK, NpzError, read_npz
from mast3r_sfm_dpp.core.types import RegisteredImage
from mast3r_sfm_dpp.sfm.layout import ComponentLayout

DIMMED = 0.3
"""Brightness of the preview where the pixel is not kept."""
MAX_MEMBER_BYTES = 4 * MAX_SIZE * MAX_SIZE + HEADER_SLACK
"""Largest member of a depth map file read back (a float32 map at the largest network size)."""
_SHAPES = {"K": (3, 3), "cam2world": (4, 4), "name": (), "conf_threshold": ()}


@dataclass
class DepthMap:
    """One image's depth map as written (see the module docstring)."""

    name: str
    depth: np.ndarray
    confidence: np.ndarray | None
    kept: np.ndarray
    K: np.ndarray
    cam2world: np.ndarray
    conf_threshold: float

    def to_image(self) -> RegisteredImage:
        """The registered image it describes (depth, confidence, K, pose; no colours)."""
        H, W = self.depth.shape
        return RegisteredImage(self.name, self.cam2world, self.K, (W, H), depth=self.depth,
                               depth_conf=self.confidence)


def kept_mask(image: RegisteredImage, conf_threshold: float) -> np.ndarray:
    """(H, W) pixels whose dense point is exported: finite depth > 0 and confidence > threshold."""
    depth = np.asarray(image.depth)
    kept = np.isfinite(depth) & (depth > 0)
    if image.depth_conf is not None:
        kept &= np.asarray(image.depth_conf) > conf_threshold
    return kept


def depth_map_bytes(image: RegisteredImage, kept: np.ndarray, conf_threshold: float) -> bytes:
    """The ``.npz`` file of ``image`` (``kept`` as in the module docstring)."""
    buf = io.BytesIO()
    conf = (np.full(image.depth.shape, np.nan, np.float32) if image.depth_conf is None
            else np.asarray(image.depth_conf, np.float32))
    np.savez_compressed(buf, depth=np.asarray(image.depth, np.float32), confidence=conf,
                        kept=np.asarray(kept, bool), K=np.asarray(image.K, np.float64),
                        cam2world=np.asarray(image.cam2world, np.float64), name=np.array(image.name),
                        conf_threshold=np.array(float(conf_threshold)))
    return buf.getvalue()


def read_depth_map(path: Path) -> DepthMap:
    """Read a depth map ``.npz`` written by :func:`write_depth_maps` (confidence ``None`` if it had none).

    Read with bounded memory (no member over :data:`MAX_MEMBER_BYTES`, no pickles) and checked in shape;
    :class:`UserError` naming the file otherwise.
    """
    path = Path(path)
    try:
        data = read_npz(path, lambda name: MAX_MEMBER_BYTES)
        missing = sorted({"depth", "confidence", "kept", *_SHAPES} - set(data))
        if missing:
            raise ValueError(f"missing {', '.join(missing)}")
        depth, conf, kept = data["depth"], data["confidence"], data["kept"]
        if depth.ndim != 2 or depth.dtype.kind != "f" or conf.shape != depth.shape or conf.dtype.kind != "f" \
                or kept.shape != depth.shape or kept.dtype != bool:
            raise ValueError("depth, confidence and kept must be maps of one shape (float, float, bool)")
        for name, shape in _SHAPES.items():
            if data[name].shape != shape:
                raise ValueError(f"{name} has shape {data[name].shape}, expected {shape}")
        if data["name"].dtype.kind != "U":
            raise ValueError("name is not a string")
        return DepthMap(str(data["name"]), depth, None if np.isnan(conf).all() else conf, kept,
                        data["K"].astype(np.float64), data["cam2world"].astype(np.float64),
                        float(data["conf_threshold"]))
    except (NpzError, OSError, ValueError, TypeError) as exc:
        raise UserError(f"{path}: not a depth map file ({exc})") from None


def _normalise(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``values`` mapped to [0, 1] over the 2-98th percentiles of the masked finite ones."""
    sel = values[mask & np.isfinite(values)]
    if not len(sel):
        return np.zeros(values.shape)
    lo, hi = np.percentile(sel, [2, 98])
    return np.clip((np.nan_to_num(values, nan=lo) - lo) / max(hi - lo, 1e-12), 0, 1)


def preview_png(image: RegisteredImage, kept: np.ndarray) -> bytes:
    """PNG of depth (turbo, near = red: inverse depth) | confidence (viridis), dimmed where not kept."""
    from matplotlib import colormaps
    from PIL import Image

    depth = np.asarray(image.depth, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.where(valid, 1.0 / depth, np.nan)
    panels = [colormaps["turbo"](_normalise(inverse, valid))[..., :3]]
    if image.depth_conf is not None:
        panels.append(colormaps["viridis"](_normalise(np.asarray(image.depth_conf, np.float64), valid))[..., :3])
    shade = np.where(kept, 1.0, np.where(valid, DIMMED, 0.0))[..., None]
    rgb = np.concatenate([p * shade for p in panels], axis=1)
    buf = io.BytesIO()
    Image.fromarray((rgb * 255).round().astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def write_depth_maps(folder: ComponentLayout, images: list[RegisteredImage], kept: list[np.ndarray | None],
                     conf_threshold: float) -> list[Path]:
    """Write ``depth/NAME.npz`` and ``depth/NAME.png`` for every image with depth (atomically); files of
    images no longer in the component are removed. Returns the ``.npz`` paths."""
    folder.depth_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for image, mask in zip(images, kept):
        if image.depth is None or mask is None:
            continue
        npz, png = folder.depth_npz(image.name), folder.depth_png(image.name)
        data = depth_map_bytes(image, mask, conf_threshold)
        atomic_write_bytes(npz, lambda f, data=data: f.write(data))
        picture = preview_png(image, mask)
        atomic_write_bytes(png, lambda f, picture=picture: f.write(picture))
        written += [npz, png]
    for path in folder.depth_dir.iterdir():
        if path.is_file() and path not in written:
            path.unlink()
    return written[::2]
