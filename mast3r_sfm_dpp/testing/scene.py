"""The synthetic scene generator's entry point: :func:`make_scene` and the :class:`SyntheticScene` it returns.

Every random draw comes from a generator seeded by ``(seed, what, i, j)``, so adding or removing a pair
never changes the others (a scene with injected doppelgangers shares its true pairs bit for bit with the
clean scene). With small images (e.g. 96x72) a thousand cameras take seconds to generate;
``make_scene(cfg, store=...)`` writes each pair to an artefact store as it is made and returns the artefacts
as a lazily loaded sequence, so memory stays bounded.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from mast3r_sfm_dpp.core.geometry import intrinsics_matrix, pixel_grid
from mast3r_sfm_dpp.core.types import AlignedComponent
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.align.metrics import pose_metrics
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact, pair_key
from mast3r_sfm_dpp.testing.cameras import camera_poses, look_at
from mast3r_sfm_dpp.testing.config import BASE_FOCAL, SyntheticConfig
from mast3r_sfm_dpp.testing.noise import PRESETS, NoisePreset
from mast3r_sfm_dpp.testing.pairs import doppelganger_candidates, graph_pairs, pair_artefact, pair_geometry
from mast3r_sfm_dpp.testing.room import View, render, texture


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
    c2w, groups = camera_poses(cfg, np.random.default_rng([cfg.seed, 0]))
    c2w[:, :3, 3] *= cfg.scale
    if cfg.isolated_image:
        lonely = look_at(np.array([0.0, 0, -cfg.scale]), np.array([0.0, 0, -6.0 * cfg.scale]), 0.0)
        c2w = np.concatenate([c2w, lonely[None]])
        groups = np.append(groups, -1)
    n_all = len(c2w)
    names = [f"img_{k:03d}.png" for k in range(n_all)]
    views, colours = [], []
    for pose in c2w:
        depth, hits = render(pose, K, pixel_grid(H, W), half)
        views.append(View(pose, K, depth, pixel_grid(H, W, s)))
        colours.append(texture(hits / cfg.scale, half / cfg.scale))
    pairs = [(g0 + a, g0 + b) for g in range(cfg.components)
             for g0 in [int(np.flatnonzero(groups == g)[0])]
             for a, b in graph_pairs(cfg, views[g0:g0 + cfg.n_images])]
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
        geo = pair_geometry(views[i], views[j], cfg.seed, (i, j), noise, cfg.min_matches, cfg.dtype)
        if geo is not None:
            emit(pair_artefact(names, i, j, geo, cfg.true_score, s, producer))
    if cfg.zero_match_pair:
        i, j = 0, max(j for j in range(1, cfg.n_images) if (0, j) not in pairs)
        geo = pair_geometry(views[i], views[j], cfg.seed, (i, j), noise, 0, cfg.dtype, zero_matches=True)
        emit(pair_artefact(names, i, j, geo, cfg.true_score, s, producer))
        zero_pairs.append((names[i], names[j]))
    used: set[int] = set()
    candidates = doppelganger_candidates(views, groups, set(pairs), cfg.min_matches) if cfg.doppelgangers else []
    for i, j, G, _ in candidates:
        if len(dg_pairs) == cfg.doppelgangers:
            break
        if i in used or j in used:
            continue
        fake = View(G @ views[j].c2w, K, views[j].depth, views[j].grid)
        geo = pair_geometry(views[i], fake, cfg.seed, (i, j), noise, cfg.min_matches, cfg.dtype)
        emit(pair_artefact(names, i, j, geo, cfg.doppelganger_score, s, producer))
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
