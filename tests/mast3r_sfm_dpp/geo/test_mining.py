"""Pair mining rules on constructed camera configurations (front / behind / mixed, overlapping or not)."""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from mast3r_sfm_dpp.classifier.datasets import read_pairs_npy
from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.geo.geodesy import enu_to_geodetic
from mast3r_sfm_dpp.geo.mining import (
    NEGATIVE,
    POSITIVE,
    UNKNOWN,
    CameraMeta,
    MiningConfig,
    clip_convex,
    fields_of_view,
    mine_pairs,
    polygon_area,
    viewing_direction,
)

ORIGIN = np.array([47.3769, 8.5417, 408.0])  # Zurich
HFOV = 60.0
W, H = 4000, 3000
FOCAL = W / (2 * math.tan(math.radians(HFOV) / 2))
DFOV = math.degrees(2 * math.atan(math.tan(math.radians(HFOV) / 2) * 5 / 4))  # 4:3 -> diagonal = 5/4 width

# (name, camera A (east, north, heading), camera B, expected relation, expected label)
CASES = [
    ("distant", (0, 0, 0), (0, 150, 180), None, NEGATIVE),
    ("facing each other", (0, 0, 0), (0, 20, 180), "front", NEGATIVE),
    ("converging at 140 deg", (0, 0, 70), (20, 0, 290), "front", NEGATIVE),
    ("converging at 20 deg", (0, 0, 10), (10, 0, 350), "front", POSITIVE),
    ("converging at 80 deg", (0, 0, 40), (10, 0, 320), "front", UNKNOWN),
    ("converging at 20 deg but 60 m apart", (0, 0, 10), (60, 0, 350), "front", UNKNOWN),
    ("diverging at 120 deg", (0, 0, 300), (10, 0, 60), "behind", NEGATIVE),
    ("diverging at 20 deg", (0, 0, 350), (10, 0, 10), "behind", POSITIVE),
    ("diverging at 50 deg", (0, 0, 335), (10, 0, 25), "behind", UNKNOWN),
    ("back to back", (0, 0, 0), (0, -10, 180), "behind", NEGATIVE),
    ("one behind the other, 10 m", (0, 0, 0), (0, 10, 0), "mixed", POSITIVE),
    ("one behind the other, 30 m", (0, 0, 0), (0, 30, 0), "mixed", UNKNOWN),
    ("ahead and turned 10 deg", (0, 0, 0), (1, 8, 10), "mixed", POSITIVE),
    ("side camera looking away", (0, 0, 0), (40, 20, 90), "mixed", NEGATIVE),
]


def camera(name: str, east: float, north: float, heading: float) -> tuple[CameraMeta, np.ndarray]:
    lla = enu_to_geodetic(np.array([[east, north, 0.0]]), ORIGIN)[0]
    hfov, dfov = fields_of_view(FOCAL, W, H)
    return CameraMeta(name, lla, heading, 0.0, hfov, dfov), lla


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_rules_on_constructed_configurations(case):
    _, a, b, relation, label = case
    cams = [camera("a.jpg", *a)[0], camera("b.jpg", *b)[0]]
    (pair,) = mine_pairs(cams, [(0, 1)])
    r = math.dist(a[:2], b[:2])
    theta = abs((a[2] - b[2] + 180) % 360 - 180)
    assert pair.geometry.distance == pytest.approx(r, abs=1e-3)
    assert pair.geometry.angle == pytest.approx(theta, abs=1e-3)
    if relation:
        assert pair.geometry.relation == relation
    assert pair.label == label, pair.rule


def test_geometry_primitives():
    hfov, dfov = fields_of_view(FOCAL, W, H)
    assert hfov == pytest.approx(HFOV) and dfov == pytest.approx(DFOV)
    np.testing.assert_allclose(viewing_direction(90, 0), [1, 0, 0], atol=1e-15)  # east
    np.testing.assert_allclose(viewing_direction(0, 90), [0, 0, 1], atol=1e-15)  # up
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    inter = clip_convex(square, square[::-1] + [1, 1])  # either orientation of the clip polygon
    assert polygon_area(inter) == pytest.approx(1.0)
    assert polygon_area(clip_convex(square, square + [3, 0])) == 0.0


def test_frustum_overlap_is_analytic_for_cameras_one_behind_the_other():
    # same heading, B d metres ahead of A: B's view triangle cut at A's far edge -> ((D - d) / D)^2
    config = MiningConfig()
    for d in (10.0, 30.0):
        cams = [camera("a", 0, 0, 45)[0], camera("b", d / math.sqrt(2), d / math.sqrt(2), 45)[0]]
        (pair,) = mine_pairs(cams, [(0, 1)], config)
        assert pair.geometry.overlap == pytest.approx(((config.frustum_depth - d) / config.frustum_depth) ** 2,
                                                      abs=1e-4)


def test_cli_writes_doppelgangers_npy_and_csv(tmp_path):
    meta = tmp_path / "meta.csv"
    pairs = tmp_path / "matched.txt"
    header = ["name", "lat", "lon", "alt", "heading", "pitch", "focal_px", "width", "height", "hfov_deg"]
    rows, pair_lines, expected = [], [], []
    for k, (_, a, b, _, label) in enumerate(CASES):
        for side, (east, north, heading) in (("a", a), ("b", b)):
            lat, lon, alt = map(float, camera("", east, north, heading)[1])
            # both ways of giving intrinsics
            intrinsics = [FOCAL, W, H, ""] if k % 2 else ["", "", "", HFOV]
            rows.append([f"case{k}_{side}.jpg", repr(lat), repr(lon), repr(alt), heading, ""] + intrinsics)
        pair_lines.append(f"case{k}_a.jpg case{k}_b.jpg")
        expected.append((f"case{k}_a.jpg", f"case{k}_b.jpg", label))
    with open(meta, "w", newline="") as f:
        csv.writer(f).writerows([header] + rows)
    pairs.write_text("# matched by SfM\n" + "\n".join(pair_lines) + "\n")
    out = tmp_path / "mined" / "pairs.npy"
    assert main(["mine-pairs", "--metadata", str(meta), "--pairs", str(pairs), "--out", str(out)]) == 0

    known = sorted(e for e in expected if e[2] != UNKNOWN)
    rows_npy = np.load(out, allow_pickle=True)
    assert rows_npy.dtype == object and rows_npy.shape == (len(known), 3)
    assert sorted(tuple(r) for r in rows_npy.tolist()) == known
    assert sorted(read_pairs_npy(out)) == known  # what `train` reads
    with open(out.with_suffix(".csv"), newline="") as f:
        csv_rows = list(csv.reader(f))
    assert csv_rows[0] == ["image1", "image2", "label"]
    assert sorted((a, b, int(c)) for a, b, c in csv_rows[1:]) == known
    details = (tmp_path / "mined" / "pairs_details.csv").read_text().splitlines()
    assert len(details) == len(CASES) + 1

    assert main(["mine-pairs", "--metadata", str(meta), "--pairs", str(pairs), "--out", str(out), "--keep-unknown",
                 "--far-distance", "200"]) == 0
    labels = {(a, b): lab for a, b, lab in np.load(out, allow_pickle=True).tolist()}
    assert len(labels) == len(CASES)
    assert labels[("case0_a.jpg", "case0_b.jpg")] == NEGATIVE  # 150 m apart, now judged as 'front', 180 deg


def test_metadata_errors(tmp_path):
    meta = tmp_path / "meta.csv"
    meta.write_text("name,lat,lon,heading\na.jpg,1,2,3\n")
    with pytest.raises(UserError, match="focal_px"):
        mine_pairs_meta(meta)
    meta.write_text("name,lat,lon,heading,hfov_deg\na.jpg,1,2,3,200\n")
    with pytest.raises(UserError, match=r"meta\.csv:2: hfov_deg"):
        mine_pairs_meta(meta)


def mine_pairs_meta(path):
    from mast3r_sfm_dpp.geo.mining import read_metadata_csv

    return read_metadata_csv(path)
