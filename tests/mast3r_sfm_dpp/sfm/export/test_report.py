"""report.json / report.png against a hand-made scene graph and analytic cameras."""
from __future__ import annotations

import json

import numpy as np
from matplotlib.collections import PathCollection
from matplotlib.quiver import Quiver
from PIL import Image

from mast3r_sfm_dpp.core.types import (
    AlignedComponent,
    Reconstruction,
    RegisteredImage,
    SparsePoints,
)
from mast3r_sfm_dpp.sfm.export.report import build_report, report_figure, write_report
from mast3r_sfm_dpp.sfm.filter import filter_graph

TAU = 0.8
# (image_i, image_j, score, matches): planted so that the expected outcome is known without our code
EDGES = [("a", "b", 0.97, 100), ("b", "c", 0.81, 100), ("a", "c", 1.0, 100), ("c", "d", 0.33, 100),
         ("d", "e", 0.93, 100), ("a", "d", 0.12, 100), ("e", "f", 0.88, 3)]
# kept: a-b, b-c, a-c, d-e -> components {a,b,c} and {d,e}; f isolated (too few matches)
HISTOGRAM_KEPT = {19: 2, 16: 1, 18: 1}  # 0.97 and 1.0 (last bin closed) -> 19; 0.81 -> 16; 0.93 -> 18
HISTOGRAM_DROPPED = {6: 1, 2: 1, 17: 1}  # 0.33 -> 6; 0.12 -> 2; 0.88 (few matches) -> 17


def _ring_component(names: list[str], radius: float, offset: float = 0.0) -> AlignedComponent:
    images = []
    for k, name in enumerate(names):
        angle = offset + 2 * np.pi * k / len(names)
        centre = np.array([radius * np.sin(angle), 0.0, radius * np.cos(angle)])
        forward = -centre / radius  # looking at the origin
        right = np.cross([0.0, 1.0, 0.0], forward)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
        c2w[:3, 3] = centre
        images.append(RegisteredImage(name, c2w, np.array([[100.0, 0, 64], [0, 100, 48], [0, 0, 1]]), (128, 96)))
    sparse = SparsePoints(np.random.default_rng(0).normal(size=(30, 3)).astype(np.float32), np.zeros((30, 3), np.uint8))
    return AlignedComponent(images, sparse, edges=[], stats={"iterations": np.int64(300), "loss": np.float32(0.5),
                                                             "bad": float("nan")})


def _scene():
    graph = filter_graph(EDGES, tau=TAU, images=list("abcdef"))
    recon = Reconstruction([_ring_component(c, 3.0 + k) for k, c in enumerate(graph.components)],
                           dict(graph.isolated))
    return recon, graph


def test_report_counts_edges_components_and_histogram():
    recon, graph = _scene()
    report = build_report(recon, graph.record, dense_counts=[1234, None], timings={"pairwise": 12.5})
    assert report["tau"] == TAU and report["filter_enabled"] is True
    assert [c["images"] for c in report["components"]] == [["a", "b", "c"], ["d", "e"]]
    assert [c["num_dense_points"] for c in report["components"]] == [1234, None]
    assert report["num_images"] == 6 and report["num_registered"] == 5
    assert set(report["unregistered"]) == {"f"} and "matches" in report["unregistered"]["f"]
    edges = report["edges"]
    assert (edges["evaluated"], edges["kept"], edges["dropped"]) == (7, 4, 3)
    assert {(e["image_i"], e["image_j"]) for e in edges["dropped_edges"]} == {("c", "d"), ("a", "d"), ("e", "f")}
    assert sum(edges["dropped_by_reason"].values()) == 3 and len(edges["dropped_by_reason"]) == 3
    hist = report["score_histogram"]
    np.testing.assert_allclose(hist["bin_edges"], np.arange(21) * 0.05, atol=1e-12)
    assert hist["kept"] == [HISTOGRAM_KEPT.get(k, 0) for k in range(20)]
    assert hist["dropped"] == [HISTOGRAM_DROPPED.get(k, 0) for k in range(20)]
    assert report["timings"] == {"pairwise": 12.5}
    assert report["components"][0]["stats"] == {"iterations": 300, "loss": 0.5, "bad": None}
    json.dumps(report, allow_nan=False)  # strictly valid JSON


def test_report_figure_draws_top_views_and_scores():
    recon, graph = _scene()
    report = build_report(recon, graph.record)
    fig = report_figure(recon, report)
    top, hist = fig.axes[0], fig.axes[-1]
    cams = recon.components[0].images
    centres = [c for c in top.collections if isinstance(c, PathCollection) and len(c.get_offsets()) == len(cams)]
    np.testing.assert_allclose(centres[-1].get_offsets(), [[im.center[0], im.center[2]] for im in cams], atol=1e-9)
    quiver = next(c for c in top.collections if isinstance(c, Quiver))
    towards_origin = -np.array([[im.center[0], im.center[2]] for im in cams])
    cosine = np.sum(np.column_stack([quiver.U, quiver.V]) * towards_origin, 1) / (
        np.hypot(quiver.U, quiver.V) * np.linalg.norm(towards_origin, axis=1))
    np.testing.assert_allclose(cosine, 1.0, atol=1e-9)  # arrows point where the cameras look
    heights = [p.get_height() for p in hist.patches]
    assert heights[:20] == [HISTOGRAM_KEPT.get(k, 0) for k in range(20)]
    assert heights[20:] == [HISTOGRAM_DROPPED.get(k, 0) for k in range(20)]
    assert any(np.allclose(line.get_xdata(), TAU) for line in hist.lines)


def test_write_report_files(tmp_path):
    recon, graph = _scene()
    write_report(tmp_path, recon, graph.record)
    assert json.loads((tmp_path / "report.json").read_text())["edges"]["dropped"] == 3
    png = np.asarray(Image.open(tmp_path / "report.png").convert("RGB")).astype(int)
    assert png.shape[0] > 300 and png.shape[1] > 900
    red = (np.abs(png - [214, 39, 40]).sum(-1) < 30).sum()  # matplotlib's tab:red: dropped bars
    green = (np.abs(png - [44, 160, 44]).sum(-1) < 30).sum()  # tab:green: kept bars
    assert red > 50 and green > 50
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json", "report.png"]
