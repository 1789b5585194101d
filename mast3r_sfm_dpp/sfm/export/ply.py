"""Coloured point clouds of a component and their PLY files (binary little-endian).

Vertex properties, in this order: ``float x, y, z`` (world frame of the component's alignment),
``uchar red, green, blue`` (network-resolution image colours), then optionally ``float confidence``
and ``int image_id`` (index of the image in its component, as in ``cameras.json``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.types import GREY, AlignedComponent

log = logging.getLogger(__name__)

DEFAULT_CONF_THRESHOLD = 1.5
"""Dense points are kept iff their confidence is > this (the MASt3R demo's slider default)."""

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}


@dataclass
class PointCloud:
    """Points with colours and optional per-point confidence and image index."""

    xyz: np.ndarray
    """(N, 3) float32 world coordinates."""
    rgb: np.ndarray
    """(N, 3) uint8 colours."""
    confidence: np.ndarray | None = None
    """(N,) float32 confidence, or ``None``."""
    image_id: np.ndarray | None = None
    """(N,) int32 index of the source image in its component, or ``None``."""

    def __post_init__(self):
        self.xyz = np.asarray(self.xyz, dtype=np.float32).reshape(-1, 3)
        self.rgb = np.asarray(self.rgb, dtype=np.uint8).reshape(-1, 3)
        if len(self.rgb) != len(self.xyz):
            raise ValueError(f"{len(self.xyz)} points but {len(self.rgb)} colours")
        for name in ("confidence", "image_id"):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.float32 if name == "confidence" else np.int32).reshape(-1)
                if len(value) != len(self.xyz):
                    raise ValueError(f"{len(self.xyz)} points but {len(value)} values of {name}")
                setattr(self, name, value)

    def __len__(self) -> int:
        return len(self.xyz)

    def subset(self, index: np.ndarray) -> PointCloud:
        """The points selected by ``index`` (indices or boolean mask)."""
        def pick(a):
            return None if a is None else a[index]

        return PointCloud(self.xyz[index], self.rgb[index], pick(self.confidence), pick(self.image_id))

    def random_subset(self, max_points: int, seed: int = 0) -> PointCloud:
        """At most ``max_points`` points drawn uniformly without replacement (order kept)."""
        if len(self) <= max_points:
            return self
        index = np.sort(np.random.default_rng(seed).choice(len(self), size=max_points, replace=False))
        return self.subset(index)

    @staticmethod
    def concatenate(clouds: list[PointCloud]) -> PointCloud:
        """One cloud from several; optional fields are kept only if every cloud has them."""
        if not clouds:
            return PointCloud(np.zeros((0, 3)), np.zeros((0, 3)))

        def cat(name):
            values = [getattr(c, name) for c in clouds]
            return None if any(v is None for v in values) else np.concatenate(values)

        return PointCloud(cat("xyz"), cat("rgb"), cat("confidence"), cat("image_id"))


def dense_point_cloud(component: AlignedComponent, conf_threshold: float = DEFAULT_CONF_THRESHOLD,
                      stride: int = 1) -> PointCloud:
    """Dense points of every image of ``component`` with confidence > ``conf_threshold``.

    Points are lifted from each image's dense depth (``RegisteredImage.dense_points``) on every
    ``stride``-th pixel row and column; non-finite points and points at depth <= 0 are dropped.
    Images without dense depth contribute nothing; without confidence, every valid point is kept.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    clouds = []
    for index, image in enumerate(component.images):
        if image.depth is None:
            continue
        xyz = image.dense_points()[::stride, ::stride].reshape(-1, 3)
        depth = image.depth[::stride, ::stride].reshape(-1)
        conf = (np.full(depth.shape, np.inf, np.float32) if image.depth_conf is None
                else np.asarray(image.depth_conf, np.float32)[::stride, ::stride].reshape(-1))
        if image.colors is None:
            rgb = np.full((len(depth), 3), GREY, np.uint8)
        else:
            rgb = np.asarray(image.colors, np.uint8)[::stride, ::stride].reshape(-1, 3)
        keep = np.isfinite(xyz).all(1) & (depth > 0) & (conf > conf_threshold)
        clouds.append(PointCloud(xyz[keep], rgb[keep], conf[keep], np.full(int(keep.sum()), index, np.int32)))
    cloud = PointCloud.concatenate(clouds)
    if cloud.confidence is not None and not np.isfinite(cloud.confidence).all():
        cloud.confidence = None  # some image had no confidence: the column would be meaningless
    return cloud


def sparse_point_cloud(component: AlignedComponent) -> PointCloud:
    """The component's sparse points (no confidence, no image index)."""
    return PointCloud(component.sparse.xyz, component.sparse.rgb)


def _vertex_dtype(cloud: PointCloud) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if cloud.confidence is not None:
        fields.append(("confidence", "<f4"))
    if cloud.image_id is not None:
        fields.append(("image_id", "<i4"))
    return np.dtype(fields)


def ply_bytes(cloud: PointCloud, comment: str = "") -> bytes:
    """The binary little-endian PLY file of ``cloud``."""
    dtype = _vertex_dtype(cloud)
    names = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {line}" for line in comment.splitlines() if line]
    header.append(f"element vertex {len(cloud)}")
    header += [f"property {names[dtype.fields[n][0].str.replace('|', '')]} {n}" for n in dtype.names]
    header.append("end_header")
    vertices = np.empty(len(cloud), dtype)
    for axis, name in enumerate("xyz"):
        vertices[name] = cloud.xyz[:, axis]
    for axis, name in enumerate(("red", "green", "blue")):
        vertices[name] = cloud.rgb[:, axis]
    if cloud.confidence is not None:
        vertices["confidence"] = cloud.confidence
    if cloud.image_id is not None:
        vertices["image_id"] = cloud.image_id
    return ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes()


def write_ply(path: Path, cloud: PointCloud, comment: str = "") -> Path:
    """Write ``cloud`` to ``path`` atomically (see the module docstring for the properties)."""
    path = Path(path)
    data = ply_bytes(cloud, comment)
    atomic_write_bytes(path, lambda f: f.write(data))
    log.debug("wrote %s (%d points)", path, len(cloud))
    return path


def read_ply(path: Path) -> PointCloud:
    """Read the vertices of a binary little-endian PLY point cloud (ours or any with x, y, z).

    Missing colours read as grey; ``confidence`` and ``image_id`` are read when present.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError(f"{path}: cannot read PLY file ({exc.strerror or exc})") from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise UserError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    body = end + len(b"end_header") + (2 if data[end + 10:end + 12] == b"\r\n" else 1)
    fmt = next((ln.split()[1] for ln in lines if ln.startswith("format ")), "")
    if fmt != "binary_little_endian":
        raise UserError(f"{path}: PLY format '{fmt}' is not supported (binary_little_endian only)")
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in lines:
        words = line.split()
        if words and words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words and words[0] == "property" and elements:
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise UserError(f"{path}: unsupported PLY property '{line.strip()}'")
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    if not elements or elements[0][0] != "vertex":
        raise UserError(f"{path}: the first PLY element is not 'vertex'")
    _, count, fields = elements[0]
    dtype = np.dtype(fields)
    if len(data) - body < count * dtype.itemsize:
        raise UserError(f"{path}: truncated PLY file ({len(data) - body} bytes for {count} vertices)")
    vertices = np.frombuffer(data, dtype, count=count, offset=body)
    names = set(dtype.names)
    if not {"x", "y", "z"} <= names:
        raise UserError(f"{path}: PLY vertices have no x, y, z")
    xyz = np.stack([vertices[n] for n in "xyz"], 1)
    rgb = (np.stack([vertices[n] for n in ("red", "green", "blue")], 1) if {"red", "green", "blue"} <= names
           else np.full((count, 3), GREY, np.uint8))
    return PointCloud(xyz, rgb, vertices["confidence"] if "confidence" in names else None,
                      vertices["image_id"] if "image_id" in names else None)
