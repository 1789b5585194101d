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

import csv
import json
import logging
import math
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.align.geometry import umeyama
from mast3r_sfm_dpp.errors import UserError
from mast3r_sfm_dpp.export.colmap_model import ColmapModel, detect_format, read_model
from mast3r_sfm_dpp.export.layout import GEO_EVAL, OutputLayout
from mast3r_sfm_dpp.pairwise.artefact import atomic_write_bytes

log = logging.getLogger(__name__)

WGS84_A = 6378137.0
"""WGS84 semi-major axis (m)."""
WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""First eccentricity squared."""


REPORT_JSON = Path(GEO_EVAL).name
"""File name of the JSON report (``OUT/geo/geo_eval.json`` for a ``run`` output folder)."""
REPORT_PNG = Path(GEO_EVAL).with_suffix(".png").name
"""File name of the top-view picture."""


class DegenerateConfiguration(UserError):
    """Too few or collinear points: a similarity transform is not determined."""


# ---------------------------------------------------------------------------------------------- geodesy
def geodetic_to_ecef(lla: np.ndarray) -> np.ndarray:
    """(N, 3) ECEF metres of (N, 3) WGS84 ``(lat_deg, lon_deg, alt_m)`` (ellipsoidal height)."""
    lla = np.asarray(lla, np.float64).reshape(-1, 3)
    lat, lon, h = np.radians(lla[:, 0]), np.radians(lla[:, 1]), lla[:, 2]
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + h) * np.cos(lat) * np.cos(lon),
                     (n + h) * np.cos(lat) * np.sin(lon),
                     (n * (1.0 - WGS84_E2) + h) * np.sin(lat)], -1)


def ecef_to_geodetic(xyz: np.ndarray, iterations: int = 6) -> np.ndarray:
    """(N, 3) WGS84 ``(lat_deg, lon_deg, alt_m)`` of (N, 3) ECEF metres (fixed-point on latitude).

    Six iterations reach well below a millimetre for any point from the Earth's centre region to orbit;
    the height formula is stable at the poles.
    """
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    x, y, z = xyz.T
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(iterations):
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p * np.cos(lat) + z * np.sin(lat) - WGS84_A * np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    h = p * np.cos(lat) + z * np.sin(lat) - WGS84_A * np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([np.degrees(lat), np.degrees(lon), h], -1)


def enu_rotation(ref_lla: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose rows are the east, north, up unit vectors (ECEF) at ``ref_lla`` (3,)."""
    lat, lon = np.radians(ref_lla[0]), np.radians(ref_lla[1])
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


def geodetic_to_enu(lla: np.ndarray, ref_lla: np.ndarray) -> np.ndarray:
    """(N, 3) local east/north/up metres of (N, 3) ``(lat, lon, alt)`` around ``ref_lla`` (3,)."""
    ref_lla = np.asarray(ref_lla, np.float64)
    return (geodetic_to_ecef(lla) - geodetic_to_ecef(ref_lla)) @ enu_rotation(ref_lla).T


def enu_to_geodetic(enu: np.ndarray, ref_lla: np.ndarray) -> np.ndarray:
    """(N, 3) ``(lat, lon, alt)`` of (N, 3) ENU metres around ``ref_lla`` (3,); inverse of :func:`geodetic_to_enu`."""
    ref_lla = np.asarray(ref_lla, np.float64)
    ecef = np.asarray(enu, np.float64).reshape(-1, 3) @ enu_rotation(ref_lla) + geodetic_to_ecef(ref_lla)
    return ecef_to_geodetic(ecef)


def reference_point(lla: np.ndarray) -> np.ndarray:
    """(3,) ``(lat, lon, alt)`` of the mean ECEF position of (N, 3) geodetic points (ENU origin)."""
    return ecef_to_geodetic(geodetic_to_ecef(lla).mean(0))[0]


# ---------------------------------------------------------------------------------------------- Sim(3)
@dataclass
class Sim3:
    """Similarity ``x -> scale * rotation @ x + translation``."""

    scale: float
    rotation: np.ndarray
    """(3, 3) proper rotation."""
    translation: np.ndarray
    """(3,)"""

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) transformed points of (N, 3) ``x``."""
        return self.scale * np.asarray(x, np.float64) @ self.rotation.T + self.translation

    def to_json(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(),
                "translation": self.translation.tolist()}


# Relative size of the second singular value of the centred points under which they count as collinear.
_COLLINEAR_TOL = 1e-6


def _collinear(x: np.ndarray) -> bool:
    """Whether the (N, 3) points are (numerically) collinear or coincident."""
    sv = np.linalg.svd(x - x.mean(0), compute_uv=False)
    return bool(sv[1] <= _COLLINEAR_TOL * max(sv[0], 1e-300))


def fit_sim3(src: np.ndarray, dst: np.ndarray) -> Sim3:
    """Least-squares Sim(3) with ``dst ~= s R src + t`` for (N, 3) correspondences (N >= 3, not collinear)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    _check_configuration(src, dst)
    return Sim3(*umeyama(src, dst))


def _check_configuration(src: np.ndarray, dst: np.ndarray) -> None:
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"need two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise DegenerateConfiguration(f"a similarity transform needs at least 3 correspondences, got {len(src)}")
    for what, pts in (("source", src), ("target", dst)):
        if _collinear(pts):
            raise DegenerateConfiguration(f"the {len(pts)} {what} points are collinear: a similarity transform "
                                          "is not determined (rotation about their line is free)")


@dataclass
class Sim3RansacConfig:
    """RANSAC over Sim(3) with the 3-point Umeyama minimal solver."""

    threshold: float = 10.0
    """Inlier distance in target units (metres for geotags). 10 m: about twice the typical error of
    consumer GPS in the open; use the same value for every method compared on a scene."""
    confidence: float = 0.999
    """Stop once a better hypothesis is this unlikely: ``n_iter = log(1 - conf) / log(1 - w**3)``."""
    max_iterations: int = 10_000
    """Cap on the number of hypotheses; when there are at most this many distinct triples, all are tried
    (deterministic and exhaustive)."""
    seed: int = 0
    """Seed of the triple sampler."""
    refine_rounds: int = 10
    """At most this many rounds of refit-on-inliers / re-classification after the best hypothesis."""


@dataclass
class Sim3RansacResult:
    """Outcome of :func:`ransac_sim3`."""

    transform: Sim3
    """Final similarity, refitted on the inliers."""
    inliers: np.ndarray
    """(N,) bool, residual < threshold under ``transform``."""
    residuals: np.ndarray
    """(N,) distances ``|s R src + t - dst|``."""
    hypotheses: int
    """Number of minimal-sample hypotheses evaluated."""

    @property
    def inlier_ratio(self) -> float:
        return float(self.inliers.mean())


def _required_iterations(inlier_fraction: float, confidence: float) -> float:
    if inlier_fraction >= 1.0:
        return 0.0
    if inlier_fraction <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - inlier_fraction ** 3)


def ransac_sim3(src: np.ndarray, dst: np.ndarray, config: Sim3RansacConfig | None = None) -> Sim3RansacResult:
    """Robust ``dst ~= s R src + t`` for (N, 3) correspondences with gross outliers.

    Hypotheses from non-degenerate triples (all triples when there are few enough, else seeded random
    ones with the adaptive stopping rule of :class:`Sim3RansacConfig`), scored by inlier
    count (ties: smaller summed inlier residual), then refitted on the inliers until the set is stable.
    Raises :class:`DegenerateConfiguration` for fewer than 3 points or collinear points.
    """
    config = config or Sim3RansacConfig()
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    _check_configuration(src, dst)
    if config.max_iterations < 1:
        raise ValueError("max_iterations must be >= 1")
    n = len(src)
    rng = np.random.default_rng(config.seed)
    exhaustive = math.comb(n, 3) <= config.max_iterations
    all_triples = np.array(list(combinations(range(n), 3))) if exhaustive else None

    best, best_count, best_cost = None, -1, math.inf
    total = len(all_triples) if exhaustive else config.max_iterations
    needed, done = total, 0
    while done < min(needed, total):
        idx = all_triples[done] if exhaustive else rng.choice(n, 3, replace=False)
        done += 1
        if _collinear(src[idx]) or _collinear(dst[idx]):
            continue
        hypothesis = Sim3(*umeyama(src[idx], dst[idx]))
        res = np.linalg.norm(hypothesis.apply(src) - dst, axis=1)
        inl = res < config.threshold
        count, cost = int(inl.sum()), float(res[inl].sum())
        if count > best_count or (count == best_count and cost < best_cost):
            best, best_count, best_cost = hypothesis, count, cost
            if not exhaustive:
                needed = _required_iterations(best_count / n, config.confidence)
    if best is None:
        raise DegenerateConfiguration(f"all {done} sampled triples of the {n} points are collinear")
    transform, inliers, residuals = _refine(src, dst, best, config)
    return Sim3RansacResult(transform, inliers, residuals, done)


def _refine(src: np.ndarray, dst: np.ndarray, hypothesis: Sim3,
            config: Sim3RansacConfig) -> tuple[Sim3, np.ndarray, np.ndarray]:
    """Refit on inliers while that keeps or grows the inlier set (and the set changes)."""
    residuals = np.linalg.norm(hypothesis.apply(src) - dst, axis=1)
    inliers, transform = residuals < config.threshold, hypothesis
    for _ in range(config.refine_rounds):
        if inliers.sum() < 3 or _collinear(src[inliers]) or _collinear(dst[inliers]):
            break
        candidate = Sim3(*umeyama(src[inliers], dst[inliers]))
        cand_res = np.linalg.norm(candidate.apply(src) - dst, axis=1)
        cand_inl = cand_res < config.threshold
        if cand_inl.sum() < inliers.sum():
            break
        changed = not np.array_equal(cand_inl, inliers)
        transform, residuals, inliers = candidate, cand_res, cand_inl
        if not changed:
            break
    return transform, inliers, residuals


# ---------------------------------------------------------------------------------------------- geotags
def read_geotags_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Image name -> (3,) ``(lat_deg, lon_deg, alt_m)`` from a CSV ``name,lat,lon[,alt]``.

    A header row naming the columns is optional (without one the columns are positional); a missing or
    empty altitude is 0.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read geotags ({exc})") from None
    rows = [(lineno, row) for lineno, row in enumerate(csv.reader(lines), 1)
            if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    cols = {"name": 0, "lat": 1, "lon": 2, "alt": 3}
    if rows and not _is_number(rows[0][1][1] if len(rows[0][1]) > 1 else ""):
        header = [c.strip().lower() for c in rows[0][1]]
        aliases = {"latitude": "lat", "longitude": "lon", "altitude": "alt", "image": "name"}
        header = [aliases.get(h, h) for h in header]
        missing = [c for c in ("name", "lat", "lon") if c not in header]
        if missing:
            raise UserError(f"{path}: header {rows[0][1]} lacks column(s) {missing} (expected name,lat,lon[,alt])")
        cols = {c: header.index(c) for c in ("name", "lat", "lon", "alt") if c in header}
        rows = rows[1:]
    tags: dict[str, np.ndarray] = {}
    for lineno, row in rows:
        try:
            name = row[cols["name"]].strip()
            lat, lon = float(row[cols["lat"]]), float(row[cols["lon"]])
            alt_text = row[cols["alt"]].strip() if "alt" in cols and len(row) > cols["alt"] else ""
            alt = float(alt_text) if alt_text else 0.0
        except (IndexError, ValueError):
            raise UserError(f"{path}:{lineno}: {row} is not name,lat,lon[,alt] with numbers") from None
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or not math.isfinite(alt):
            raise UserError(f"{path}:{lineno}: latitude {lat} / longitude {lon} / altitude {alt} out of range")
        if name in tags:
            raise UserError(f"{path}:{lineno}: image {name!r} is geotagged twice")
        tags[name] = np.array([lat, lon, alt])
    if not tags:
        raise UserError(f"{path}: no geotags in the file")
    return tags


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def exif_geotag(path: str | Path) -> np.ndarray | None:
    """(3,) ``(lat, lon, alt)`` from an image's EXIF GPS block, or None without one (altitude 0 if absent)."""
    from PIL import ExifTags, Image

    try:
        with Image.open(path) as img:
            gps = img.getexif().get_ifd(ExifTags.IFD.GPSInfo)
    except OSError as exc:
        raise UserError(f"{path}: cannot read image ({exc})") from None
    tag = ExifTags.GPS
    if tag.GPSLatitude not in gps or tag.GPSLongitude not in gps:
        return None

    def degrees(dms, ref) -> float:
        value = sum(float(v) / 60.0 ** k for k, v in enumerate(dms))
        return -value if str(ref).strip().upper() in ("S", "W") else value

    lat = degrees(gps[tag.GPSLatitude], gps.get(tag.GPSLatitudeRef, "N"))
    lon = degrees(gps[tag.GPSLongitude], gps.get(tag.GPSLongitudeRef, "E"))
    alt = float(gps.get(tag.GPSAltitude, 0.0))
    ref = gps.get(tag.GPSAltitudeRef, 0)
    if (ref[0] if isinstance(ref, bytes) and ref else ref) == 1:  # 1 = below sea level
        alt = -alt
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
        raise UserError(f"{path}: EXIF GPS position {lat}, {lon}, {alt} is out of range")
    return np.array([lat, lon, alt])


def read_geotags_exif(folder: str | Path) -> dict[str, np.ndarray]:
    """Image name (relative to ``folder``) -> ``(lat, lon, alt)`` for the images with EXIF GPS."""
    from mast3r_sfm_dpp.images import discover_images

    folder = Path(folder)
    tags, without = {}, []
    for image in discover_images(folder):
        lla = exif_geotag(folder / image.name)
        if lla is None:
            without.append(image.name)
        else:
            tags[image.name] = lla
    if without:
        log.info("%d image(s) in %s have no EXIF GPS position (e.g. %s)", len(without), folder, without[0])
    if not tags:
        raise UserError(f"{folder}: none of the images has an EXIF GPS position")
    return tags


def match_geotags(names: list[str], geotags: dict[str, np.ndarray]) -> dict[str, str]:
    """Registered image name -> geotag key: the exact name, else the same file name when that file name is
    unique among both the geotags and ``names`` (so that ``sub/a.jpg`` finds a geotag ``a.jpg``)."""
    def by_base(keys) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for key in keys:
            out.setdefault(Path(key).name, []).append(key)
        return out

    tag_base, name_base = by_base(geotags), by_base(names)
    out = {}
    for name in names:
        base = Path(name).name
        if name in geotags:
            out[name] = name
        elif len(tag_base.get(base, [])) == 1 and len(name_base[base]) == 1:
            out[name] = tag_base[base][0]
    return out


# ---------------------------------------------------------------------------------------------- models
def find_models(recon: str | Path) -> list[tuple[str, Path]]:
    """The COLMAP models of ``recon``, as ``(label, folder)`` pairs.

    ``recon`` is one model folder, a ``run`` output folder (``components/*/sparse``), a folder with a
    ``sparse/`` model or numbered models (``0/``, ``1/``, ... also under ``sparse/``).
    """
    recon = Path(recon)
    if not recon.is_dir():
        raise UserError(f"{recon}: reconstruction folder not found")
    if detect_format(recon):
        return [(recon.name, recon)]

    def subdirs(folder: Path) -> list[Path]:
        if not folder.is_dir():
            return []
        return sorted((p for p in folder.iterdir() if p.is_dir()),
                      key=lambda p: (0, int(p.name), "") if p.name.isdigit() else (1, 0, p.name))

    candidates = [
        [(c.root.name, c.sparse_model) for c in OutputLayout(recon).components()],
        [("sparse", recon / "sparse")],
        [(c.name, c) for c in subdirs(recon / "sparse")],
        [(c.name, c) for c in subdirs(recon)],
    ]
    for group in candidates:
        found = [(label, path) for label, path in group if detect_format(path)]
        if found:
            return found
    raise UserError(f"{recon}: no COLMAP model found (looked for cameras/images/points3D .bin or .txt here, "
                    "in components/*/sparse/, sparse/ and numbered sub-folders)")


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
    text = json.dumps(evaluation.to_json(), indent=2)
    atomic_write_bytes(json_path, lambda f: f.write(text.encode("utf-8")))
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
