"""Geodesy, Sim(3) RANSAC and the geotag evaluation (IR) on real ground-truth cameras."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image as PILImage
from scipy.spatial.transform import Rotation

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.types import AlignedComponent, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.geo.evaluate import evaluate_geo
from mast3r_sfm_dpp.geo.geodesy import (
    ecef_to_geodetic,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)
from mast3r_sfm_dpp.geo.geotags import (
    exif_geotag,
    match_geotags,
    read_geotags_csv,
    read_geotags_exif,
)
from mast3r_sfm_dpp.geo.sim3 import (
    DegenerateConfiguration,
    Sim3RansacConfig,
    fit_sim3,
    ransac_sim3,
)
from mast3r_sfm_dpp.sfm.export.colmap_model import (
    read_model,
    write_model,
    write_reconstruction,
)
from mast3r_sfm_dpp.sfm.export.models import find_models

# ------------------------------------------------------------------------------------------------ geodesy
# Published WGS84 geodetic -> ECEF values:
# * equator / prime meridian and the pole: the defining constants a = 6378137 m and the derived semi-minor
#   axis b = 6356752.3142 m (NIMA TR8350.2, "Department of Defense World Geodetic System 1984", Table 3.1);
# * Baghdad (33.3 N, 44.4 E, 6000 m): the example of GeographicLib's CartConvert manual, printed to the cm
#   as 3816209.60 3737108.55 3485109.57;
# * Paris (48.8562 N, 2.3508 E, 67.4 m): the example of MATLAB's geodetic2ecef documentation (printed
#   4.2010e3 172.4603 4.7801e3 km).
# The millimetre digits below are PROJ 9's (pyproj, EPSG:4979 -> EPSG:4978), which agree with those prints.
ECEF_REFERENCE = [
    ((0.0, 0.0, 0.0), (6378137.0, 0.0, 0.0)),
    ((0.0, 90.0, 0.0), (0.0, 6378137.0, 0.0)),
    ((90.0, 0.0, 0.0), (0.0, 0.0, 6356752.3142)),
    ((33.3, 44.4, 6000.0), (3816209.6045, 3737108.5503, 3485109.5726)),
    ((48.8562, 2.3508, 67.4), (4200996.7896, 172460.3215, 4780102.8309)),
    ((-37.0, -122.0, -50.0), (-2702563.4398, -4325005.5896, -3817363.0696)),
]


@pytest.mark.parametrize("lla, xyz", ECEF_REFERENCE)
def test_ecef_matches_published_values_to_the_millimetre(lla, xyz):
    np.testing.assert_allclose(geodetic_to_ecef(np.array(lla))[0], xyz, atol=1e-3)
    back = ecef_to_geodetic(np.array(xyz))[0]
    np.testing.assert_allclose(geodetic_to_ecef(back)[0], xyz, atol=1e-3)


def test_geodetic_round_trip_and_enu_axes():
    rng = np.random.default_rng(0)
    lla = np.stack([rng.uniform(-89.9, 89.9, 200), rng.uniform(-180, 180, 200), rng.uniform(-500, 9000, 200)], 1)
    back = ecef_to_geodetic(geodetic_to_ecef(lla))
    np.testing.assert_allclose(back[:, :2], lla[:, :2], atol=1e-9)  # 1e-9 deg ~ 0.1 mm
    np.testing.assert_allclose(back[:, 2], lla[:, 2], atol=1e-4)
    ref = np.array([50.9, 6.95, 60.0])
    enu = rng.normal(size=(50, 3)) * np.array([300, 300, 20])
    np.testing.assert_allclose(geodetic_to_enu(enu_to_geodetic(enu, ref), ref), enu, atol=1e-4)
    # axes: a bit east is +x, north +y, up +z
    east = geodetic_to_enu(np.array([[50.9, 6.9501, 60.0]]), ref)[0]
    north = geodetic_to_enu(np.array([[50.9001, 6.95, 60.0]]), ref)[0]
    up = geodetic_to_enu(np.array([[50.9, 6.95, 70.0]]), ref)[0]
    assert east[0] > 7 and abs(east[1]) < 1e-3 and north[1] > 11 and abs(north[0]) < 1e-6
    np.testing.assert_allclose(up, [0, 0, 10], atol=1e-6)


# ------------------------------------------------------------------------------------------------ Sim(3)
def planted(n: int, outlier_fraction: float, seed: int):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * np.array([20.0, 10.0, 3.0])
    R, s, t = Rotation.random(random_state=seed).as_matrix(), 3.7, np.array([120.0, -40.0, 7.0])
    dst = s * src @ R.T + t
    outliers = rng.permutation(n)[: int(round(outlier_fraction * n))]
    dst[outliers] += rng.normal(size=(len(outliers), 3)) * 100 + 50
    inliers = np.ones(n, bool)
    inliers[outliers] = False
    return src, dst, (s, R, t), inliers


@pytest.mark.parametrize("n", [10, 60])  # exhaustive triples / seeded sampling with adaptive stopping
def test_ransac_recovers_planted_similarity_exactly(n):
    src, dst, (s, R, t), inliers = planted(n, 0.4, seed=n)
    result = ransac_sim3(src, dst, Sim3RansacConfig(threshold=1.0))
    assert result.transform.scale == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(result.transform.rotation, R, atol=1e-12)
    np.testing.assert_allclose(result.transform.translation, t, atol=1e-9)
    np.testing.assert_array_equal(result.inliers, inliers)
    assert result.inlier_ratio == pytest.approx(0.6)
    again = ransac_sim3(src, dst, Sim3RansacConfig(threshold=1.0))
    assert again.hypotheses == result.hypotheses  # seeded: reproducible


def test_degenerate_inputs_give_clear_errors():
    src = np.array([[0.0, 0, 0], [1, 0, 0]])
    with pytest.raises(DegenerateConfiguration, match="at least 3"):
        ransac_sim3(src, src)
    line = np.outer(np.arange(6.0), [1.0, 2.0, -1.0])
    with pytest.raises(DegenerateConfiguration, match="collinear"):
        ransac_sim3(line, line + 1)
    with pytest.raises(DegenerateConfiguration, match="collinear"):
        fit_sim3(np.random.default_rng(0).normal(size=(6, 3)), line)
    assert issubclass(DegenerateConfiguration, UserError)


# ------------------------------------------------------------------------------------------------ geotags
def test_geotags_from_csv_and_exif(tmp_path):
    csv_path = tmp_path / "tags.csv"
    csv_path.write_text("name,lat,lon,alt\na.jpg,48.1,11.5,520\nb.jpg,-33.9,151.2,\n")
    tags = read_geotags_csv(csv_path)
    np.testing.assert_array_equal(tags["a.jpg"], [48.1, 11.5, 520])
    np.testing.assert_array_equal(tags["b.jpg"], [-33.9, 151.2, 0])
    # registered names find geotags by exact name, else by a file name unique on both sides
    assert match_geotags(["sub/a.jpg", "b.jpg", "x/c.jpg", "y/c.jpg"], {"a.jpg": 0, "b.jpg": 0, "c.jpg": 0}) == {
        "sub/a.jpg": "a.jpg", "b.jpg": "b.jpg"}
    (tmp_path / "bad.csv").write_text("name,lat,lon\na.jpg,north,11\n")
    with pytest.raises(UserError, match=r"bad\.csv:2: "):
        read_geotags_csv(tmp_path / "bad.csv")

    from PIL import ExifTags
    exif = PILImage.Exif()
    exif[ExifTags.IFD.GPSInfo] = {ExifTags.GPS.GPSLatitudeRef: "S", ExifTags.GPS.GPSLatitude: (33.0, 51.0, 54.0),
                                  ExifTags.GPS.GPSLongitudeRef: "W", ExifTags.GPS.GPSLongitude: (70.0, 30.0, 0.0),
                                  ExifTags.GPS.GPSAltitudeRef: b"\x01", ExifTags.GPS.GPSAltitude: 12.5}
    PILImage.new("RGB", (8, 8)).save(tmp_path / "gps.jpg", exif=exif)
    PILImage.new("RGB", (8, 8)).save(tmp_path / "plain.jpg")
    np.testing.assert_allclose(exif_geotag(tmp_path / "gps.jpg"), [-(33 + 51 / 60 + 54 / 3600), -70.5, -12.5])
    assert exif_geotag(tmp_path / "plain.jpg") is None
    assert list(read_geotags_exif(tmp_path)) == ["gps.jpg"]


# ------------------------------------------------------------------------------------------------ Herz-Jesu
ORIGIN = np.array([49.00937, 8.41795, 118.0])  # a real place (Karlsruhe), metres above the ellipsoid


def herzjesu_cameras(photo_sets: Path) -> list[RegisteredImage]:
    """The 8 ground-truth cameras (README: rows 5-7 = cam2world rotation, row 8 = centre, metres)."""
    root = photo_sets / "strecha_herzjesu_p8" / "gt_cameras"
    if not root.is_dir():
        pytest.skip(f"{root} missing")
    images = []
    for path in sorted(root.glob("*.camera")):
        rows = [list(map(float, line.split())) for line in path.read_text().splitlines() if line.strip()]
        K, R, C, (w, h) = np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7]), rows[8]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, C
        images.append(RegisteredImage(path.name[: -len(".camera")], T, K, (int(w), int(h)), K, (int(w), int(h))))
    assert len(images) == 8
    return images


def transformed(images: list[RegisteredImage], s: float, R: np.ndarray, t: np.ndarray) -> list[RegisteredImage]:
    out = []
    for im in images:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R @ im.cam2world[:3, :3], s * R @ im.center + t
        out.append(RegisteredImage(im.name, T, im.K, im.size, im.K_orig, im.orig_size))
    return out


def folded(images: list[RegisteredImage]) -> list[RegisteredImage]:
    """The second half of the arc mirrored onto the first (what a doppelganger merge does)."""
    centers = np.array([im.center for im in images])
    axis = centers[-1] - centers[0]
    axis /= np.linalg.norm(axis)
    mid = 0.5 * (centers[3] + centers[4])
    M = np.eye(3) - 2 * np.outer(axis, axis)
    out = []
    for k, im in enumerate(images):
        if k < 4:
            out.append(im)
            continue
        T = np.eye(4)
        T[:3, :3] = M @ im.cam2world[:3, :3] @ np.diag([-1.0, 1.0, 1.0])  # proper rotation, mirrored view
        T[:3, 3] = mid + M @ (im.center - mid)
        out.append(RegisteredImage(im.name, T, im.K, im.size, im.K_orig, im.orig_size))
    return out


def write_component(images: list[RegisteredImage], folder: Path) -> None:
    empty = SparsePoints(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), [])
    write_reconstruction(AlignedComponent(images, empty), folder)


@pytest.fixture()
def herzjesu_geotags(photo_sets, tmp_path):
    """Synthetic geotags of the GT centres placed in ENU at ORIGIN (rotated, with 3 cm GPS noise), as CSV."""
    images = herzjesu_cameras(photo_sets)
    rng = np.random.default_rng(7)
    R = Rotation.from_euler("zyx", [35, 4, -2], degrees=True).as_matrix()
    enu = np.array([im.center for im in images]) @ R.T + rng.normal(scale=0.03, size=(8, 3))
    lla = enu_to_geodetic(enu, ORIGIN)
    path = tmp_path / "tags.csv"
    path.write_text("name,lat,lon,alt\n" + "".join(f"{im.name},{float(a)!r},{float(b)!r},{float(c)!r}\n"
                                                    for im, (a, b, c) in zip(images, lla)))
    return images, path


def test_herzjesu_correct_models_score_one_and_folded_model_scores_low(herzjesu_geotags, tmp_path):
    images, tags_csv = herzjesu_geotags
    R = Rotation.from_euler("xyz", [120, -30, 75], degrees=True).as_matrix()
    runs = tmp_path / "runs"
    write_component(images, runs / "gt")
    write_component(transformed(images, 0.137, R, np.array([3.0, -8.0, 100.0])), runs / "sim")
    write_component(folded(images), runs / "folded")
    geotags = read_geotags_csv(tags_csv)
    config = Sim3RansacConfig(threshold=0.5)  # half a metre on a 17 m arc
    ir = {name: evaluate_geo([(name, read_model(runs / name))], geotags, config).weighted_inlier_ratio
          for name in ("gt", "sim", "folded")}
    assert ir["gt"] == 1.0 and ir["sim"] == 1.0
    assert ir["folded"] <= 5 / 8

    # weighted over components: the similarity copy (8/8) and the folded model (I) in one RECON folder
    # of numbered models, through the CLI
    multi = tmp_path / "multi"
    for k, name in enumerate(("sim", "folded")):
        write_model(read_model(runs / name), multi / str(k))
    out = tmp_path / "geo"
    assert main(["geo-eval", str(multi), "--geotags", str(tags_csv), "--threshold", "0.5", "--out", str(out)]) == 0
    report = json.loads((out / "geo_eval.json").read_text())
    inliers_folded = round(ir["folded"] * 8)
    assert [c["num_inliers"] for c in report["components"]] == [8, inliers_folded]
    assert report["weighted_inlier_ratio"] == pytest.approx((8 + inliers_folded) / 16)
    assert (out / "geo_eval.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    residuals = [c["residual_m"] for c in report["components"][0]["cameras"]]
    assert max(residuals) < 0.15  # only the planted GPS noise remains


def test_components_with_too_few_geotags_are_not_counted(herzjesu_geotags, tmp_path):
    images, tags_csv = herzjesu_geotags
    write_component(images[:6], tmp_path / "out" / "components" / "000" / "sparse")
    write_component(images[6:], tmp_path / "out" / "components" / "001" / "sparse")
    found = find_models(tmp_path / "out")
    assert [label for label, _ in found] == ["000", "001"]
    evaluation = evaluate_geo([(label, read_model(p)) for label, p in found], read_geotags_csv(tags_csv),
                              Sim3RansacConfig(threshold=0.5))
    small = evaluation.components[1]
    assert not small.evaluated and "needs 3" in small.reason
    assert evaluation.weighted_inlier_ratio == 1.0 and evaluation.to_json()["num_geotagged_registered"] == 6
    # the CLI on a `run` output folder writes OUT/geo/geo_eval.json by default
    assert main(["geo-eval", str(tmp_path / "out"), "--geotags", str(tags_csv), "--threshold", "0.5"]) == 0
    report = json.loads((tmp_path / "out" / "geo" / "geo_eval.json").read_text())
    assert report["weighted_inlier_ratio"] == 1.0 and not report["components"][1]["evaluated"]
    with pytest.raises(DegenerateConfiguration, match="no component"):
        evaluate_geo([("001", read_model(found[1][1]))], read_geotags_csv(tags_csv))
    with pytest.raises(UserError, match="no COLMAP model"):
        find_models(tmp_path)
