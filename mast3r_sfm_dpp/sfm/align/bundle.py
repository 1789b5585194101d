"""Bundle adjustment over tracks: Levenberg-Marquardt with a Schur complement on the cameras.

Unknowns (float64, normalised units): per image a world-to-camera pose ``X_cam = R X + t`` (updated as
``R <- exp([d]x) R``, ``t <- t + dt``), a log depth scale ``lam`` (the point map's scale in this image),
log focal and principal point; per track a free 3D point ``X``. Residuals per observation:

* reprojection ``(f x/z + cx - u, f y/z + cy - v) / pixel_sigma`` under a Cauchy kernel of scale
  ``loss_scale`` px (COLMAP's mapper uses a Cauchy / soft-L1 kernel too);
* optionally the point map's depth as a weak prior, ``(log z - lam - log d) / depth_sigma`` under a Cauchy
  kernel of 3 sigmas, ``d`` the (coarse-stage) depth of that pixel. Reprojection errors cannot see a depth
  error along a small-baseline chain, which is where long open sequences drift in scale and bend; the point
  maps see it, up to one scale per image (``lam``);
* Gaussian priors on log focal and principal point around their starting values.

The normal equations are reduced to the camera unknowns by the Schur complement (points are 3x3 blocks) and the
reduced system is factorised (:func:`~mast3r_sfm_dpp.sfm.align.schur.factorize`: dense Cholesky for small systems,
SuperLU with a fill-reducing symmetric ordering for large ones). Why written here and not
with Ceres: pycolmap 4.2's bundle adjuster only offers reprojection costs on a ``pycolmap.Reconstruction``,
and pyceres can add the depth prior only as a Python callback per residual; see the README (alignment) for
the measured comparison with COLMAP on the same tracks.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from mast3r_sfm_dpp.core.geometry import exp_so3, log_so3, skew
from mast3r_sfm_dpp.sfm.align.schur import BLOCK, SchurPattern, apply_rows, gram_by, solve_step, sum_by
from mast3r_sfm_dpp.sfm.align.tracks import Tracks

log = logging.getLogger(__name__)


@dataclass
class BundleOptions:
    """What the adjustment optimises and how (built from :class:`~mast3r_sfm_dpp.sfm.align.config.AlignConfig`)."""

    pixel_sigma: float = 1.0
    loss_scale: float = 2.0
    depth_sigma: float = 0.0
    """Relative depth error of the point-map depth prior; 0 disables the prior (and the per-image depth scales)."""
    depth_cells: int = 0
    """> 0: the depth prior of one image weighs as much as this many independent observations in all (its
    observations' sigmas grow by ``sqrt(count / depth_cells)``): point-map depth errors are smooth, so the many
    observations of an image do not average them out. 0: every observation counts."""
    focal_sigma: float = 0.01
    pp_sigma: float = 0.005
    intrinsics: str = "per_image"
    """'per_image', 'shared' (one focal and principal point) or 'fixed'."""
    optimize_pp: bool = True
    max_iterations: int = 30
    function_tolerance: float = 1e-6
    root: int = 0
    """Image whose pose (and depth scale) is held fixed: the gauge. Ignored when :attr:`fixed` or
    :attr:`pose_prior` give the frame."""
    fixed: tuple[int, ...] = ()
    """Images whose poses are held at their starting values (known poses)."""
    pose_prior: PosePrior | None = None
    """Known poses held by a Gaussian prior instead."""
    focal_prior: tuple[np.ndarray, np.ndarray] | None = None
    """Per image, the log focal (n,) and its std (n,) of the focal prior (e.g. from EXIF); ``None``: the starting
    focal with :attr:`focal_sigma`."""


@dataclass
class PosePrior:
    """A Gaussian prior on the poses of some images: rotation (radians, about the camera axes) and translation."""

    images: np.ndarray
    """(k,) image indices."""
    rotation: np.ndarray
    """(k, 3, 3) world-to-camera rotations."""
    translation: np.ndarray
    """(k, 3) world-to-camera translations."""
    rotation_sigma: float
    """Std (radians)."""
    translation_sigma: float
    """Std (world units)."""


@dataclass
class BundleState:
    """Cameras and points being adjusted."""

    rotation: np.ndarray
    """(n, 3, 3) world-to-camera rotations."""
    translation: np.ndarray
    """(n, 3)."""
    log_scale: np.ndarray
    """(n,) log depth scale of each image's point map."""
    log_focal: np.ndarray
    """(n,)."""
    pp: np.ndarray
    """(n, 2) principal points (px)."""
    points: np.ndarray
    """(T, 3) world points."""
    group_log_scale: np.ndarray | None = None
    """(G,) log depth scale of each depth group (one point map of one pass), when the depth prior is per group."""

    def copy(self) -> BundleState:
        return BundleState(*(None if getattr(self, k) is None else np.array(getattr(self, k))
                             for k in self.__dataclass_fields__))

    @property
    def centers(self) -> np.ndarray:
        """(n, 3) camera centres."""
        return -np.einsum("nji,nj->ni", self.rotation, self.translation)

    def camera_points(self, tracks: Tracks) -> np.ndarray:
        """(O, 3) every observation's point in its camera frame."""
        i = tracks.image
        return np.einsum("oij,oj->oi", self.rotation[i], self.points[tracks.track]) + self.translation[i]

    def reprojection_errors(self, tracks: Tracks) -> tuple[np.ndarray, np.ndarray]:
        """(O,) pixel errors and (O,) depths of every observation."""
        xc = self.camera_points(tracks)
        z = xc[:, 2]
        f = np.exp(self.log_focal)[tracks.image]
        uv = f[:, None] * xc[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None] + self.pp[tracks.image]
        return np.linalg.norm(uv - tracks.uv, axis=1), z


@dataclass
class BundleReport:
    iterations: int = 0
    cost_start: float = float("nan")
    cost_end: float = float("nan")
    seconds: float = 0.0
    history: list[float] = field(default_factory=list)


class _Linearisation:
    """Residuals, IRLS-weighted Jacobians and their normal-equation blocks at one state."""

    def __init__(self, state: BundleState, tracks: Tracks, log_depth: np.ndarray | None, opt: BundleOptions,
                 group: np.ndarray | None = None):
        i, t = tracks.image, tracks.track
        R = state.rotation[i]
        rx = apply_rows(R, state.points[t])
        xc = rx + state.translation[i]
        z = np.where(np.abs(xc[:, 2]) > 1e-9, xc[:, 2], 1e-9)
        f = np.exp(state.log_focal)[i]
        proj = xc[:, :2] / z[:, None]
        sig = opt.pixel_sigma
        e = (f[:, None] * proj + state.pp[i] - tracks.uv) / sig  # (O, 2)
        c2 = (opt.loss_scale / sig) ** 2
        s = (e**2).sum(1)
        w = 1.0 / (1.0 + s / c2)
        self.cost = float((c2 * np.log1p(s / c2)).sum()) / 2
        rows = 3 if log_depth is not None else 2
        num_obs = len(i)
        dxc = np.zeros((num_obs, rows, 3))  # d residual / d camera point
        dxc[:, 0, 0] = dxc[:, 1, 1] = f / z / sig
        dxc[:, 0, 2] = -f * xc[:, 0] / z**2 / sig
        dxc[:, 1, 2] = -f * xc[:, 1] / z**2 / sig
        r = np.zeros((num_obs, rows))
        r[:, :2] = e
        Jc = np.zeros((num_obs, rows, BLOCK))
        Jc[:, :2, 7] = f[:, None] * proj / sig
        Jc[:, 0, 8] = Jc[:, 1, 9] = 1.0 / sig
        sw = np.sqrt(w)[:, None]
        if log_depth is not None:
            scale = state.log_scale[i] if group is None else state.group_log_scale[group]
            sigma = np.full(num_obs, opt.depth_sigma)
            if opt.depth_cells > 0:
                count = np.bincount(i, minlength=len(state.rotation))[i]
                sigma *= np.sqrt(np.maximum(count / opt.depth_cells, 1.0))
            ed = (np.log(np.abs(z)) - scale - log_depth) / sigma
            cd2 = 9.0
            self.cost += float((cd2 * np.log1p(ed**2 / cd2)).sum()) / 2
            r[:, 2] = ed
            dxc[:, 2, 2] = 1.0 / z / sigma
            Jc[:, 2, 6] = -1.0 / sigma if group is None else 0.0  # group scales: solved in closed form
            sw = np.concatenate([np.repeat(sw, 2, 1), np.sqrt(1.0 / (1.0 + ed**2 / cd2))[:, None]], 1)
        else:
            sw = np.repeat(sw, 2, 1)
        Jc[:, :, 0:3] = -dxc @ skew(rx)
        Jc[:, :, 3:6] = dxc
        Jp = dxc @ R
        Jc *= sw[:, :, None]
        Jp *= sw[:, :, None]
        r *= sw
        self.residual, self.Jc = r, Jc
        # per-track point blocks, per-image diagonal blocks, gradients
        JpT, JcT = Jp.transpose(0, 2, 1), Jc.transpose(0, 2, 1)
        self.V = gram_by(t, Jp, tracks.num_tracks)
        self.gp = sum_by(t, apply_rows(JpT, r), tracks.num_tracks)
        n = len(state.rotation)
        self.U = gram_by(i, Jc, n)
        self.gc = sum_by(i, apply_rows(JcT, r), n)
        self.W = JcT @ Jp  # (O, 10, 3)


def _scale_anchor(state: BundleState, root: int) -> tuple[int, int]:
    """(image, translation axis) to hold when nothing else fixes the scale: the camera farthest from the root,
    along the axis of its own frame in which a scaling about the root moves it most (COLMAP holds one
    coordinate of a second camera likewise)."""
    c = state.centers
    far = int(np.argmax(np.linalg.norm(c - c[root], axis=1)))
    return far, int(np.argmax(np.abs(state.rotation[far] @ (c[far] - c[root]))))


def _gauge(opt: BundleOptions) -> tuple[set[int], int | None]:
    """Images whose poses are constant, and the image whose depth scale is (``None``: none)."""
    if opt.fixed:
        return set(opt.fixed), None
    if opt.pose_prior is not None and len(opt.pose_prior.images):
        return set(), None
    return {opt.root}, opt.root


def _reduced_map(n: int, opt: BundleOptions, depth_prior: bool, anchor: tuple[int, int] | None) -> sp.csr_matrix:
    """(10n, P) map from the free (reduced) unknowns to the full per-image ones."""
    rows, cols, p = [], [], 0
    constant, scale_root = _gauge(opt)
    for img in range(n):
        for k in range(6):
            if img not in constant and (img, k - 3) != anchor:
                rows.append(img * BLOCK + k)
                cols.append(p)
                p += 1
        if depth_prior and img != scale_root:
            rows.append(img * BLOCK + 6)
            cols.append(p)
            p += 1
    intrinsic = [7] + ([8, 9] if opt.optimize_pp else [])
    if opt.intrinsics == "per_image":
        for img in range(n):
            for k in intrinsic:
                rows.append(img * BLOCK + k)
                cols.append(p)
                p += 1
    elif opt.intrinsics == "shared":
        for k in intrinsic:
            rows += [img * BLOCK + k for img in range(n)]
            cols += [p] * n
            p += 1
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(BLOCK * n, p))


def _prior(state: BundleState, init: BundleState, A: sp.csr_matrix, opt: BundleOptions, sizes: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Diagonal Hessian, gradient (in reduced unknowns) and cost of the intrinsics priors."""
    n = len(state.rotation)
    h, g = np.zeros(BLOCK * n), np.zeros(BLOCK * n)
    center, sigma = opt.focal_prior or (init.log_focal, np.full(n, opt.focal_sigma))
    df = state.log_focal - center
    h[7::BLOCK] = 1.0 / sigma**2
    g[7::BLOCK] = df / sigma**2
    cost = float((df**2 / sigma**2).sum())
    for k in range(2):
        sigma = opt.pp_sigma * sizes[:, k]
        d = state.pp[:, k] - init.pp[:, k]
        h[8 + k::BLOCK], g[8 + k::BLOCK] = 1.0 / sigma**2, d / sigma**2
        cost += float((d**2 / sigma**2).sum())
    if opt.intrinsics == "shared":  # one prior, not n
        h, g, cost = h / n, g / n, cost / n
    pp = opt.pose_prior
    if pp is not None and len(pp.images):
        # R = exp(phi) R_prior: phi is the rotation step's coordinate; t directly
        phi = log_so3(state.rotation[pp.images] @ pp.rotation.transpose(0, 2, 1))
        dt = state.translation[pp.images] - pp.translation
        for k in range(3):
            h[pp.images * BLOCK + k] += 1.0 / pp.rotation_sigma**2
            g[pp.images * BLOCK + k] += phi[:, k] / pp.rotation_sigma**2
            h[pp.images * BLOCK + 3 + k] += 1.0 / pp.translation_sigma**2
            g[pp.images * BLOCK + 3 + k] += dt[:, k] / pp.translation_sigma**2
        cost += float((phi**2).sum() / pp.rotation_sigma**2 + (dt**2).sum() / pp.translation_sigma**2)
    return A.T @ h, A.T @ g, cost / 2


def group_scales(state: BundleState, tracks: Tracks, log_depth: np.ndarray, group: np.ndarray,
                 num_groups: int) -> np.ndarray:
    """(G,) the median of ``log z - log d`` over each group's observations: the depth scale that minimises a
    group's robust depth residuals (0 for a group without observations)."""
    ratio = np.log(np.clip(np.abs(state.camera_points(tracks)[:, 2]), 1e-12, None)) - log_depth
    order = np.lexsort((ratio, group))
    g, r = group[order], ratio[order]
    starts = np.searchsorted(g, np.arange(num_groups))
    counts = np.bincount(g, minlength=num_groups)
    out = np.zeros(num_groups)
    has = counts > 0
    mid = starts[has] + (counts[has] - 1) // 2
    out[has] = (r[mid] + r[starts[has] + counts[has] // 2]) / 2
    return out


def _apply(state: BundleState, dc: np.ndarray, dp: np.ndarray) -> BundleState:
    new = state.copy()
    new.rotation = exp_so3(dc[:, 0:3]) @ state.rotation
    new.translation = state.translation + dc[:, 3:6]
    new.log_scale = state.log_scale + dc[:, 6]
    new.log_focal = state.log_focal + dc[:, 7]
    new.pp = state.pp + dc[:, 8:10]
    new.points = state.points + dp
    return new


def adjust(state: BundleState, tracks: Tracks, log_depth: np.ndarray | None, sizes: np.ndarray,
           opt: BundleOptions, depth_group: np.ndarray | None = None) -> tuple[BundleState, BundleReport]:
    """Minimise the robust cost (module docstring) from ``state``; returns the best state and a report.

    ``log_depth`` (O,): the log point-map depth of every observation (``None``, or ``opt.depth_sigma == 0``:
    no depth prior); ``sizes`` (n, 2): image (W, H). ``depth_group`` (O,): the point map each observation's depth
    comes from, when the maps of one image have scales of their own (one per pair and pass, as MASt3R's): each
    group then gets its own depth scale, re-estimated in closed form at every step, instead of one per image.
    """
    t0 = time.perf_counter()
    depth = log_depth if opt.depth_sigma > 0 else None
    group = depth_group if depth is not None else None
    num_groups = int(group.max()) + 1 if group is not None and len(group) else 0
    n = len(state.rotation)
    constant, _ = _gauge(opt)
    per_image_scale = depth is not None and group is None
    needs_anchor = not per_image_scale and n >= 2 and len(constant) < 2 and opt.pose_prior is None
    anchor = _scale_anchor(state, next(iter(constant), opt.root)) if needs_anchor else None
    A = _reduced_map(n, opt, per_image_scale, anchor)
    pattern = SchurPattern(tracks, n)
    init = state.copy()

    def total(s: BundleState) -> tuple[_Linearisation, float, np.ndarray, np.ndarray]:
        if group is not None:
            s.group_log_scale = group_scales(s, tracks, depth, group, num_groups)
        lin = _Linearisation(s, tracks, depth, opt, group)
        h, g, c = _prior(s, init, A, opt, sizes)
        return lin, lin.cost + c, h, g

    lin, cost, ph, pg = total(state)
    report = BundleReport(cost_start=cost, history=[cost])
    mu = 1e-4
    for it in range(opt.max_iterations):
        step = solve_step(lin, pattern, tracks, A, ph, pg, mu)
        if step is None:
            mu *= 10
            continue
        cand = _apply(state, *step)
        c_lin, c_cost, c_ph, c_pg = total(cand)
        if c_cost < cost:
            decrease = (cost - c_cost) / max(cost, 1e-300)
            state, lin, cost, ph, pg = cand, c_lin, c_cost, c_ph, c_pg
            mu = max(mu / 3, 1e-9)
            report.history.append(cost)
            report.iterations = it + 1
            if decrease < opt.function_tolerance:
                break
        else:
            mu *= 4
            if mu > 1e8:
                break
    report.cost_end, report.seconds = cost, time.perf_counter() - t0
    return state, report
