"""Synthetic box-room scenes with exact geometry, delivered as pair artefacts (docs/method.md §8.1-§8.2).

The inside of a box room (12 x 6 x 12 m, centred at the origin, world y vertical) seen by pinhole
cameras on an arc or a full ring of radius 2.5 m that look at the room centre. Every pixel's depth is one
ray/box intersection, so the self point maps, the partner point maps and the correspondences that a
pairwise predictor would deliver can be produced exactly and then corrupted by the §8.2 noise presets.

Noise (per decoder pass, i.e. per ordered pair): a global scale ``exp(N(0, scale_sigma))`` of both point
maps of the pass, a rigid error on the partner map ``X_ji`` (rotation ``N(0, rot_deg)`` about a random axis,
translation ``N(0, trans_frac) x`` median depth), a multiplicative depth error (a unit-std bicubic
upsampling of a 6 x 8 Gaussian grid times ``depth_smooth``, plus white noise) on both maps; confidences are
``1 + exp(0.5 x`` a smooth field``)``, match confidences ``1 + exp(N(0, 0.5))``; matches are the stride-``s`` grids
of each image projected into the other
(both directions), perturbed by Gaussian pixel noise and rounded, then a fraction is replaced by uniformly
random pixels with the same confidence distribution. Pairs with fewer than ``min_matches`` overlapping grid
points are not produced.

Doppelganger edges: pairs (i, j) not in the graph whose partner map and matches are produced as if camera j
stood at ``G @ cam2world_j``, with ``G`` a rotation by a multiple of 90 degrees about the vertical axis.
That is a symmetry of the room (a moved copy of it), so the false pair is geometrically self-consistent
(j really does see a room like that), exactly what a doppelganger is; a mirrored copy is not generated (a
mirror is no rigid motion, no camera pose sees it). True edges get ``true_score``, false ones
``doppelganger_score``.

Every random draw comes from a generator seeded by ``(seed, what, i, j)``, so adding or removing a pair
never changes the others (a scene with injected doppelgangers shares its true pairs bit for bit with the
clean scene).

Big scenes: ``trajectory='street'`` moves forward-looking cameras along a rounded square inside the
room, ``laps`` times (each lap slightly shifted: the later laps revisit the earlier ones), as a street
sequence with loop closures; ``graph='retrieval-Na-k'`` builds the retrieval graph of
:func:`~mast3r_sfm_dpp.sfm.scene_graph.graphs.make_pairs` on a similarity computed from the true
overlaps (the fraction of each image's grid seen by the other) plus Gaussian noise
(``retrieval_noise``), so about ``k`` neighbours per image, some of them far along the sequence, and
pairs that do not overlap are simply not produced. With small images (e.g. 96x72) a thousand cameras
take seconds to generate; ``make_scene(cfg, store=...)`` writes each pair to an artefact store as it is
made and returns the artefacts as a lazily loaded sequence, so memory stays bounded.
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from mast3r_sfm_dpp.core.types import AlignedComponent
from mast3r_sfm_dpp.sfm.align.geometry import (
    intrinsics_matrix,
    pixel_grid,
    pixel_rays,
    rotation_about_axis,
    transform_points,
)
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.align.metrics import pose_metrics
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact, pair_key
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs

BASE_FOCAL = 443.4
"""Focal (px) of a 60 degree horizontal field of view at width 512."""

WALL_COLOURS = np.array([[200, 70, 60], [60, 160, 80], [230, 210, 200], [90, 80, 70], [70, 110, 200],
                         [210, 180, 60]], np.float64)
"""RGB of the walls -x, +x, -y (ceiling), +y (floor), -z, +z."""


@dataclass(frozen=True)
class NoisePreset:
    """Per-pass corruption of the synthetic predictions (§8.2)."""

    scale_sigma: float = 0.0
    """Std of the log of the per-pass global scale."""
    rot_deg: float = 0.0
    """Std (degrees) of the per-pass rotation error of the partner map ``X_ji``."""
    trans_frac: float = 0.0
    """Std of the per-pass translation error of ``X_ji``, as a fraction of the median depth."""
    depth_smooth: float = 0.0
    """Std of the low-frequency multiplicative depth error."""
    depth_white: float = 0.0
    """Std of the per-pixel multiplicative depth error."""
    match_px: float = 0.0
    """Std (px) of the Gaussian noise added to the projected match pixels before rounding."""
    outlier_frac: float = 0.0
    """Fraction of matches replaced by uniformly random pixel pairs."""


PRESETS: dict[str, NoisePreset] = {
    "clean": NoisePreset(),
    "mild": NoisePreset(0.05, 1.0, 0.01, 0.02, 0.005, 0.7, 0.05),
    "hard": NoisePreset(0.15, 3.0, 0.03, 0.05, 0.01, 1.5, 0.25),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """What to generate. Defaults: 8 cameras on a 120 degree arc at 512x384, swin-2-noncyclic, clean."""

    n_images: int = 8
    """Cameras per component."""
    width: int = 512
    """Network width (px)."""
    height: int = 384
    """Network height (px)."""
    span_deg: float = 120.0
    """Angular span of each arc; >= 360 gives a full ring (cameras 360/n apart)."""
    trajectory: str = "ring"
    """'ring': arcs / rings of radius :attr:`radius` looking at the room centre; 'street': forward-looking
    cameras along a rounded square of half-size :attr:`street_half` (:attr:`laps` laps)."""
    street_half: float = 3.5
    """Half-size (m) of the street trajectory's square."""
    laps: int = 2
    """Laps of the street trajectory; lap ``k`` is shifted ``0.25 k`` m inwards and ``0.1 k`` m up."""
    street_step: float | None = None
    """Distance (m) between consecutive street cameras (the laps then follow from ``n_images``: constant
    density, a longer sequence for more cameras); ``None``: ``n_images`` spread over :attr:`laps` laps."""
    look_yaw_deg: float = 25.0
    """Street cameras look this far from the direction of travel, towards the outer walls."""
    retrieval_noise: float = 0.05
    """Std of the noise added to the true overlaps for a 'retrieval-*' graph."""
    graph: str = "swin-2-noncyclic"
    """Pair graph within each component, any :func:`mast3r_sfm_dpp.sfm.scene_graph.graphs.make_pairs` string
    (e.g. 'complete', 'swin-N' (cyclic), 'swin-N-noncyclic', 'logwin-N', 'retrieval-Na-k' on the true
    overlaps)."""
    preset: str | NoisePreset = "clean"
    """Noise preset name (:data:`PRESETS`) or a :class:`NoisePreset`."""
    outlier_frac: float | None = None
    """Overrides the preset's outlier fraction when set."""
    scale: float = 1.0
    """Scene scale factor (the room, the camera positions and all depths)."""
    radius: float = 2.5
    """Camera ring radius (m)."""
    room: tuple[float, float, float] = (12.0, 6.0, 12.0)
    """Room size (x, y, z) in metres; x and z must be equal for the doppelganger symmetry."""
    components: int = 1
    """1 or 2: a second group of cameras on the opposite arc with no edge to the first."""
    isolated_image: bool = False
    """Add one image that is in no pair."""
    zero_match_pair: bool = False
    """Add a pair with geometry but no matches (between the two cameras farthest apart on an arc)."""
    doppelgangers: int = 0
    """Number of doppelganger edges to inject (non-graph pairs, most overlapping first, one per camera)."""
    true_score: float = 0.95
    """Score of the true edges."""
    doppelganger_score: float = 0.1
    """Score of the doppelganger edges."""
    min_matches: int = 20
    """Pairs with fewer overlapping grid points are not produced."""
    stride: int = 8
    """Partner-map stride and match grid step."""
    height_jitter: float = 0.1
    """Std (m) of the camera heights."""
    roll_jitter_deg: float = 2.0
    """Std (degrees) of the camera roll."""
    target_jitter: float = 0.2
    """Std (m) of the horizontal look-at point around the room centre."""
    orig_factor: float = 2.0
    """Original images are this many times the network size (for ``to_orig`` / ``K_orig``)."""
    dtype: str = "float32"
    """Storage dtype of the point maps ('float32' or 'float16')."""
    seed: int = 0
    """Seed of every random draw."""


@dataclass
class SyntheticScene:
    """Generated artefacts with their ground truth (in scene units, i.e. including ``scale``)."""

    names: list[str]
    artefacts: list[PairArtefact]
    images: dict[str, ImageMeta]
    cam2world: np.ndarray
    """(N, 4, 4) true cam-to-world poses."""
    K: np.ndarray
    """(N, 3, 3) true intrinsics at network resolution."""
    depth: np.ndarray
    """(N, H, W) true depth maps."""
    group: np.ndarray
    """(N,) component id of each image; -1 for the isolated image."""
    doppelganger_pairs: list[tuple[str, str]] = field(default_factory=list)
    zero_match_pairs: list[tuple[str, str]] = field(default_factory=list)

    def index(self, names: list[str]) -> np.ndarray:
        """Indices of ``names`` in this scene."""
        pos = {n: k for k, n in enumerate(self.names)}
        return np.array([pos[n] for n in names])

    def evaluate(self, component: AlignedComponent) -> dict[str, float]:
        """:func:`mast3r_sfm_dpp.sfm.align.metrics.pose_metrics` of a component against the truth."""
        idx = self.index(component.names)
        est_depth = [im.depth for im in component.images] if component.images[0].depth is not None else None
        return pose_metrics(np.stack([im.cam2world for im in component.images]), self.cam2world[idx],
                            np.stack([im.K for im in component.images]), self.K[idx],
                            est_depth, list(self.depth[idx]) if est_depth is not None else None)

    def write(self, store: ArtefactStore) -> list[str]:
        """Save every artefact into ``store``; returns their keys."""
        keys = [pair_key(a.hash_i, a.hash_j, "synthetic") for a in self.artefacts]
        for key, art in zip(keys, self.artefacts):
            store.save(key, art)
        return keys


# ---------------------------------------------------------------------------- geometry
def _look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward], 1) @ rotation_about_axis(np.array([0.0, 0, 1]), roll)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = rot, position
    return c2w


def _street_point(cfg: SyntheticConfig, u: np.ndarray, inset: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) in the x/z plane and unit travel directions (N, 2) at fractions ``u`` of a
    counter-clockwise rounded square (half-size ``street_half - inset``, corner radius a third of it)."""
    h = cfg.street_half - inset
    r = h / 3
    straight, arc = 2 * (h - r), np.pi * r / 2
    total = 4 * (straight + arc)
    t = (np.asarray(u) % 1.0) * total
    side, t = np.divmod(t, straight + arc)
    pos, tang = np.zeros(t.shape + (2,)), np.zeros(t.shape + (2,))
    on_arc = t > straight
    # side 0 runs along +x at z = -h, then turns towards +z, and so on (rotated by 90 degrees per side)
    local_pos = np.where(on_arc[..., None],
                         np.stack([(h - r) + r * np.sin((t - straight) / r),
                                   -(h - r) - r * np.cos((t - straight) / r)], -1),
                         np.stack([-(h - r) + t, np.full_like(t, -h)], -1))
    local_tan = np.where(on_arc[..., None],
                         np.stack([np.cos((t - straight) / r), np.sin((t - straight) / r)], -1),
                         np.stack([np.ones_like(t), np.zeros_like(t)], -1))
    ang = side * np.pi / 2
    c, s_ = np.cos(ang), np.sin(ang)
    pos[..., 0] = c * local_pos[..., 0] - s_ * local_pos[..., 1]
    pos[..., 1] = s_ * local_pos[..., 0] + c * local_pos[..., 1]
    tang[..., 0] = c * local_tan[..., 0] - s_ * local_tan[..., 1]
    tang[..., 1] = s_ * local_tan[..., 0] + c * local_tan[..., 1]
    return pos, tang


def _street_perimeter(cfg: SyntheticConfig) -> float:
    h = cfg.street_half
    r = h / 3
    return 4 * (2 * (h - r) + np.pi * r / 2)


def _street_cameras(cfg: SyntheticConfig, rng: np.random.Generator) -> list[np.ndarray]:
    n, laps = cfg.n_images, max(cfg.laps, 1)
    poses = []
    yaw = np.radians(cfg.look_yaw_deg)
    for k in range(n):
        if cfg.street_step is not None:
            along = k * cfg.street_step / _street_perimeter(cfg)
        else:
            along = k * laps / n
        lap, u = int(along), along % 1.0
        (x, z), (tx, tz) = _street_point(cfg, np.array(u), 0.25 * lap)
        # turn the view from the direction of travel towards the outside (the travel is counter-clockwise)
        fx, fz = np.cos(-yaw) * tx - np.sin(-yaw) * tz, np.sin(-yaw) * tx + np.cos(-yaw) * tz
        y = -0.1 * lap + rng.normal(0, cfg.height_jitter)
        pos = np.array([x, y, z])
        target = pos + 4.0 * np.array([fx, 0.0, fz]) + np.array([0.0, rng.normal(0, cfg.target_jitter), 0.0])
        poses.append(_look_at(pos, target, np.radians(rng.normal(0, cfg.roll_jitter_deg))))
    return poses


def _cameras(cfg: SyntheticConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) poses (unit scale) and (N,) group ids of all non-isolated cameras."""
    poses, groups = [], []
    n = cfg.n_images
    if cfg.trajectory not in ("ring", "street"):
        raise ValueError(f"trajectory must be 'ring' or 'street', got {cfg.trajectory!r}")
    if cfg.trajectory == "street":
        if cfg.components != 1:
            raise ValueError("the street trajectory has one component")
        poses = _street_cameras(cfg, rng)
        return np.stack(poses), np.zeros(len(poses), np.int64)
    for g in range(cfg.components):
        centre = np.pi * g
        if cfg.span_deg >= 360:
            angles = centre + 2 * np.pi * np.arange(n) / n
        else:
            angles = centre + np.radians(cfg.span_deg) * (np.arange(n) / max(n - 1, 1) - 0.5)
        for a in angles:
            pos = np.array([cfg.radius * np.sin(a), rng.normal(0, cfg.height_jitter), cfg.radius * np.cos(a)])
            target = np.array([rng.normal(0, cfg.target_jitter), 0.0, rng.normal(0, cfg.target_jitter)])
            poses.append(_look_at(pos, target, np.radians(rng.normal(0, cfg.roll_jitter_deg))))
            groups.append(g)
    return np.stack(poses), np.array(groups)


def _render(c2w: np.ndarray, K: np.ndarray, xy: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(...)`` and hit points ``(..., 3)`` of pixels ``xy`` inside the box ``[-half, half]``."""
    dirs = pixel_rays(K, xy) @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs > 0, (half - origin) / dirs, np.where(dirs < 0, (-half - origin) / dirs, np.inf))
    depth = t.min(-1)
    return depth, origin + depth[..., None] * dirs


def _texture(hits: np.ndarray, half: np.ndarray) -> np.ndarray:
    """uint8 colours of wall points: one colour per wall, 1 m checker."""
    rel = np.abs(np.abs(hits) - half)
    axis = rel.argmin(-1)
    wall = 2 * axis + (np.take_along_axis(hits, axis[..., None], -1)[..., 0] > 0)
    checker = np.floor(hits).astype(np.int64).sum(-1) % 2
    shade = np.where(checker == 0, 1.0, 0.6)[..., None]
    return np.clip(WALL_COLOURS[wall] * shade, 0, 255).astype(np.uint8)


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int] = (6, 8)) -> np.ndarray:
    """Unit-std low-frequency random field of ``shape`` (bicubic upsampling of a coarse grid)."""
    low = torch.from_numpy(rng.standard_normal((1, 1) + cells))
    up = torch.nn.functional.interpolate(low, size=shape, mode="bicubic", align_corners=False)[0, 0].numpy()
    return up / max(float(up.std()), 1e-12)


def _depth_noise(rng: np.random.Generator, shape: tuple[int, int], noise: NoisePreset) -> np.ndarray:
    """Multiplicative factor ``1 + smooth + white`` of ``shape``."""
    return 1.0 + noise.depth_smooth * _smooth_field(rng, shape) + noise.depth_white * rng.standard_normal(shape)


def _confidence(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    return 1.0 + np.exp(0.5 * _smooth_field(rng, shape))


def _rigid_error(rng: np.random.Generator, noise: NoisePreset, median_depth: float) -> tuple[np.ndarray, np.ndarray]:
    rot = rotation_about_axis(rng.standard_normal(3), np.radians(rng.normal(0, noise.rot_deg)))
    return rot, rng.normal(0, noise.trans_frac, 3) * median_depth


# ---------------------------------------------------------------------------- pairs
@dataclass
class _View:
    """One camera as the generator sees it."""

    c2w: np.ndarray
    K: np.ndarray
    depth: np.ndarray  # (H, W)
    grid: np.ndarray  # (h, w, 2) stride pixels

    def points_cam(self, xy: np.ndarray) -> np.ndarray:
        return pixel_rays(self.K, xy) * self.depth[xy[..., 1], xy[..., 0]][..., None]

    def world(self, xy: np.ndarray) -> np.ndarray:
        return transform_points(self.c2w, self.points_cam(xy))


def _project(view: _View, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam = transform_points(np.linalg.inv(view.c2w), world)
    uvw = cam @ view.K.T
    return uvw[..., :2] / uvw[..., 2:3], cam[..., 2]


def _grid_matches(a: _View, b: _View, rng: np.random.Generator, px: float) -> np.ndarray:
    """(M, 4) ``(xa, ya, xb, yb)``: a's grid projected into b, with pixel noise and rounding."""
    xy = a.grid.reshape(-1, 2)
    uv, z = _project(b, a.world(xy))
    uv = np.rint(uv + rng.normal(0, px, uv.shape)) if px > 0 else np.rint(uv)
    H, W = b.depth.shape
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    return np.concatenate([xy[ok], uv[ok].astype(np.int64)], 1)


def _pass(a: _View, b: _View, rng: np.random.Generator, noise: NoisePreset) -> tuple[np.ndarray, ...]:
    """One decoder pass a->b: (X_aa, C_aa, X_ba, C_ba) as a network would predict them."""
    H, W = a.depth.shape
    scale = np.exp(rng.normal(0, noise.scale_sigma))
    x_aa = a.points_cam(pixel_grid(H, W)) * _depth_noise(rng, (H, W), noise)[..., None]
    x_ba = transform_points(np.linalg.inv(a.c2w), b.world(b.grid))
    x_ba = x_ba * _depth_noise(rng, b.grid.shape[:2], noise)[..., None]
    rot, trans = _rigid_error(rng, noise, float(np.median(a.depth)))
    x_ba = x_ba @ rot.T + trans
    return scale * x_aa, _confidence(rng, (H, W)), scale * x_ba, _confidence(rng, b.grid.shape[:2])


def _pair_geometry(a: _View, b: _View, seed: int, ids: tuple[int, int], noise: NoisePreset, min_matches: int,
                   dtype: str, zero_matches: bool = False) -> dict[str, np.ndarray] | None:
    """Geometry arrays of the pair (a, b), or ``None`` if they overlap too little."""
    rng = np.random.default_rng([seed, 1, *ids])
    m = np.concatenate([_grid_matches(a, b, rng, noise.match_px),
                        _grid_matches(b, a, rng, noise.match_px)[:, [2, 3, 0, 1]]])
    m = np.unique(m, axis=0)
    if zero_matches:
        m = m[:0]
    elif len(m) < min_matches:
        return None
    n_out = int(round(noise.outlier_frac * len(m)))
    if n_out:
        pick = rng.choice(len(m), n_out, replace=False)
        for col, (H, W) in ((0, a.depth.shape), (2, b.depth.shape)):
            m[pick, col] = rng.integers(0, W, n_out)
            m[pick, col + 1] = rng.integers(0, H, n_out)
    x_aa, c_aa, x_ba, c_ba = _pass(a, b, rng, noise)
    x_bb, c_bb, x_ab, c_ab = _pass(b, a, rng, noise)
    f = np.dtype(dtype)
    return {"pts_ii": x_aa.astype(f), "conf_ii": c_aa.astype(f), "pts_jj": x_bb.astype(f), "conf_jj": c_bb.astype(f),
            "pts_ji": x_ba.astype(f), "conf_ji": c_ba.astype(f), "pts_ij": x_ab.astype(f), "conf_ij": c_ab.astype(f),
            "xy_i": m[:, :2].astype(np.int32), "xy_j": m[:, 2:].astype(np.int32),
            "match_conf": (1.0 + np.exp(rng.normal(0, 0.5, len(m)))).astype(np.float32)}


def overlap_matrix(views: list[_View], chunk: int = 64) -> np.ndarray:
    """(n, n) fraction of each image's stride grid that projects inside the other image (in front of it);
    the room is convex, so nothing is occluded. Vectorised over the other cameras."""
    n = len(views)
    H, W = views[0].depth.shape
    out = np.zeros((n, n))
    w2c = np.stack([np.linalg.inv(v.c2w) for v in views])  # (n, 4, 4)
    K = views[0].K
    for i, v in enumerate(views):
        pts = v.world(v.grid.reshape(-1, 2))  # (G, 3)
        for start in range(0, n, chunk):
            T = w2c[start:start + chunk]
            cam = np.einsum("nij,gj->ngi", T[:, :3, :3], pts) + T[:, None, :3, 3]
            z = cam[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K[0, 0] * cam[..., 0] / z + K[0, 2]
                vv = K[1, 1] * cam[..., 1] / z + K[1, 2]
            inside = (z > 0) & (u >= 0) & (u <= W - 1) & (vv >= 0) & (vv <= H - 1)
            out[i, start:start + chunk] = inside.mean(1)
    return out


def _graph_pairs(cfg: SyntheticConfig, views: list[_View]) -> list[tuple[int, int]]:
    """The pairs of one component of ``n_images`` views (retrieval graphs: on noisy true overlaps)."""
    from mast3r_sfm_dpp.sfm.scene_graph.graphs import parse_graph

    n = len(views)
    if parse_graph(cfg.graph)[0] != "retrieval":
        return make_pairs(n, cfg.graph)
    ov = overlap_matrix(views)
    sim = (ov + ov.T) / 2
    noise = np.random.default_rng([cfg.seed, 3]).normal(0, cfg.retrieval_noise, sim.shape)
    sim = np.clip(sim + (noise + noise.T) / 2, 0.0, 1.0)
    np.fill_diagonal(sim, 1.0)
    return make_pairs(n, cfg.graph, sim=sim, seed=cfg.seed)


def _doppelganger_candidates(views: list[_View], groups: np.ndarray, graph: set[tuple[int, int]],
                             min_matches: int) -> list[tuple[int, int, np.ndarray, int]]:
    """Non-graph same-group pairs with the room rotation making them overlap most: (i, j, G, overlap)."""
    out = []
    rng = np.random.default_rng(0)
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            if (i, j) in graph or groups[i] != groups[j]:
                continue
            best = None
            for quarter in (1, 2, 3):
                G = np.eye(4)
                G[:3, :3] = rotation_about_axis(np.array([0.0, 1, 0]), quarter * np.pi / 2)
                fake = _View(G @ views[j].c2w, views[j].K, views[j].depth, views[j].grid)
                n = len(_grid_matches(views[i], fake, rng, 0.0)) + len(_grid_matches(fake, views[i], rng, 0.0))
                if best is None or n > best[3]:
                    best = (i, j, G, n)
            if best[3] >= 4 * min_matches:
                out.append(best)
    return sorted(out, key=lambda c: (-c[3], c[0], c[1]))


def _artefact(names: list[str], i: int, j: int, geometry: dict, score: float, stride: int,
              producer: dict) -> PairArtefact:
    h, w = geometry["conf_ii"].shape
    hj, wj = geometry["conf_jj"].shape
    return PairArtefact(image_i=names[i], image_j=names[j], hash_i=_name_hash(names[i]), hash_j=_name_hash(names[j]),
                        shape_i=(h, w), shape_j=(hj, wj), probs=np.full(4, score, np.float32), score=score,
                        branch="max" if score >= 0.5 else "min", geometry=geometry, partner_stride=stride,
                        producer=producer)


def _name_hash(name: str) -> str:
    return hashlib.sha256(f"synthetic|{name}".encode()).hexdigest()


def make_scene(cfg: SyntheticConfig | None = None, store: ArtefactStore | None = None) -> SyntheticScene:
    """Generate a synthetic scene (cameras, depths, images, pair artefacts) from ``cfg``.

    ``store``: save every artefact there as soon as it is made and return them as a lazily loaded
    :class:`~mast3r_sfm_dpp.sfm.align.source.StoredArtefacts` (bounded memory for big scenes).
    """
    cfg = cfg or SyntheticConfig()
    if cfg.room[0] != cfg.room[2]:
        raise ValueError("room x and z sizes must be equal (square footprint)")
    noise = PRESETS[cfg.preset] if isinstance(cfg.preset, str) else cfg.preset
    if cfg.outlier_frac is not None:
        noise = NoisePreset(**{**asdict(noise), "outlier_frac": cfg.outlier_frac})
    H, W, s = cfg.height, cfg.width, cfg.stride
    K = intrinsics_matrix(BASE_FOCAL * W / 512, W / 2, H / 2)
    half = np.asarray(cfg.room, np.float64) / 2 * cfg.scale
    c2w, groups = _cameras(cfg, np.random.default_rng([cfg.seed, 0]))
    c2w[:, :3, 3] *= cfg.scale
    if cfg.isolated_image:
        lonely = _look_at(np.array([0.0, 0, -cfg.scale]), np.array([0.0, 0, -6.0 * cfg.scale]), 0.0)
        c2w = np.concatenate([c2w, lonely[None]])
        groups = np.append(groups, -1)
    n_all = len(c2w)
    names = [f"img_{k:03d}.png" for k in range(n_all)]
    views, colours = [], []
    for pose in c2w:
        depth, hits = _render(pose, K, pixel_grid(H, W), half)
        views.append(_View(pose, K, depth, pixel_grid(H, W, s)))
        colours.append(_texture(hits / cfg.scale, half / cfg.scale))
    pairs = [(g0 + a, g0 + b) for g in range(cfg.components)
             for g0 in [int(np.flatnonzero(groups == g)[0])]
             for a, b in _graph_pairs(cfg, views[g0:g0 + cfg.n_images])]
    producer = {"name": "synthetic", "config": {k: v for k, v in asdict(cfg).items() if k != "preset"},
                "noise": asdict(noise)}
    artefacts, dg_pairs, zero_pairs = [], [], []
    keys: list[str] = []

    def emit(art: PairArtefact) -> None:
        if store is None:
            artefacts.append(art)
        else:
            keys.append(pair_key(art.hash_i, art.hash_j, "synthetic"))
            store.save(keys[-1], art)

    for i, j in pairs:
        geo = _pair_geometry(views[i], views[j], cfg.seed, (i, j), noise, cfg.min_matches, cfg.dtype)
        if geo is not None:
            emit(_artefact(names, i, j, geo, cfg.true_score, s, producer))
    if cfg.zero_match_pair:
        i, j = 0, max(j for j in range(1, cfg.n_images) if (0, j) not in pairs)
        geo = _pair_geometry(views[i], views[j], cfg.seed, (i, j), noise, 0, cfg.dtype, zero_matches=True)
        emit(_artefact(names, i, j, geo, cfg.true_score, s, producer))
        zero_pairs.append((names[i], names[j]))
    used: set[int] = set()
    candidates = _doppelganger_candidates(views, groups, set(pairs), cfg.min_matches) if cfg.doppelgangers else []
    for i, j, G, _ in candidates:
        if len(dg_pairs) == cfg.doppelgangers:
            break
        if i in used or j in used:
            continue
        fake = _View(G @ views[j].c2w, K, views[j].depth, views[j].grid)
        geo = _pair_geometry(views[i], fake, cfg.seed, (i, j), noise, cfg.min_matches, cfg.dtype)
        emit(_artefact(names, i, j, geo, cfg.doppelganger_score, s, producer))
        dg_pairs.append((names[i], names[j]))
        used.update((i, j))
    k, off = cfg.orig_factor, (cfg.orig_factor - 1) / 2  # pixel centres: u1 = (u + 0.5) k - 0.5
    to_orig = np.array([[k, 0, off], [0, k, off], [0, 0, 1.0]])
    orig_size = (int(round(W * cfg.orig_factor)), int(round(H * cfg.orig_factor)))
    images = {n: ImageMeta(name=n, size=(W, H), orig_size=orig_size, to_orig=to_orig, colors=col, K=K.copy())
              for n, col in zip(names, colours)}
    if store is not None:
        from mast3r_sfm_dpp.sfm.align.source import StoredArtefacts

        artefacts = StoredArtefacts(store, keys)
    return SyntheticScene(names=names, artefacts=artefacts, images=images, cam2world=c2w,
                          K=np.repeat(K[None], n_all, 0), depth=np.stack([v.depth for v in views]),
                          group=groups, doppelganger_pairs=dg_pairs, zero_match_pairs=zero_pairs)

