"""Geotags: CSV files, EXIF GPS tags, and matching them to image names."""
from __future__ import annotations

import csv
import logging
import math
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError

log = logging.getLogger(__name__)

WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""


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
    from mast3r_sfm_dpp.sfm.images import discover_images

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
