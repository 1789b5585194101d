"""WGS84 geodesy: geodetic <-> ECEF <-> local ENU (east/north/up tangent frame, metres)."""
from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0
"""WGS84 semi-major axis (m)."""
WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""First eccentricity squared."""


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
