"""Result types shared by alignment, export, viewer and evaluation.

Conventions (stated once for the whole package):

* Camera frame: OpenCV (x right, y down, z forward).
* Poses: ``cam2world`` 4x4 matrices (a camera-frame point ``X_c`` maps to ``R @ X_c + t``).
* Pixels: integer pixel-centre coordinates, ``(x, y)``; pixel ``(u, v)`` has its centre at ``(u, v)``.
  COLMAP's convention (origin at the corner of the first pixel) is ``+0.5``; exporters convert.
* Intrinsics ``K`` are given at network resolution (``K``) and at the original image resolution
  (``K_orig``), both in the pixel-centre convention.
* Threshold: a pair is kept iff ``score >= tau`` (higher tau = stricter).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mast3r_sfm_dpp.core.geometry import lift, project

GREY = 128
"""Colour of points whose image has no colours."""


@dataclass
class RegisteredImage:
    """One camera of an aligned component."""

    name: str
    """Image name relative to the input folder."""
    cam2world: np.ndarray
    """(4, 4) float64 camera-to-world pose (OpenCV frame)."""
    K: np.ndarray
    """(3, 3) intrinsics at network resolution."""
    size: tuple[int, int]
    """Network-resolution (W, H)."""
    K_orig: np.ndarray | None = None
    """(3, 3) intrinsics at original resolution (pixel-centre convention)."""
    orig_size: tuple[int, int] | None = None
    """Original (W, H)."""
    depth: np.ndarray | None = None
    """(H, W) float32 dense depth at network resolution (z in camera frame)."""
    depth_conf: np.ndarray | None = None
    """(H, W) float32 confidence of ``depth``."""
    colors: np.ndarray | None = None
    """(H, W, 3) uint8 network-resolution image, for colouring points."""

    @property
    def center(self) -> np.ndarray:
        return self.cam2world[:3, 3]

    def world_points(self) -> np.ndarray:
        """(H, W, 3) float64 world points lifted from ``depth`` with ``K`` and ``cam2world``."""
        if self.depth is None:
            raise ValueError(f"{self.name}: no dense depth")
        return lift(self.cam2world, self.K, self.depth)

    def dense_points(self) -> np.ndarray:
        """:meth:`world_points` in float32."""
        return self.world_points().astype(np.float32)

    def project(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera depth ``z`` and pixel coordinates ``u``, ``v`` of world points (:func:`~.geometry.project`)."""
        return project(self.cam2world, self.K, world)


@dataclass
class SparsePoints:
    """Sparse 3D points of a component (one per track or per match)."""

    xyz: np.ndarray
    """(P, 3) float32 world coordinates."""
    rgb: np.ndarray
    """(P, 3) uint8 colours."""
    observations: list[list[tuple[int, float, float]]] = field(default_factory=list)
    """Per point, the ``(image index in component, x, y)`` network-resolution observations."""


@dataclass
class AlignedComponent:
    """One connected component of the kept scene graph, aligned."""

    images: list[RegisteredImage]
    sparse: SparsePoints
    edges: list[tuple[str, str]] = field(default_factory=list)
    """Kept edges (image names) used by the alignment."""
    stats: dict = field(default_factory=dict)
    """Optimiser statistics (losses, iterations, seconds)."""

    @property
    def names(self) -> list[str]:
        return [im.name for im in self.images]


@dataclass
class Reconstruction:
    """All components of a run, largest first, plus images that could not be registered."""

    components: list[AlignedComponent]
    unregistered: dict[str, str] = field(default_factory=dict)
    """Image name -> reason (e.g. 'isolated after filtering', 'no matches')."""
