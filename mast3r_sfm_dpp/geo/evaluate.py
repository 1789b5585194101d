"""Geotag evaluation of reconstructions (Doppelgangers++ §3.3): GPS -> ENU, Sim(3) RANSAC, inlier ratios.

A correct reconstruction places its cameras where their geotags say, up to a similarity transform; a
folded one (a doppelganger merged two distinct surfaces) cannot be aligned as a whole. Per component
``i`` we fit ``geotag_enu ~= s R c + t`` (``c`` the camera centres) with RANSAC over Sim(3) and count

* ``T_i``: images **registered in component i that have a geotag** (matched by name, see
  :func:`match_geotags`);
* ``I_i``: those among them whose aligned centre lies within ``threshold`` metres (3D distance in the
  local ENU frame) of its geotag after the final refit.

The weighted inlier ratio is ``IR = sum_i I_i / sum_i T_i`` over the **evaluated** components.
What counts, exactly:

* Geotagged images that are not registered in any component are not counted (neither in ``I`` nor in
  ``T``); they are listed under ``unregistered_geotagged`` in the report. Completeness is a separate
  measure (registered images), IR measures correctness of what was registered.
* A component with fewer than 3 geotagged images, or whose geotags or camera centres are collinear,
  cannot fix a similarity: it is reported as not evaluated (with the reason) and left out of both sums.
  If no component can be evaluated the evaluation is an error.
* The same threshold must be used for every method compared on a scene (as in the paper); the default
  of :attr:`Sim3RansacConfig.threshold` suits consumer GPS (typically 5-10 m error in the open).

Geodesy: WGS84 ellipsoid (NIMA TR8350.2); ENU = local east/north/up tangent frame at a reference point
(the geodetic position of the mean ECEF of all geotags), metres.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.jsonsafe import write_json
from mast3r_sfm_dpp.geo.geodesy import geodetic_to_enu, reference_point
from mast3r_sfm_dpp.geo.geotags import match_geotags
from mast3r_sfm_dpp.geo.sim3 import (
    DegenerateConfiguration,
    Sim3,
    Sim3RansacConfig,
    ransac_sim3,
)
from mast3r_sfm_dpp.sfm.export.colmap_model import (
    ColmapModel,
    read_model,
)
from mast3r_sfm_dpp.sfm.export.models import find_models
from mast3r_sfm_dpp.sfm.layout import GEO_EVAL

log = logging.getLogger(__name__)

WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""


REPORT_JSON = Path(GEO_EVAL).name
"""File name of the JSON report (``OUT/geo/geo_eval.json`` for a ``run`` output folder)."""
REPORT_PNG = Path(GEO_EVAL).with_suffix(".png").name
"""File name of the top-view picture."""


# ---------------------------------------------------------------------------------------------- evaluation
@dataclass
class ComponentGeoResult:
    """Geo evaluation of one component."""

    label: str
    num_images: int
    """Registered images."""
    num_geotagged: int
    """T_i: registered images with a geotag."""
    num_inliers: int
    """I_i (0 when not evaluated)."""
    evaluated: bool
    reason: str = ""
    """Why the component was not evaluated."""
    transform: Sim3 | None = None
    hypotheses: int = 0
    cameras: list[dict] = field(default_factory=list)
    """Per geotagged image: name, geotag_enu, aligned_enu (camera centre after the Sim(3)), residual_m, inlier."""

    @property
    def inlier_ratio(self) -> float | None:
        return self.num_inliers / self.num_geotagged if self.evaluated else None


@dataclass
class GeoEvaluation:
    """Geo evaluation of a reconstruction (all components)."""

    components: list[ComponentGeoResult]
    threshold: float
    reference_lla: np.ndarray
    """(3,) ENU origin (lat, lon, alt)."""
    num_geotags: int
    unregistered_geotagged: list[str]

    @property
    def weighted_inlier_ratio(self) -> float:
        """IR = sum I_i / sum T_i over evaluated components."""
        evaluated = [c for c in self.components if c.evaluated]
        return sum(c.num_inliers for c in evaluated) / sum(c.num_geotagged for c in evaluated)

    def to_json(self) -> dict:
        evaluated = [c for c in self.components if c.evaluated]
        return {
            "weighted_inlier_ratio": self.weighted_inlier_ratio,
            "num_inliers": sum(c.num_inliers for c in evaluated),
            "num_geotagged_registered": sum(c.num_geotagged for c in evaluated),
            "threshold_m": self.threshold,
            "reference_lla": [float(v) for v in self.reference_lla],
            "num_geotags": self.num_geotags,
            "unregistered_geotagged": self.unregistered_geotagged,
            "components": [{
                "label": c.label, "num_images": c.num_images, "num_geotagged": c.num_geotagged,
                "num_inliers": c.num_inliers, "inlier_ratio": c.inlier_ratio, "evaluated": c.evaluated,
                "reason": c.reason, "transform": c.transform.to_json() if c.transform else None,
                "hypotheses": c.hypotheses, "cameras": c.cameras,
            } for c in self.components],
        }


def evaluate_geo(models: list[tuple[str, ColmapModel]], geotags: dict[str, np.ndarray],
                 config: Sim3RansacConfig | None = None) -> GeoEvaluation:
    """Sim(3)-RANSAC-align each model's camera centres to the geotags (ENU) and count inliers (module doc)."""
    config = config or Sim3RansacConfig()
    keys = list(geotags)
    ref = reference_point(np.array([geotags[k] for k in keys]))
    enu = dict(zip(keys, geodetic_to_enu(np.array([geotags[k] for k in keys]), ref)))
    registered: set[str] = set()
    results = []
    for label, model in models:
        images = sorted(model.images.values(), key=lambda im: im.image_id)
        matched = match_geotags([im.name for im in images], geotags)
        registered.update(matched.values())
        tagged = [im for im in images if im.name in matched]
        result = ComponentGeoResult(label, len(images), len(tagged), 0, False)
        results.append(result)
        if len(tagged) < 3:
            result.reason = f"{len(tagged)} geotagged image(s); a similarity needs 3"
            continue
        centers = np.array([im.center for im in tagged])
        targets = np.array([enu[matched[im.name]] for im in tagged])
        try:
            fit = ransac_sim3(centers, targets, config)
        except DegenerateConfiguration as exc:
            result.reason = str(exc)
            continue
        aligned = fit.transform.apply(centers)
        result.evaluated, result.num_inliers = True, int(fit.inliers.sum())
        result.transform, result.hypotheses = fit.transform, fit.hypotheses
        result.cameras = [{"name": im.name, "geotag_enu": targets[k].tolist(), "aligned_enu": aligned[k].tolist(),
                           "residual_m": float(fit.residuals[k]), "inlier": bool(fit.inliers[k])}
                          for k, im in enumerate(tagged)]
        log.info("component %s: %d/%d geotagged cameras within %.3g m (IR %.3f)", label, result.num_inliers,
                 result.num_geotagged, config.threshold, result.inlier_ratio)
    if not any(r.evaluated for r in results):
        reasons = "; ".join(f"{r.label}: {r.reason}" for r in results) or "no components"
        raise DegenerateConfiguration(f"no component can be geo-evaluated ({reasons})")
    unregistered = sorted(set(keys) - registered)
    return GeoEvaluation(results, config.threshold, ref, len(keys), unregistered)


def write_geo_report(evaluation: GeoEvaluation, out_dir: str | Path, max_panels: int = 6) -> tuple[Path, Path]:
    """Write :data:`REPORT_JSON` and :data:`REPORT_PNG` (top view per evaluated component) into ``out_dir``."""
    out_dir = Path(out_dir)
    json_path, png_path = out_dir / REPORT_JSON, out_dir / REPORT_PNG
    write_json(json_path, evaluation.to_json())
    figure = _plot(evaluation, max_panels)
    atomic_write_bytes(png_path, lambda f: figure.savefig(f, format="png", dpi=110))
    return json_path, png_path


def _plot(evaluation: GeoEvaluation, max_panels: int):
    from matplotlib.figure import Figure

    shown = [c for c in evaluation.components if c.evaluated][:max_panels]
    cols = min(3, len(shown))
    rows = math.ceil(len(shown) / cols)
    fig = Figure(figsize=(4.6 * cols, 4.4 * rows + 0.4), layout="constrained")
    fig.suptitle(f"weighted inlier ratio {evaluation.weighted_inlier_ratio:.3f} "
                 f"(threshold {evaluation.threshold:g} m; top view, ENU metres)")
    for k, comp in enumerate(shown):
        ax = fig.add_subplot(rows, cols, k + 1)
        geo = np.array([c["geotag_enu"] for c in comp.cameras])
        cam = np.array([c["aligned_enu"] for c in comp.cameras])
        inl = np.array([c["inlier"] for c in comp.cameras])
        for g, c in zip(geo, cam):
            ax.plot([g[0], c[0]], [g[1], c[1]], color="0.6", lw=0.8, zorder=1)
        ax.scatter(geo[:, 0], geo[:, 1], marker="x", color="k", s=28, label="geotag", zorder=2)
        ax.scatter(cam[inl, 0], cam[inl, 1], color="tab:green", s=22, label="camera (inlier)", zorder=3)
        ax.scatter(cam[~inl, 0], cam[~inl, 1], color="tab:red", s=22, label="camera (outlier)", zorder=3)
        ax.set_title(f"{comp.label}: {comp.num_inliers}/{comp.num_geotagged} inliers", fontsize=10)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=8, loc="best")
    return fig


def geo_eval(recon: str | Path, geotags: dict[str, np.ndarray], out_dir: str | Path,
             config: Sim3RansacConfig | None = None) -> GeoEvaluation:
    """Evaluate every model of ``recon`` (see :func:`find_models`) against ``geotags``; write the report."""
    models = [(label, read_model(path)) for label, path in find_models(recon)]
    evaluation = evaluate_geo(models, geotags, config)
    json_path, _ = write_geo_report(evaluation, out_dir)
    log.info("weighted inlier ratio %.3f over %d component(s) -> %s", evaluation.weighted_inlier_ratio,
             sum(c.evaluated for c in evaluation.components), json_path)
    return evaluation
