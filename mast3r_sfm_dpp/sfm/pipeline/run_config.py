"""The configuration of a run (:class:`RunConfig`) and the shape of an alignment back end (:data:`Aligner`)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from backbone.preprocess import PreprocessConfig
from heads.vote import DEFAULT_TAU
from mast3r_sfm_dpp.core.checks import (
    check_finite,
    check_int,
    check_min_matches,
    check_positive,
    check_tau,
    check_timeout_s,
)
from mast3r_sfm_dpp.core.config import check_field_types, config_to_dict
from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.distributed import DEFAULT_TIMEOUT_S
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.export.writer import DEFAULT_CONF_THRESHOLD
from mast3r_sfm_dpp.sfm.filter import DEFAULT_MIN_MATCHES
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig
from mast3r_sfm_dpp.sfm.scene_graph.graphs import parse_graph
from mast3r_sfm_dpp.sfm.video import VideoConfig

Aligner = Callable[..., Reconstruction]
"""The back end that turns the kept pairs into cameras: called as ``aligner(artefacts, graph, images,
config=align_config)`` like :func:`~mast3r_sfm_dpp.sfm.align.component.align_scene` (the default); e.g. the
COLMAP back end of :mod:`mast3r_sfm_dpp.integrations.colmap.backend`. An aligner that writes files has a
method ``writing_into(folder)`` that returns one writing into ``folder`` (the run's staging folder)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything ``run`` needs; saved in ``OUT/config.json`` next to the outputs (see :class:`RunManifest`)."""

    weights: str = "dgpp"
    """Weights file or known name (dgpp, dgpp-dg, mast3r); known names are downloaded into the cache on first use."""
    weights_id: str | None = None
    """SHA-256 the weights file must have; every run records it (with ``weights`` as an absolute path) in the
    manifest, so that a replay (``run --config``) refuses a different file. None: any file (``--weights``
    given on the command line resets it)."""
    graph: str | None = None
    """Scene graph: complete, swin-N[-noncyclic], logwin-N[-noncyclic], oneref-K, retrieval-Na-k; None = complete
    up to 30 images, retrieval-20-10 beyond."""
    pairs_file: str | None = None
    """Explicit pair list ('name1 name2' per line) instead of a graph."""
    seed: int = 0
    """Seed of the retrieval graph's first key image."""
    tau: float = DEFAULT_TAU
    """Keep a pair iff its doppelganger score >= tau (higher = stricter)."""
    filter_enabled: bool = True
    """The doppelganger filter; off keeps every pair with matches whatever its score (plain MASt3R-SfM)."""
    min_matches: int = DEFAULT_MIN_MATCHES
    """Kept pairs with fewer matches are dropped before the alignment."""
    on_bad_image: Literal["skip", "fail"] = "skip"
    """Unreadable or corrupt images: skip them (listed in the report) or stop at the first."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    """Image front-end and network size."""
    pairwise: PairwiseConfig = field(default_factory=PairwiseConfig)
    """Pairwise stage (it keeps pairs at :attr:`tau`, the run's one threshold)."""
    timeout_s: float = DEFAULT_TIMEOUT_S
    """torchrun only: how long ranks wait for each other, in seconds."""
    align: AlignConfig = field(default_factory=AlignConfig)
    """Alignment level, intrinsics options, schedules."""
    conf_threshold: float = DEFAULT_CONF_THRESHOLD
    """Dense points are exported iff their confidence > this."""
    sparse_only: bool = False
    """Export only the sparse points (no dense points.ply)."""
    glb: bool = False
    """Also write a GLB scene (points + camera frusta) per component."""
    viewer: bool = True
    """Write viewer.html (needs plotly: pip install .[viz])."""
    clean_depth: bool = True
    """Drop the dense points that another view of the component sees through (in front of its depth map
    and less confident there; docs/method.md §5.2) before writing points.ply; off exports them all."""
    tsdf_voxel: float | None = None
    """Also fuse each component's depth maps into a mesh (mesh.ply, mesh.glb) on a TSDF grid of this voxel
    size, in the component's world units; none = no mesh."""
    depth_maps: bool = True
    """Write per-image depth and confidence maps (depth/NAME.npz and a PNG preview) in each component folder."""
    export_splat: bool = False
    """Also write components/NNN/splat/ for Gaussian splatting and NeRF trainers (3DGS, gsplat, nerfstudio):
    the photos (hard links, or undistorted copies), a PINHOLE COLMAP model in sparse/0 and nerfstudio's
    transforms.json; needs the input photos."""
    video: VideoConfig = field(default_factory=VideoConfig)
    """Video input (a video file, or a folder of frames with ``frames``): sampling and frame checks."""
    masks: str | None = None
    """Folder of per-image masks, COLMAP's convention: NAME.png for image NAME (e.g. 0001.jpg.png; 0001.png is
    accepted too), black = ignore. Masked pixels give no matches, no influence on the poses, no dense points
    and no mesh; the doppelganger scores are computed on the whole images. An image without a mask keeps every
    pixel; none = no masks."""
    intrinsics: str | None = None
    """Known intrinsics of every image at the ORIGINAL resolution, kept unchanged by the alignment (sets
    align.known_intrinsics): a COLMAP cameras.txt (each image's camera from the images.txt beside it or the
    --poses file; one camera applies to all images; SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV,
    distortion ignored) or a JSON {"NAME": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]} (pixel-centre convention);
    none = estimated."""
    poses: str | None = None
    """Known camera poses: a COLMAP images.txt (world-to-camera, as COLMAP writes it) or a JSON
    {"NAME": 4x4 cam-to-world} (OpenCV axes); images without one are free. What the alignment does with them:
    --known-poses (fixed when not given); none = no known poses."""
    exif_focal_prior: bool = False
    """Read each photo's focal length from its EXIF (FocalLengthIn35mmFilm, else FocalLength with the focal
    plane resolution) and use it as a prior of the alignment; photos without one get none."""

    def __post_init__(self) -> None:
        check_tau(self.tau)
        check_min_matches(self.min_matches)
        check_timeout_s(self.timeout_s)
        check_finite("conf_threshold", "dense points kept iff their confidence > this", self.conf_threshold)
        check_int("seed", "seed of the retrieval graph", self.seed, 0, 2**32 - 1)
        if self.tsdf_voxel is not None:
            check_positive("tsdf_voxel", "TSDF voxel size in world units (--tsdf)", self.tsdf_voxel)
        check_field_types(self)
        if self.graph is not None:
            parse_graph(self.graph)
        # the values the other fields imply, settled once at construction (the only writes to a frozen config)
        for name in ("masks", "intrinsics", "poses"):  # absolute: `align OUT` may run from another folder
            if getattr(self, name) is not None:
                object.__setattr__(self, name, str(Path(getattr(self, name)).resolve()))
        if self.intrinsics is not None and not self.align.known_intrinsics:
            object.__setattr__(self, "align", replace(self.align, known_intrinsics=True))
        if not self.filter_enabled and self.pairwise.geometry == "kept":  # every pair is kept: all need geometry
            object.__setattr__(self, "pairwise", replace(self.pairwise, geometry="all"))

    def to_dict(self) -> dict:
        return config_to_dict(self)


def check_config(config: RunConfig) -> RunConfig:
    if not isinstance(config, RunConfig):
        raise TypeError(f"config must be a RunConfig, got {type(config).__name__}")
    return config
