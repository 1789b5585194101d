"""viewer.html of a synthetic doppelganger output: content, self-containedness, COLMAP sources, CLI, browser."""
from __future__ import annotations

import re
import shutil
import sys
from html.parser import HTMLParser

import numpy as np
import pytest

pytest.importorskip("plotly", reason="the viewer needs the optional 'viz' extra (pip install plotly)")

from mast3r_sfm_dpp import cli  # noqa: E402
from mast3r_sfm_dpp.core.errors import UserError  # noqa: E402
from mast3r_sfm_dpp.geo.evaluate import geo_eval  # noqa: E402
from mast3r_sfm_dpp.geo.geodesy import enu_to_geodetic
from mast3r_sfm_dpp.geo.sim3 import Sim3RansacConfig
from mast3r_sfm_dpp.integrations.viewer.browser import find_browser, render_in_browser
from mast3r_sfm_dpp.integrations.viewer.demo import write_demo
from mast3r_sfm_dpp.sfm.export.ply import read_ply  # noqa: E402
from mast3r_sfm_dpp.sfm.export.viewer import build_figure, write_viewer
from mast3r_sfm_dpp.sfm.export.viewer_scene import load_scene
from mast3r_sfm_dpp.sfm.filter import Edge, SceneGraphRecord, filter_graph  # noqa: E402
from mast3r_sfm_dpp.sfm.layout import OutputLayout  # noqa: E402
from mast3r_sfm_dpp.testing import SyntheticConfig  # noqa: E402

CONFIG = SyntheticConfig(n_images=5, width=64, height=48, components=2, doppelgangers=2, isolated_image=True,
                         graph="swin-2-noncyclic", stride=4, min_matches=10)
MAX_POINTS = 6000


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    html = write_demo(out, config=CONFIG, max_points=MAX_POINTS)
    return OutputLayout(out), html


class _Loads(HTMLParser):
    """Every URL-valued attribute and every <link>/<script src> of a page."""

    def __init__(self):
        super().__init__()
        self.urls, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for name, value in attrs:
            if name in ("src", "href", "xlink:href", "data", "poster", "srcset", "action") and value:
                self.urls.append((tag, name, value))


def test_html_is_self_contained(demo):
    out, html = demo
    text = html.read_text()
    parser = _Loads()
    parser.feed(text)
    external = [u for u in parser.urls if u[2].lstrip().lower().startswith(("http:", "https:", "//"))]
    assert external == []
    assert "link" not in parser.tags and "@import" not in text and "url(http" not in text
    assert parser.tags.count("script") >= 2 and "Plotly.newPlot" in text
    assert len(text) > 3_000_000  # plotly.js itself is inline


def _traces(fig, **match):
    return [t for t in fig.data if all(getattr(t, k, None) == v for k, v in match.items())]


def test_figure_shows_components_cameras_and_the_cut_edges(demo):
    out, _ = demo
    scene = load_scene(out.root)
    record = SceneGraphRecord.read_json(out.scene_graph_json)
    fig = build_figure(scene, max_points=MAX_POINTS)
    assert len(scene.components) == 2
    for comp in scene.components:
        group = _traces(fig, legendgroup=comp.label)
        legend = [t for t in group if t.showlegend is not False]
        assert len(legend) == 1 and f"{len(comp.images)} images" in legend[0].name
        frusta = next(t for t in group if t.mode == "lines")
        assert set(frusta.text) == {im.name for im in comp.images}
        points = [t for t in group if t.mode == "markers" and t.hoverinfo == "skip"]
        shown = np.concatenate([np.column_stack([t.x, t.y, t.z]) for t in points])
        assert len(shown) <= MAX_POINTS * len(comp.points) / sum(len(c.points) for c in scene.components) + 1
        colours = {t.marker.color for t in points}
        assert len(colours) == len(points) > 5  # one trace per colour bin, image colours
    kept = _traces(fig, legendgroup="kept edges")
    dropped = _traces(fig, legendgroup="dropped edges")
    n_kept = sum(e.kept for e in record.edges)
    assert kept[0].name == f"kept edges ({n_kept})" and dropped[0].name == "dropped edges (2)"
    assert kept[0].line.dash == "solid" and dropped[0].line.dash == "dash"
    hover = dropped[1].text
    for e in (e for e in record.edges if not e.kept):
        text = next(h for h in hover if h.startswith(f"{e.image_i} - {e.image_j}"))
        assert f"score {e.score:.3f}: dropped" in text
        shown = re.findall(r"head[34]\([ij],[ij]\) ([0-9.]+)", text)
        np.testing.assert_allclose(np.array(shown, float), e.probs, atol=5e-4)
    bar = kept[1].marker.colorbar
    assert 0.8 in bar.tickvals and "tau = 0.80" in bar.ticktext
    histograms = [t for t in fig.data if t.type == "histogram"]
    assert sorted(np.concatenate([t.x for t in histograms])) == sorted(e.score for e in record.edges)
    assert any(shape.x0 == 0.8 for shape in fig.layout.shapes)  # tau line on the histogram


def test_components_are_placed_side_by_side(demo):
    out, _ = demo
    scene = load_scene(out.root)
    fig = build_figure(scene, max_points=MAX_POINTS)
    boxes = []
    for comp in scene.components:
        centres = next(t for t in _traces(fig, legendgroup=comp.label) if t.showlegend is not False)
        shown = np.column_stack([centres.x, centres.y, centres.z])
        offset = shown - np.array([im.center for im in comp.images])
        np.testing.assert_allclose(offset, offset[0][None].repeat(len(offset), 0), atol=1e-9)  # a pure shift
        points = np.concatenate([np.column_stack([t.x, t.y, t.z]) for t in _traces(fig, legendgroup=comp.label)
                                 if t.mode == "markers" and t.hoverinfo == "skip"])
        boxes.append(points)
    a, b = boxes
    gaps = [max(b[:, k].min() - a[:, k].max(), a[:, k].min() - b[:, k].max()) for k in range(3)]
    assert max(gaps) > 0  # separable along some axis: the two rooms no longer overlap
    rows = {tuple(p) for p in read_ply(out.component(0).points_ply).xyz.tolist()}
    assert all(tuple(p) in rows for p in boxes[0].astype(np.float32).tolist())  # component 0 is not moved


def test_colmap_model_folders_are_viewable(demo, tmp_path):
    out, _ = demo
    html = write_viewer(out.component(0).sparse_model, tmp_path / "one.html", max_points=1000)
    one = load_scene(out.component(0).sparse_model)
    assert html.is_file() and len(one.components) == 1 and one.record is None
    truth = {im.name: im.center for im in load_scene(out.root).components[0].images}
    for im in one.components[0].images:
        np.testing.assert_allclose(im.center, truth[im.name], atol=1e-9)
    assert len(one.components[0].points) == len(read_ply(out.component(0).sparse_ply))
    for k in (0, 1):
        shutil.copytree(out.component(k).sparse_text, tmp_path / "models" / str(k))
    several = load_scene(tmp_path / "models")
    assert [c.label for c in several.components] == ["model 0", "model 1"]
    with pytest.raises(UserError, match="no COLMAP model found"):
        load_scene(tmp_path)


def test_geo_evaluated_outputs_show_inliers_and_outliers(demo, tmp_path):
    out, _ = demo
    geo_out = tmp_path / "out"
    shutil.copytree(out.root, geo_out)
    images = load_scene(geo_out).components[0].images
    ref = np.array([48.8867, 2.343, 130.0])
    enu = np.array([[10 * im.center[0], -10 * im.center[2], 0.0] for im in images])
    enu[1] += [200.0, 0, 0]  # one wrong geotag: a planted outlier
    tags = dict(zip((im.name for im in images), enu_to_geodetic(enu, ref)))
    geo_eval(geo_out, tags, OutputLayout(geo_out).geo_eval.parent, Sim3RansacConfig(threshold=2.0))
    scene = load_scene(geo_out)
    fig = build_figure(scene, max_points=1000)
    inliers = next(t for t in fig.data if (t.name or "").startswith("cameras, inliers"))
    outliers = next(t for t in fig.data if (t.name or "").startswith("cameras, outliers"))
    assert len(inliers.x) == len(images) - 1 and len(outliers.x) == 1
    assert outliers.text[0].startswith(images[1].name)
    ring = next(t for t in fig.data if t.name == "geo outlier cameras")
    assert len(ring.x) == 1


def test_cli_writes_the_viewer_and_reports_errors(demo, capsys, tmp_path):
    out, html = demo
    target = tmp_path / "again.html"
    assert cli.main(["view", str(out.root), "--output", str(target), "--max-points", "500"]) == 0
    assert target.is_file() and "viewer:" in capsys.readouterr().out
    assert cli.main(["view", str(tmp_path / "missing")]) == 2
    assert "missing: folder not found" in capsys.readouterr().err


def test_missing_plotly_is_a_clear_error(demo, monkeypatch, tmp_path):
    out, _ = demo
    monkeypatch.setitem(sys.modules, "plotly", None)
    monkeypatch.setitem(sys.modules, "plotly.graph_objects", None)
    with pytest.raises(UserError, match=r"pip install 'mast3r_sfm_dpp\[viz\]'"):
        write_viewer(out.root, tmp_path / "x.html")


@pytest.fixture
def chromium():
    """Skips a browser test where playwright or Chromium is missing (the QuickJS test still checks the page's JS)."""
    pytest.importorskip("playwright", reason="browser test needs playwright (pip install playwright)")
    if find_browser() is None:
        pytest.skip("browser test needs Chromium (apt-get install chromium)")


@pytest.mark.slow
@pytest.mark.usefixtures("chromium")
def test_renders_in_headless_chromium_without_errors_or_requests(demo, tmp_path):
    _, html = demo
    shot = tmp_path / "shot.png"
    result = render_in_browser(html, shot, timeout_s=60)
    assert result.errors == [] and result.requests == []
    assert result.ready_ms is not None and result.canvas_box is not None
    from PIL import Image

    box = result.canvas_box
    image = np.asarray(Image.open(shot).convert("RGB")).astype(float)
    canvas = image[int(box["y"]):int(box["y"] + box["height"]), int(box["x"]):int(box["x"] + box["width"])]
    assert canvas.size and canvas.std() > 10  # not a blank canvas
    assert len(np.unique(canvas.reshape(-1, 3) // 32, axis=0)) > 10  # image colours, not a flat fill


def _varied_scores(out, tmp_path):
    """A copy of the demo output whose edges have spread-out scores (two decimals, one NaN, one edge with too
    few matches), so that moving tau splits and merges components; returns the folder and its record."""
    folder = tmp_path / "varied"
    shutil.copytree(out.root, folder)
    layout = OutputLayout(folder)
    record = SceneGraphRecord.read_json(layout.scene_graph_json)
    rng = np.random.default_rng(5)
    for e in record.edges:
        e.score = float(np.round(rng.uniform(0.05, 0.99), 2))
    record.edges[0].score = float("nan")
    record.edges[1].num_matches = record.min_matches - 1
    graph = filter_graph([_edge(e) for e in record.edges], record.tau, record.min_matches, images=_names(record))
    graph.record.write_json(layout.scene_graph_json)
    write_viewer(folder, max_points=2000)
    return folder, graph.record


def _edge(e):
    return Edge(e.image_i, e.image_j, e.score, e.num_matches, tuple(e.probs), e.branch)


def _names(record):
    return [*(n for c in record.components for n in c), *record.isolated]


@pytest.mark.slow
@pytest.mark.usefixtures("chromium")
def test_tau_slider_recounts_kept_edges_and_components_like_filter_graph(demo, tmp_path):
    from mast3r_sfm_dpp.integrations.viewer.browser import slider_states
    from mast3r_sfm_dpp.sfm.export.viewer import COMPONENT_COLOURS
    from mast3r_sfm_dpp.sfm.export.viewer_tau import ALONE_COLOUR

    out, _ = demo
    folder, record = _varied_scores(out, tmp_path)
    scores = sorted({e.score for e in record.edges if np.isfinite(e.score)})
    taus = [0.0, scores[len(scores) // 3], 0.5, scores[2 * len(scores) // 3], 0.9, 1.0, record.tau]
    result, states = slider_states(OutputLayout(folder).viewer, taus, timeout_s=60)
    assert result.errors == [] and result.requests == [] and len(states) == len(taus) + 1
    shown = load_scene(folder)
    drawn_names = {im.name for c in shown.components for im in c.images}
    counts = set()
    for tau, state in zip([record.tau, *taus], states):
        assert state["tau"] == pytest.approx(tau) and state["rendered"] is True
        truth = filter_graph([_edge(e) for e in record.edges], state["tau"], record.min_matches, images=_names(record))
        assert state["keptEdges"] == sum(truth.kept)
        assert state["droppedEdges"] == len(record.edges) - sum(truth.kept)
        assert state["components"] == len(truth.components)
        assert state["componentImages"] == truth.components  # same groups, same ranking
        counts.add((state["keptEdges"], state["components"]))
        # the figure follows: kept/dropped edge traces, hover verdicts, camera colours per component
        traces = {t["name"].split(" (")[0]: t for t in state["traces"] if t["name"]}
        drawn = [e for e, keep in zip(truth.edges, truth.kept)
                 if keep and e.image_i in drawn_names and e.image_j in drawn_names]
        kept_trace = traces["kept edges"]
        assert kept_trace["name"] == f"kept edges ({len(drawn)})" and kept_trace["n"] == 3 * len(drawn)
        marks = [t for t in state["traces"] if t["text"] and any(": kept (tau" in x for x in t["text"])]
        assert all(f"(tau {state['tau']:.2f})" in x for t in marks for x in t["text"])
        colour_of = {}
        for t in state["traces"]:
            if t["name"].startswith("component ") and t["marker_color"]:
                comp = next(c for c in shown.components if t["name"].startswith(c.label))
                colour_of.update({im.name: col for im, col in zip(comp.images, t["marker_color"])})
        if state is not states[0]:  # the page as opened keeps the run's colours, a move recolours
            for k, group in enumerate(truth.components):
                colour = COMPONENT_COLOURS[k % len(COMPONENT_COLOURS)]
                assert {colour_of[n] for n in group if n in colour_of} == {colour}
            alone = drawn_names - {n for g in truth.components for n in g}
            assert {colour_of[n] for n in alone} <= {ALONE_COLOUR}
    assert len(counts) >= 4  # the sweep really changed the graph
    assert states[-1]["keptEdges"] == states[0]["keptEdges"] == sum(e.kept for e in record.edges)


def _js_function(source: str, name: str) -> str:
    """The text of ``function NAME(...) { ... }`` in ``source`` (braces matched; none occur in its strings)."""
    start = source.index(f"function {name}(")
    depth = 0
    for k in range(source.index("{", start), len(source)):
        depth += {"{": 1, "}": -1}.get(source[k], 0)
        if depth == 0:
            return source[start:k + 1]
    raise AssertionError(f"function {name} is not closed")


def test_page_keep_rule_js_decides_like_filter_graph_without_a_browser(demo, tmp_path):
    """The page's own ``dropped``/``components``/``decide`` JS, run in QuickJS on the data embedded in the page.

    This checks the keep rule (score >= tau: an edge scored exactly tau is kept; NaN and too few matches are
    dropped), the union-find and the counts the slider shows, edge by edge, against filter_graph at taus that
    include every score itself. It does not check the DOM wiring or the Plotly restyle (the Chromium tests do).
    """
    import json

    import quickjs

    from mast3r_sfm_dpp.sfm.export.viewer_tau import SCRIPT

    out, _ = demo
    folder, record = _varied_scores(out, tmp_path)
    page = OutputLayout(folder).viewer.read_text()
    payload = re.search(r'<script type="application/json" id="tau-data">(.*?)</script>', page, re.S).group(1)
    ctx = quickjs.Context()
    ctx.eval("var window = {}; var document = {getElementById: function () { return {}; }};"
             "const fmt = (x) => x.toFixed(2);"
             f"const D = {payload};"
             + "".join(_js_function(SCRIPT, name) for name in ("dropped", "components", "decide")))
    scores = sorted({e.score for e in record.edges if np.isfinite(e.score)})
    taus = [0.0, *scores, *(s + 1e-9 for s in scores[::3]), 0.5, 1.0, record.tau]
    kept_counts = set()
    for tau in taus:
        got = json.loads(ctx.eval(f"(function (t) {{ const d = decide(t); return JSON.stringify("
                                  f"{{kept: d.kept.map((e) => [e.i, e.j]), state: window.viewerState}}); }})"
                                  f"({float(tau)!r})"))
        truth = filter_graph([_edge(e) for e in record.edges], tau, record.min_matches, images=_names(record))
        want = [[e.image_i, e.image_j] for e, keep in zip(truth.edges, truth.kept) if keep]
        assert sorted(got["kept"]) == sorted(want), tau
        state = got["state"]
        assert state["keptEdges"] == sum(truth.kept) and state["droppedEdges"] == len(record.edges) - sum(truth.kept)
        assert state["componentImages"] == truth.components, tau  # same groups, same ranking
        kept_counts.add(state["keptEdges"])
    assert len(kept_counts) >= 4  # the sweep really moved edges across tau
    at = scores[len(scores) // 2]  # an edge scored exactly tau is kept, just above tau it is dropped
    on = json.loads(ctx.eval(f"JSON.stringify(decide({at!r}).kept.map((e) => e.s))"))
    above = json.loads(ctx.eval(f"JSON.stringify(decide({at + 1e-9!r}).kept.map((e) => e.s))"))
    assert at in on and at not in above


def test_the_page_embeds_every_edge_for_the_slider(demo):
    from mast3r_sfm_dpp.sfm.export.viewer import _build
    from mast3r_sfm_dpp.sfm.filter import EdgeRecord

    out, html = demo
    scene = load_scene(out.root)
    first = scene.record.edges[0]
    scene.record.edges += [EdgeRecord(first.image_j, first.image_i, list(first.probs), 0.99, "max", 100, False,
                                      "duplicate pair"),
                           EdgeRecord("img_010.png", "img_000.png", [float("nan")] * 4, float("nan"), "", None, False,
                                      "no doppelganger score (NaN)")]
    _, data = _build(scene, 1000, 0, True)
    assert len(data["edges"]) == len(scene.record.edges) and data["tau"] == scene.tau
    assert data["minMatches"] == scene.record.min_matches and data["filterEnabled"] is True
    dup, nan = data["edges"][-2:]
    assert dup["x"] is True and not any(e["x"] for e in data["edges"][:-2])  # a repeated pair stays dropped
    assert nan["s"] is None and nan["a"] is None  # NaN score; img_010 is not drawn (unregistered)
    assert "img_010.png" in data["images"]
    text = html.read_text()
    assert 'id="tau-slider"' in text and 'id="tau-data"' in text and "Plotly.update" in text
    assert text.index('id="tau-data"') < text.index("Plotly.newPlot")  # defined before the plot calls its init
