"""Geometric pair mining (Doppelgangers++ §3.1): label matched pairs from GPS, compass heading and intrinsics.

Pairs that an SfM matcher *matched* but whose cameras cannot see the same surface are confident
doppelgangers (label 0); pairs whose cameras must see the same surface are true matches (label 1);
everything else is unknown. Per image we need a GPS position, a compass heading (degrees clockwise
from north), optionally a pitch (degrees up from the horizon, 0 when absent) and intrinsics (focal
length in pixels with the image size, or a horizontal field of view).

Per pair, in a local ENU frame (metres; :mod:`mast3r_sfm_dpp.geo.evaluate`):

* ``r``: distance between the camera centres;
* ``theta``: angle between the two viewing directions (degrees);
* the closest points of the two viewing rays ``c1 + s d1`` and ``c2 + t d2``: **front** when both lie
  in front of their cameras (s > 0, t > 0), **behind** when both lie behind (s < 0, t < 0), **mixed**
  otherwise. For (anti)parallel rays (``theta`` within :attr:`MiningConfig.parallel_angle` of 0 or 180)
  the closest points are undefined; the midpoint of the two centres is used for both (cameras facing
  each other are then *front*, back to back *behind*, one behind the other *mixed*);
* ``overlap``: top-view overlap of the two horizontal view frusta (triangles of depth
  :attr:`MiningConfig.frustum_depth`), as intersection area / area of the smaller one.

Rules, in this order (every threshold a :class:`MiningConfig` field):

=========  =========================================  ===============================================
case       negative (0)                               positive (1), also needs r <= near_distance
=========  =========================================  ===============================================
any        r > far_distance                           --
front      theta > front_negative_angle               theta < front_positive_angle
behind     theta > the larger diagonal FOV            theta < behind_positive_fraction * smaller HFOV
mixed      overlap <= mixed_negative_overlap          overlap >= mixed_positive_overlap
=========  =========================================  ===============================================

The rules follow the paper's description (distance, view angle, ray geometry and field of view); the
numbers are ours, chosen for street-level imagery with consumer GPS, and are options.

Output: the Doppelgangers ``pairs_metadata`` ``.npy`` format, an object array with one row
``[image1, image2, label]`` per pair (loading it needs ``np.load(..., allow_pickle=True)``: that is how
the published format stores mixed-type rows; ours hold only str and int; the published files carry a
fourth column, the match count, which a pairs file does not give, so it is not written), plus a CSV
``image1,image2,label``; unknown pairs are left out unless asked for.
"""
from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.checks import check_finite
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.geo.geodesy import geodetic_to_enu, reference_point
from mast3r_sfm_dpp.sfm.scene_graph.graphs import read_pairs_file

log = logging.getLogger(__name__)

POSITIVE, NEGATIVE, UNKNOWN = 1, 0, -1
"""Labels: 1 = true match, 0 = doppelganger, -1 = unknown (not written unless asked)."""


@dataclass(frozen=True)
class MiningConfig:
    """Thresholds of the mining rules (see the module docstring for the rule table)."""

    far_distance: float = 100.0
    """Pairs whose cameras are more than this many metres apart are negatives: street-level photos this
    far apart rarely share a surface (an order of magnitude above consumer GPS error)."""
    near_distance: float = 30.0
    """Positives need cameras at most this many metres apart."""
    front_negative_angle: float = 120.0
    """Degrees: rays that meet in front of both cameras with a larger view-angle difference look at
    opposite faces of what lies between them -> negative."""
    front_positive_angle: float = 45.0
    """Degrees: rays that meet in front of both cameras with a smaller angle look at the same place -> positive."""
    behind_positive_fraction: float = 0.5
    """Diverging rays (closest points behind both) are positives when theta is below this fraction of the
    smaller horizontal FOV (the views then share at least about half of their width); negatives when
    theta exceeds the larger diagonal FOV (no shared direction at all)."""
    mixed_negative_overlap: float = 0.0
    """Mixed case: negative when the top-view frustum overlap ratio is at most this (0 = disjoint)."""
    mixed_positive_overlap: float = 0.5
    """Mixed case: positive when the top-view frustum overlap ratio is at least this."""
    frustum_depth: float = 50.0
    """Depth in metres of the top-view frusta used for the overlap ratio."""
    parallel_angle: float = 1.0
    """Degrees: rays closer than this to parallel or anti-parallel use the midpoint rule."""
    default_aspect: float = 4.0 / 3.0
    """Width / height assumed when an image gives a horizontal FOV without its size."""

    def __post_init__(self) -> None:
        for name, (low, high) in THRESHOLD_RANGES.items():
            check_finite(name, "a mining rule threshold", getattr(self, name), low, high)


THRESHOLD_RANGES: dict[str, tuple[float, float]] = {
    "far_distance": (0, 1e7), "near_distance": (0, 1e7), "front_negative_angle": (0, 180),
    "front_positive_angle": (0, 180), "behind_positive_fraction": (0, 10), "mixed_negative_overlap": (0, 1),
    "mixed_positive_overlap": (0, 1), "frustum_depth": (1e-6, 1e7), "parallel_angle": (1e-6, 90),
    "default_aspect": (1e-3, 1e3)}
"""Accepted range of every :class:`MiningConfig` threshold (metres, degrees or ratios)."""


@dataclass
class CameraMeta:
    """Metadata of one image."""

    name: str
    lla: np.ndarray
    """(3,) latitude, longitude (degrees), altitude (metres)."""
    heading: float
    """Compass heading of the optical axis, degrees clockwise from north."""
    pitch: float
    """Degrees above the horizon."""
    hfov: float
    """Horizontal field of view, degrees."""
    dfov: float
    """Diagonal field of view, degrees."""


@dataclass
class PairGeometry:
    """Relative geometry of two cameras (module docstring)."""

    distance: float
    """r: metres between the camera centres."""
    angle: float
    """theta: degrees between the viewing directions."""
    relation: str
    """'front', 'behind' or 'mixed'."""
    depth1: float
    """Signed distance along camera 1's ray to its closest point (s)."""
    depth2: float
    """The same along camera 2's ray (t)."""
    overlap: float
    """Top-view frustum overlap ratio in [0, 1]."""


@dataclass
class MinedPair:
    """One labelled pair."""

    image1: str
    image2: str
    label: int
    rule: str
    """Which rule decided (e.g. 'distant', 'front: angle 150.0 > 120.0')."""
    geometry: PairGeometry


# ---------------------------------------------------------------------------------------------- geometry
def viewing_direction(heading: float, pitch: float = 0.0) -> np.ndarray:
    """(3,) unit ENU optical axis of a compass heading and pitch (degrees)."""
    h, p = math.radians(heading), math.radians(pitch)
    return np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), math.sin(p)])


def fields_of_view(focal: float, width: float, height: float) -> tuple[float, float]:
    """(horizontal, diagonal) FOV in degrees of a pinhole with ``focal`` pixels and a W x H image."""
    return (math.degrees(2 * math.atan(width / (2 * focal))),
            math.degrees(2 * math.atan(math.hypot(width, height) / (2 * focal))))


def closest_ray_parameters(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray,
                           parallel_angle: float) -> tuple[float, float]:
    """``(s, t)`` of the closest points ``c1 + s d1``, ``c2 + t d2`` of two rays with unit directions (3,).

    Within ``parallel_angle`` degrees of (anti)parallel, the projections of the centres' midpoint.
    """
    b = float(d1 @ d2)
    w = c1 - c2
    if 1.0 - abs(b) <= 1.0 - math.cos(math.radians(parallel_angle)):
        m = 0.5 * (c1 + c2)
        return float(d1 @ (m - c1)), float(d2 @ (m - c2))
    d, e = float(d1 @ w), float(d2 @ w)
    denom = 1.0 - b * b
    return (b * e - d) / denom, (e - b * d) / denom


def frustum_triangle(center: np.ndarray, heading: float, hfov: float, depth: float) -> np.ndarray:
    """(3, 2) top-view (east, north) triangle of a camera's horizontal view up to ``depth`` metres."""
    h = math.radians(heading)
    forward = np.array([math.sin(h), math.cos(h)])
    right = np.array([math.cos(h), -math.sin(h)])
    half = math.tan(math.radians(min(hfov, 179.0)) / 2)
    c = np.asarray(center[:2], np.float64)
    return np.array([c, c + depth * (forward - half * right), c + depth * (forward + half * right)])


def polygon_area(poly: np.ndarray) -> float:
    """Area of a simple (K, 2) polygon (shoelace)."""
    return abs(_signed_area(poly)) if len(poly) >= 3 else 0.0


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """(K, 2) intersection of a convex polygon with a convex ``clip`` polygon (Sutherland-Hodgman)."""
    if _signed_area(clip) < 0:
        clip = clip[::-1]
    out = [np.asarray(p, np.float64) for p in subject]
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        if not out:
            break
        pts, out = out, []
        side = [_cross2(b - a, p - a) for p in pts]  # >= 0: inside (left of the counter-clockwise edge)
        for k in range(len(pts)):
            p, q, sp, sq = pts[k - 1], pts[k], side[k - 1], side[k]
            if (sp >= 0) != (sq >= 0):
                out.append(p + (q - p) * (sp / (sp - sq)))
            if sq >= 0:
                out.append(q)
    return np.array(out).reshape(-1, 2)


def _cross2(u: np.ndarray, v: np.ndarray) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def _signed_area(poly: np.ndarray) -> float:
    """Shoelace area of a (K, 2) polygon, positive when counter-clockwise."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(x @ np.roll(y, -1) - y @ np.roll(x, -1))


def pair_geometry(cam1: CameraMeta, cam2: CameraMeta, enu1: np.ndarray, enu2: np.ndarray,
                  config: MiningConfig) -> PairGeometry:
    """Distance, view angle, ray relation and top-view overlap of two cameras at ENU positions (3,)."""
    d1, d2 = viewing_direction(cam1.heading, cam1.pitch), viewing_direction(cam2.heading, cam2.pitch)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, float(d1 @ d2)))))
    s, t = closest_ray_parameters(enu1, d1, enu2, d2, config.parallel_angle)
    relation = "front" if s > 0 and t > 0 else "behind" if s < 0 and t < 0 else "mixed"
    tri1 = frustum_triangle(enu1, cam1.heading, cam1.hfov, config.frustum_depth)
    tri2 = frustum_triangle(enu2, cam2.heading, cam2.hfov, config.frustum_depth)
    inter = polygon_area(clip_convex(tri1, tri2))
    overlap = inter / max(min(polygon_area(tri1), polygon_area(tri2)), 1e-12)
    return PairGeometry(float(np.linalg.norm(enu1 - enu2)), angle, relation, s, t, min(overlap, 1.0))


def label_pair(g: PairGeometry, cam1: CameraMeta, cam2: CameraMeta, config: MiningConfig) -> tuple[int, str]:
    """``(label, rule)`` of a pair by the rule table of the module docstring."""
    if g.distance > config.far_distance:
        return NEGATIVE, f"distant: r {g.distance:.1f} m > {config.far_distance:g} m"
    near = g.distance <= config.near_distance
    if g.relation == "front":
        if g.angle > config.front_negative_angle:
            return NEGATIVE, f"front: angle {g.angle:.1f} > {config.front_negative_angle:g}"
        if near and g.angle < config.front_positive_angle:
            return POSITIVE, f"front: angle {g.angle:.1f} < {config.front_positive_angle:g}"
    elif g.relation == "behind":
        dfov = max(cam1.dfov, cam2.dfov)
        limit = config.behind_positive_fraction * min(cam1.hfov, cam2.hfov)
        if g.angle > dfov:
            return NEGATIVE, f"behind: angle {g.angle:.1f} > diagonal FOV {dfov:.1f}"
        if near and g.angle < limit:
            return POSITIVE, f"behind: angle {g.angle:.1f} < {limit:.1f}"
    else:
        if g.overlap <= config.mixed_negative_overlap:
            return NEGATIVE, f"mixed: frustum overlap {g.overlap:.2f} <= {config.mixed_negative_overlap:g}"
        if near and g.overlap >= config.mixed_positive_overlap:
            return POSITIVE, f"mixed: frustum overlap {g.overlap:.2f} >= {config.mixed_positive_overlap:g}"
    return UNKNOWN, f"{g.relation}: no rule applies"


def mine_pairs(cameras: list[CameraMeta], pairs: list[tuple[int, int]],
               config: MiningConfig | None = None) -> list[MinedPair]:
    """Label index ``pairs`` of ``cameras`` (positions in a common ENU frame around their mean)."""
    config = config or MiningConfig()
    lla = np.array([c.lla for c in cameras])
    enu = geodetic_to_enu(lla, reference_point(lla))
    out = []
    for i, j in pairs:
        g = pair_geometry(cameras[i], cameras[j], enu[i], enu[j], config)
        label, rule = label_pair(g, cameras[i], cameras[j], config)
        out.append(MinedPair(cameras[i].name, cameras[j].name, label, rule, g))
    counts = {lab: sum(p.label == lab for p in out) for lab in (POSITIVE, NEGATIVE, UNKNOWN)}
    log.info("%d pairs: %d positive, %d negative, %d unknown", len(out), counts[POSITIVE], counts[NEGATIVE],
             counts[UNKNOWN])
    return out


# ---------------------------------------------------------------------------------------------- I/O
def read_metadata_csv(path: str | Path, config: MiningConfig | None = None) -> list[CameraMeta]:
    """Per-image metadata from a CSV with a header.

    Columns: ``name, lat, lon`` (degrees), ``alt`` (m, optional), ``heading`` (degrees clockwise from
    north), ``pitch`` (optional), and either ``focal_px, width, height`` or ``hfov_deg`` (with optional
    ``width, height`` for the aspect ratio).
    """
    config = config or MiningConfig()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read metadata ({getattr(exc, 'strerror', None) or exc})") from None
    reader = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in ("name", "lat", "lon", "heading") if c not in header]
    if missing or not ({"focal_px", "width", "height"} <= set(header) or "hfov_deg" in header):
        raise UserError(f"{path}: header {header} must have name, lat, lon, heading and either "
                        "focal_px, width, height or hfov_deg")
    cameras, seen = [], set()
    for lineno, row in enumerate(reader, 2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        try:
            cameras.append(_camera_from_row(row, config))
        except (ValueError, ZeroDivisionError) as exc:
            raise UserError(f"{path}:{lineno}: {exc}") from None
        if cameras[-1].name in seen:
            raise UserError(f"{path}:{lineno}: image {cameras[-1].name!r} listed twice")
        seen.add(cameras[-1].name)
    if not cameras:
        raise UserError(f"{path}: no images listed")
    return cameras


def _camera_from_row(row: dict[str, str], config: MiningConfig) -> CameraMeta:
    def number(key: str, default: float | None = None) -> float:
        text = row.get(key, "")
        if not text:
            if default is None:
                raise ValueError(f"missing {key}")
            return default
        value = float(text)
        if not math.isfinite(value):
            raise ValueError(f"{key} is not finite")
        return value

    lat, lon = number("lat"), number("lon")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"latitude {lat} / longitude {lon} out of range")
    if row.get("focal_px"):
        focal, width, height = number("focal_px"), number("width"), number("height")
        if min(focal, width, height) <= 0:
            raise ValueError("focal_px, width and height must be positive")
    else:
        hfov = number("hfov_deg")
        if not 0 < hfov < 180:
            raise ValueError(f"hfov_deg {hfov} must be in (0, 180)")
        width = number("width", 1.0)
        height = number("height", width / config.default_aspect)
        focal = width / (2 * math.tan(math.radians(hfov) / 2))
    hfov, dfov = fields_of_view(focal, width, height)
    return CameraMeta(row["name"], np.array([lat, lon, number("alt", 0.0)]), number("heading"),
                      number("pitch", 0.0), hfov, dfov)


def write_pairs_npy(pairs: list[MinedPair], path: str | Path, keep_unknown: bool = False) -> tuple[Path, Path]:
    """Write the Doppelgangers ``.npy`` (rows ``[image1, image2, label]``) and ``<stem>.csv``.

    The ``.npy`` is an object array saved with pickling allowed: the published format needs it.
    Unknown pairs (label -1) are left out unless ``keep_unknown``.
    """
    path = Path(path)
    kept = [p for p in pairs if keep_unknown or p.label != UNKNOWN]
    rows = np.empty((len(kept), 3), dtype=object)
    for k, p in enumerate(kept):
        rows[k] = [p.image1, p.image2, int(p.label)]
    atomic_write_bytes(path, lambda f: np.save(f, rows, allow_pickle=True))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["image1", "image2", "label"])
    writer.writerows([p.image1, p.image2, p.label] for p in kept)
    csv_path = path.with_suffix(".csv")
    atomic_write_bytes(csv_path, lambda f: f.write(buf.getvalue().encode("utf-8")))
    log.info("%d labelled pairs -> %s, %s", len(kept), path, csv_path)
    return path, csv_path


def write_details_csv(pairs: list[MinedPair], path: str | Path) -> Path:
    """Every pair (unknowns included) with its geometry and the deciding rule, for tuning thresholds."""
    path = Path(path)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["image1", "image2", "label", "distance_m", "angle_deg", "relation", "overlap", "rule"])
    for p in pairs:
        g = p.geometry
        writer.writerow([p.image1, p.image2, p.label, f"{g.distance:.3f}", f"{g.angle:.3f}", g.relation,
                         f"{g.overlap:.4f}", p.rule])
    atomic_write_bytes(path, lambda f: f.write(buf.getvalue().encode("utf-8")))
    return path


def mine_pairs_files(metadata: str | Path, pairs_file: str | Path, out: str | Path,
                     config: MiningConfig | None = None, keep_unknown: bool = False) -> list[MinedPair]:
    """The ``mine-pairs`` job: read metadata and matched pairs, label, write ``out`` (.npy), .csv and
    ``<stem>_details.csv``."""
    config = config or MiningConfig()
    cameras = read_metadata_csv(metadata, config)
    index_pairs = read_pairs_file(pairs_file, [c.name for c in cameras])
    if not index_pairs:
        raise UserError(f"{pairs_file}: no pairs listed")
    mined = mine_pairs(cameras, index_pairs, config)
    out = Path(out)
    write_pairs_npy(mined, out, keep_unknown)
    write_details_csv(mined, out.with_name(out.stem + "_details.csv"))
    return mined
