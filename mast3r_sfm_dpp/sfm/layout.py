"""Names of the files in an output folder: the one place that ``run``, ``view`` and ``geo-eval`` agree on.

Layout of ``OUT`` (written by ``run``; everything but ``config.json`` and ``artefacts/`` by
:func:`mast3r_sfm_dpp.sfm.export.writer.export_reconstruction`)::

    OUT/config.json                       resolved configuration of the run
    OUT/scene_graph.json, scene_graph.csv every evaluated edge: names, 4 probabilities, score, kept/dropped
    OUT/pairs.txt                         kept edges, one "name1 name2" per line
    OUT/report.json, report.png           summary (components, unregistered images, edge counts, tau,
                                          score histogram, timings) and its picture (top views, histogram)
    OUT/viewer.html                       self-contained 3D viewer (needs the ``viz`` extra: plotly)
    OUT/artefacts/                        pair artefacts (resume cache)
    OUT/align_cache/                      one file per aligned component, keyed by its inputs (resume cache)
    OUT/components/000/points.ply         dense points: coloured, confidence-filtered, binary little-endian
    OUT/components/000/sparse.ply         sparse points (one per track)
    OUT/components/000/cameras.json       per image: K (network and original resolution), cam2world, sizes
    OUT/components/000/sparse/            COLMAP model (binary); sparse/text/ holds the same model as text
    OUT/components/000/scene.glb          optional: point cloud + camera frusta (trimesh)
    OUT/components/000/depth/NAME.npz     per image: depth, confidence, kept mask (points.ply), K, cam2world
    OUT/components/000/depth/NAME.png     preview of the same: depth | confidence (dimmed where not kept)
    OUT/components/000/mesh.ply, mesh.glb optional (--tsdf VOXEL): TSDF-fused surface mesh, vertex colours
    OUT/components/000/splat/             optional (--export-splat): images/, sparse/0 (PINHOLE), transforms.json
                                          for 3DGS, gsplat and nerfstudio (:mod:`mast3r_sfm_dpp.sfm.export.splat`)
    OUT/frames/                           video input: the frames used (named by index and time stamp)
    OUT/geo/geo_eval.json                 written by ``geo-eval`` when run on OUT (geotag inliers/outliers)
    OUT/.lock                             held by the command writing OUT (:mod:`mast3r_sfm_dpp.core.lock`)
    OUT/.staging/                         its new results until it succeeds (:mod:`mast3r_sfm_dpp.core.staging`)

Components are numbered from 000 by decreasing size; each has its own world frame (gauge) and
scale: they are not placed relative to each other.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

CONFIG = "config.json"
SCENE_GRAPH_JSON = "scene_graph.json"
SCENE_GRAPH_CSV = "scene_graph.csv"
PAIRS = "pairs.txt"
REPORT_JSON = "report.json"
REPORT_PNG = "report.png"
VIEWER = "viewer.html"
ARTEFACTS = "artefacts"
ALIGN_CACHE = "align_cache"
COMPONENTS = "components"
FRAMES = "frames"
GEO_EVAL = "geo/geo_eval.json"

# files of the COLMAP commands (``colmap``, ``run --backend colmap|both``) in the same folder
DATABASE = "database.db"
DATABASE_RECORD = "database.json"
FILTERED_DATABASE = "database_filtered.db"
SCORES = "scores.csv"
MATCH_PAIRS = "match_pairs.txt"
SPARSE = "sparse"
SUMMARY = "summary.json"
UNFILTERED = "unfiltered"
COLMAP_SUBFOLDER = "colmap"

RESULTS = (CONFIG, SCENE_GRAPH_JSON, SCENE_GRAPH_CSV, PAIRS, REPORT_JSON, REPORT_PNG, VIEWER, COMPONENTS,
           GEO_EVAL.split("/")[0], DATABASE, *(DATABASE + s for s in ("-wal", "-shm", "-journal")), DATABASE_RECORD,
           FILTERED_DATABASE, SCORES, MATCH_PAIRS, SPARSE, SUMMARY, UNFILTERED, COLMAP_SUBFOLDER)
"""Every top-level name that a command (``run``, ``pairwise``, ``align``, ``colmap``, ``geo-eval``) writes into an
output folder as a result: a new command's results replace all of them (a name it does not write goes), so
that a folder holds one command's result (:mod:`mast3r_sfm_dpp.core.staging`). Not results, and kept: the
content-keyed caches ``artefacts/``, ``align_cache/``, ``scores.csv.cache/`` and any file of the user's."""

POINTS_PLY = "points.ply"
SPARSE_PLY = "sparse.ply"
CAMERAS_JSON = "cameras.json"
SPARSE_MODEL = "sparse"
SPARSE_TEXT = "text"
SCENE_GLB = "scene.glb"
DEPTH_DIR = "depth"
MESH_PLY = "mesh.ply"
MESH_GLB = "mesh.glb"
SPLAT = "splat"

_COMPONENT_NAME = re.compile(r"^\d{3,}$")


@dataclass(frozen=True)
class ComponentLayout:
    """Files of one component folder ``OUT/components/NNN``."""

    root: Path

    @property
    def index(self) -> int:
        return int(self.root.name)

    @property
    def points_ply(self) -> Path:
        return self.root / POINTS_PLY

    @property
    def sparse_ply(self) -> Path:
        return self.root / SPARSE_PLY

    @property
    def cameras_json(self) -> Path:
        return self.root / CAMERAS_JSON

    @property
    def sparse_model(self) -> Path:
        """COLMAP binary model folder."""
        return self.root / SPARSE_MODEL

    @property
    def sparse_text(self) -> Path:
        """COLMAP text model folder."""
        return self.root / SPARSE_MODEL / SPARSE_TEXT

    @property
    def scene_glb(self) -> Path:
        return self.root / SCENE_GLB

    @property
    def depth_dir(self) -> Path:
        """Per-image depth and confidence maps."""
        return self.root / DEPTH_DIR

    def depth_npz(self, image_name: str) -> Path:
        """Depth map file of image ``image_name`` (:func:`depth_map_stem` + ``.npz``)."""
        return self.depth_dir / f"{depth_map_stem(image_name)}.npz"

    def depth_png(self, image_name: str) -> Path:
        """Preview picture of :meth:`depth_npz`."""
        return self.depth_dir / f"{depth_map_stem(image_name)}.png"

    @property
    def mesh_ply(self) -> Path:
        """TSDF mesh (PLY, component frame)."""
        return self.root / MESH_PLY

    @property
    def mesh_glb(self) -> Path:
        """TSDF mesh (GLB, y-up like ``scene.glb``)."""
        return self.root / MESH_GLB

    @property
    def splat(self) -> Path:
        """Folder for splatting / NeRF trainers (``--export-splat``)."""
        return self.root / SPLAT


def depth_map_stem(image_name: str) -> str:
    """File stem of an image's depth map: its name (extension kept, so ``a.jpg`` and ``a.png`` differ) with
    folder separators replaced by ``__`` (``sub/a.jpg`` -> ``sub__a.jpg``)."""
    return image_name.replace("\\", "/").replace("/", "__")


@dataclass(frozen=True)
class OutputLayout:
    """Files of an output folder ``OUT`` (see the module docstring)."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config(self) -> Path:
        return self.root / CONFIG

    @property
    def scene_graph_json(self) -> Path:
        return self.root / SCENE_GRAPH_JSON

    @property
    def scene_graph_csv(self) -> Path:
        return self.root / SCENE_GRAPH_CSV

    @property
    def pairs(self) -> Path:
        return self.root / PAIRS

    @property
    def report_json(self) -> Path:
        return self.root / REPORT_JSON

    @property
    def report_png(self) -> Path:
        return self.root / REPORT_PNG

    @property
    def viewer(self) -> Path:
        return self.root / VIEWER

    @property
    def artefacts(self) -> Path:
        return self.root / ARTEFACTS

    @property
    def align_cache(self) -> Path:
        """Cached component alignments (:mod:`mast3r_sfm_dpp.sfm.align.cache`)."""
        return self.root / ALIGN_CACHE

    @property
    def frames(self) -> Path:
        """The frames taken from a video input (:mod:`mast3r_sfm_dpp.sfm.video`)."""
        return self.root / FRAMES

    @property
    def components_dir(self) -> Path:
        return self.root / COMPONENTS

    @property
    def geo_eval(self) -> Path:
        return self.root / GEO_EVAL

    def component(self, index: int) -> ComponentLayout:
        """Folder of component ``index`` (0 = largest)."""
        return ComponentLayout(self.components_dir / f"{index:03d}")

    def components(self) -> list[ComponentLayout]:
        """Existing component folders, in index order."""
        if not self.components_dir.is_dir():
            return []
        dirs = [p for p in self.components_dir.iterdir() if p.is_dir() and _COMPONENT_NAME.match(p.name)]
        return [ComponentLayout(p) for p in sorted(dirs, key=lambda p: int(p.name))]

    def is_output_folder(self) -> bool:
        """Whether ``root`` looks like a ``run`` output folder (has components or a report)."""
        return self.components_dir.is_dir() or self.report_json.is_file()

    def results(self) -> list[Path]:
        """The result files and folders of any command (:data:`RESULTS`; not the caches)."""
        return [self.root / name for name in RESULTS]
