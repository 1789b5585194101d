"""Pairs of the synthetic scenes: matches, the two decoder passes, the pair graph, doppelganger edges, artefacts.

Matches are the stride-``s`` grids of each image projected into the other (both directions), perturbed by
Gaussian pixel noise and rounded, then a fraction is replaced by uniformly random pixels with the same
confidence distribution; match confidences are ``1 + exp(N(0, 0.5))``. Pairs with fewer than ``min_matches``
overlapping grid points are not produced. ``graph='retrieval-Na-k'`` builds the retrieval graph of
:func:`~mast3r_sfm_dpp.sfm.scene_graph.graphs.make_pairs` on a similarity computed from the true overlaps plus
Gaussian noise (``retrieval_noise``).

Doppelganger edges: pairs (i, j) not in the graph whose partner map and matches are produced as if camera j
stood at ``G @ cam2world_j``, with ``G`` a rotation by a multiple of 90 degrees about the vertical axis.
That is a symmetry of the room (a moved copy of it), so the false pair is geometrically self-consistent
(j really does see a room like that), exactly what a doppelganger is; a mirrored copy is not generated (a
mirror is no rigid motion, no camera pose sees it).
"""
from __future__ import annotations

import hashlib

import numpy as np

from mast3r_sfm_dpp.core.geometry import pixel_grid, rotation_about_axis, transform_points
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs, parse_graph
from mast3r_sfm_dpp.testing.config import SyntheticConfig
from mast3r_sfm_dpp.testing.noise import NoisePreset, confidence, depth_noise, rigid_error
from mast3r_sfm_dpp.testing.room import View, overlap_matrix


def grid_matches(a: View, b: View, rng: np.random.Generator, px: float) -> np.ndarray:
    """(M, 4) ``(xa, ya, xb, yb)``: a's grid projected into b, with pixel noise and rounding."""
    xy = a.grid.reshape(-1, 2)
    uv, z = b.project(a.world(xy))
    uv = np.rint(uv + rng.normal(0, px, uv.shape)) if px > 0 else np.rint(uv)
    H, W = b.depth.shape
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    return np.concatenate([xy[ok], uv[ok].astype(np.int64)], 1)


def _pass(a: View, b: View, rng: np.random.Generator, noise: NoisePreset) -> tuple[np.ndarray, ...]:
    """One decoder pass a->b: (X_aa, C_aa, X_ba, C_ba) as a network would predict them."""
    H, W = a.depth.shape
    scale = np.exp(rng.normal(0, noise.scale_sigma))
    x_aa = a.points_cam(pixel_grid(H, W)) * depth_noise(rng, (H, W), noise)[..., None]
    x_ba = transform_points(np.linalg.inv(a.c2w), b.world(b.grid))
    x_ba = x_ba * depth_noise(rng, b.grid.shape[:2], noise)[..., None]
    rot, trans = rigid_error(rng, noise, float(np.median(a.depth)))
    x_ba = x_ba @ rot.T + trans
    return scale * x_aa, confidence(rng, (H, W)), scale * x_ba, confidence(rng, b.grid.shape[:2])


def pair_geometry(a: View, b: View, seed: int, ids: tuple[int, int], noise: NoisePreset, min_matches: int,
                   dtype: str, zero_matches: bool = False) -> dict[str, np.ndarray] | None:
    """Geometry arrays of the pair (a, b), or ``None`` if they overlap too little."""
    rng = np.random.default_rng([seed, 1, *ids])
    m = np.concatenate([grid_matches(a, b, rng, noise.match_px),
                        grid_matches(b, a, rng, noise.match_px)[:, [2, 3, 0, 1]]])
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


def graph_pairs(cfg: SyntheticConfig, views: list[View]) -> list[tuple[int, int]]:
    """The pairs of one component of ``n_images`` views (retrieval graphs: on noisy true overlaps)."""
    n = len(views)
    if parse_graph(cfg.graph)[0] != "retrieval":
        return make_pairs(n, cfg.graph)
    ov = overlap_matrix(views)
    sim = (ov + ov.T) / 2
    noise = np.random.default_rng([cfg.seed, 3]).normal(0, cfg.retrieval_noise, sim.shape)
    sim = np.clip(sim + (noise + noise.T) / 2, 0.0, 1.0)
    np.fill_diagonal(sim, 1.0)
    return make_pairs(n, cfg.graph, sim=sim, seed=cfg.seed)


def doppelganger_candidates(views: list[View], groups: np.ndarray, graph: set[tuple[int, int]],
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
                fake = View(G @ views[j].c2w, views[j].K, views[j].depth, views[j].grid)
                n = len(grid_matches(views[i], fake, rng, 0.0)) + len(grid_matches(fake, views[i], rng, 0.0))
                if best is None or n > best[3]:
                    best = (i, j, G, n)
            if best[3] >= 4 * min_matches:
                out.append(best)
    return sorted(out, key=lambda c: (-c[3], c[0], c[1]))


def pair_artefact(names: list[str], i: int, j: int, geometry: dict, score: float, stride: int,
                  producer: dict) -> PairArtefact:
    """The artefact of pair (i, j): its geometry arrays, all four probabilities equal to ``score``."""
    h, w = geometry["conf_ii"].shape
    hj, wj = geometry["conf_jj"].shape
    return PairArtefact(image_i=names[i], image_j=names[j], hash_i=_name_hash(names[i]), hash_j=_name_hash(names[j]),
                        shape_i=(h, w), shape_j=(hj, wj), probs=np.full(4, score, np.float32), score=score,
                        branch="max" if score >= 0.5 else "min", geometry=geometry, partner_stride=stride,
                        producer=producer)


def _name_hash(name: str) -> str:
    return hashlib.sha256(f"synthetic|{name}".encode()).hexdigest()
