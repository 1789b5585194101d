"""Comparing the reconstructions of two back ends of the same pairs (the ``backends`` section of report.json).

Per back end: components, registered images, sparse points and the mean reprojection error in original
pixels, computed the same way for both (observation-weighted over the exported COLMAP model of each
component, :func:`mast3r_sfm_dpp.sfm.export.colmap_model.component_to_model`). Agreement: the largest
components' common images, their camera centres related by the least-squares Sim(3) (second onto
first), residuals reported in the first back end's units and relative to its camera spread (median
distance of its centres to their mean).
"""
from __future__ import annotations

import numpy as np

from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.geo.sim3 import DegenerateConfiguration, fit_sim3
from mast3r_sfm_dpp.sfm.export.colmap_model import component_to_model


def reprojection_error(recon: Reconstruction) -> float | None:
    """Mean reprojection error (original pixels) over every observation of every component."""
    total, count = 0.0, 0
    for comp in recon.components:
        for point in component_to_model(comp).points3D.values():
            n = len(point.image_ids)
            total += float(point.error) * n
            count += n
    return total / count if count else None


def summary(recon: Reconstruction) -> dict:
    """Sizes and reprojection error of one reconstruction."""
    return {"components": len(recon.components), "registered": sum(len(c.images) for c in recon.components),
            "component_sizes": [len(c.images) for c in recon.components],
            "sparse_points": int(sum(len(c.sparse.xyz) for c in recon.components)),
            "mean_reprojection_error_px": reprojection_error(recon)}


def centre_agreement(first: Reconstruction, second: Reconstruction) -> dict:
    """Camera centres of the largest components after the Sim(3) that maps the second onto the first."""
    if not first.components or not second.components:
        return {"common_images": 0, "reason": "a back end has no component"}
    a = {im.name: im.center for im in first.components[0].images}
    b = {im.name: im.center for im in second.components[0].images}
    common = sorted(set(a) & set(b))
    out: dict = {"common_images": len(common)}
    try:
        src, dst = np.array([b[n] for n in common]).reshape(-1, 3), np.array([a[n] for n in common]).reshape(-1, 3)
        sim = fit_sim3(src, dst)
    except DegenerateConfiguration as exc:
        out["reason"] = str(exc)
        return out
    residual = np.linalg.norm(sim.apply(src) - dst, axis=1)
    spread = float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1)))
    out.update({"sim3_scale": float(sim.scale), "rms": float(np.sqrt(np.mean(residual ** 2))),
                "median": float(np.median(residual)), "max": float(residual.max()), "spread": spread,
                "rms_relative": float(np.sqrt(np.mean(residual ** 2)) / spread) if spread > 0 else None,
                "residuals": {n: float(r) for n, r in zip(common, residual)}})
    return out


def compare_backends(results: dict[str, Reconstruction]) -> dict:
    """``{"<name>": summary, ..., "centre_agreement": ...}`` for two named reconstructions (first = reference)."""
    (name_a, a), (name_b, b) = results.items()
    return {name_a: summary(a), name_b: summary(b),
            "centre_agreement": {"reference": name_a, "aligned": name_b, **centre_agreement(a, b)}}
