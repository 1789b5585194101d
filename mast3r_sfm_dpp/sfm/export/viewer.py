"""A self-contained HTML viewer of reconstructions and of their doppelganger scene graph.

``write_viewer(source)`` writes one ``viewer.html`` that opens offline in any browser (plotly's
offline mode: plotly.js is embedded inline; no external script, style or font). ``source`` is a
``run`` output folder (see :mod:`mast3r_sfm_dpp.sfm.layout`) or a COLMAP sparse model folder
(one model, or numbered models ``0/``, ``1/``, ...). It shows

* every component's point cloud (uniformly subsampled to ``max_points`` in total, image colours
  quantised to :data:`~.viewer_layout.COLOUR_LEVELS` per channel), its camera pyramids (image name on hover) and
  camera centres in one colour per component, and one legend entry per component that toggles it;
* the scene graph: kept edges (solid) and dropped edges (dashed) between camera centres, coloured by
  score on a scale that breaks at tau (marked on the colour bar), the four probabilities on hover
  (at the edge midpoints); a histogram of all evaluated scores with tau marked;
* a tau slider above the plot (when the scene graph is known, :mod:`~mast3r_sfm_dpp.sfm.export.viewer_tau`):
  every edge re-decided in the page at the slider's tau, edges restyled kept/dropped, cameras re-coloured
  by the component they would fall in, the kept-edge and component counts shown;
* for geo-evaluated outputs (``OUT/geo/geo_eval.json``), a top view in ENU metres of the geotags and
  the Sim(3)-aligned camera centres, RANSAC inliers and outliers marked, and outlier cameras ringed
  in 3D.

Components have independent world frames, so by default they are drawn side by side across the
initial view (``side_by_side=False`` draws them in their own frames, overlapping). plotly is the optional extra
``viz`` (``pip install 'mast3r_sfm_dpp[viz]'``).
"""
from __future__ import annotations

import logging
from html import escape
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.lock import folder_lock
from mast3r_sfm_dpp.sfm.export.cameras import (
    FRUSTUM_EDGES,
    default_frustum_depth,
    frustum_vertices,
)
from mast3r_sfm_dpp.sfm.export.ply import PointCloud
from mast3r_sfm_dpp.sfm.export.viewer_layout import (
    colour_bins,
    component_offsets,
    segment_polyline,
    split_points,
    view_axes,
)
from mast3r_sfm_dpp.sfm.export.viewer_scene import (
    ViewerComponent,
    ViewerScene,
    load_scene,
)
from mast3r_sfm_dpp.sfm.export.viewer_tau import INIT as TAU_INIT
from mast3r_sfm_dpp.sfm.export.viewer_tau import SliderTraces, page_parts, slider_data
from mast3r_sfm_dpp.sfm.filter import EdgeRecord
from mast3r_sfm_dpp.sfm.layout import CONFIG, OutputLayout

log = logging.getLogger(__name__)

DEFAULT_MAX_POINTS = 200_000
"""Points drawn in total over all components (a size browsers render smoothly)."""

COMPONENT_COLOURS = ("#1f77b4", "#ff7f0e", "#9467bd", "#17becf", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22")
"""Colours of the components' cameras (cycled); green and red are left to kept / dropped edges."""

KEPT_COLOUR, DROPPED_COLOUR = "#2ca02c", "#d62728"


# ---------------------------------------------------------------------------------------------- figure
def _plotly():
    try:
        import plotly.graph_objects as go
        from plotly.subplots import make_subplots
    except ImportError:
        raise UserError("the HTML viewer needs plotly, the optional 'viz' extra: "
                        "pip install 'mast3r_sfm_dpp[viz]' (or: pip install plotly)") from None
    return go, make_subplots


def _score_colourscale(tau: float | None) -> list:
    """Red below tau, green at and above (sharp break at tau); a plain red-green ramp without tau."""
    if tau is None or not 0 < tau < 1:
        return [[0, DROPPED_COLOUR], [1, KEPT_COLOUR]]
    return [[0, "#67000d"], [tau, "#fc9272"], [tau, "#a1d99b"], [1, "#00441b"]]


def _edge_hover_parts(edge: EdgeRecord) -> tuple[str, str]:
    """Hover text of an edge before and after its verdict (the tau slider rewrites the verdict)."""
    p = ["n/a" if not np.isfinite(v) else f"{v:.3f}" for v in np.asarray(edge.probs, float)]
    return (f"{edge.image_i} - {edge.image_j}<br>score {edge.score:.3f}",
            f"<br>head3(i,j) {p[0]}, head4(i,j) {p[1]}<br>head3(j,i) {p[2]}, head4(j,i) {p[3]}")


def _edge_hover(edge: EdgeRecord, tau: float | None) -> str:
    before, after = _edge_hover_parts(edge)
    verdict = "kept" if edge.kept else "dropped"
    rule = "" if tau is None else f" (tau {tau:.2f})"
    return f"{before}: {verdict}{rule}{after}"


def build_figure(scene: ViewerScene, max_points: int = DEFAULT_MAX_POINTS, seed: int = 0,
                 side_by_side: bool = True):
    """The plotly figure of ``scene`` (see the module docstring)."""
    return _build(scene, max_points, seed, side_by_side)[0]


def _build(scene: ViewerScene, max_points: int, seed: int, side_by_side: bool):
    """The figure, and what the tau slider needs: the traces to restyle, the drawn camera centres, the edges'
    hover text around the verdict (``None`` without a scene graph)."""
    go, make_subplots = _plotly()
    panels = (["histogram"] if scene.edges else []) + (["geo"] if scene.geo else [])
    if panels:  # the 3D scene on the left, up to two 2D panels stacked on the right
        specs = [[{"type": "scene", "rowspan": 2}, {"type": "xy"}], [None, {"type": "xy"} if len(panels) > 1 else None]]
        fig = make_subplots(rows=2, cols=2, specs=specs, column_widths=[0.74, 0.26], horizontal_spacing=0.07,
                            vertical_spacing=0.16, subplot_titles=["", *(_PANEL_TITLES[p] for p in panels)])
    else:
        fig = make_subplots(rows=1, cols=1, specs=[[{"type": "scene"}]])
    up, back, right = view_axes(scene.components)
    offsets = component_offsets(scene.components, right, side_by_side)
    clouds = split_points(scene.components, max_points, seed)
    centres: dict[str, np.ndarray] = {}
    traces = SliderTraces()
    for k, (comp, cloud, offset) in enumerate(zip(scene.components, clouds, offsets)):
        colour = COMPONENT_COLOURS[k % len(COMPONENT_COLOURS)]
        comp_centres = np.array([im.center for im in comp.images]).reshape(-1, 3) + offset
        centres.update({im.name: c for im, c in zip(comp.images, comp_centres)})
        traces.cameras.append(_add_component(fig, go, comp, cloud, offset, comp_centres, colour))
    if scene.edges:
        _add_edges(fig, go, scene, centres, traces)
        _add_histogram(fig, go, scene, row=1 + panels.index("histogram"), traces=traces)
    if scene.geo:
        _add_geo(fig, go, scene, centres, row=1 + panels.index("geo"))
    _layout(fig, scene, side_by_side, legend_below=len(panels) == 1, up=up, back=back)
    slider = None
    if scene.record is not None:
        hover = [_edge_hover_parts(e) for e in scene.edges]
        slider = slider_data(scene.record, centres, traces, hover, COMPONENT_COLOURS)
    return fig, slider


_PANEL_TITLES = {"histogram": "doppelganger scores of evaluated pairs", "geo": "geotags (ENU, top view)"}


def _add_component(fig, go, comp: ViewerComponent, cloud: PointCloud, offset: np.ndarray, centres: np.ndarray,
                   colour: str) -> dict:
    """Points (one trace per colour bin), camera pyramids and centres; one legend entry toggles them all.

    Returns the camera traces for the tau slider (:attr:`SliderTraces.cameras`)."""
    name = f"{comp.label}: {len(comp.images)} images, {len(cloud):,} points shown"
    xyz = (cloud.xyz + offset.astype(np.float32)).astype(np.float32)
    for index, hex_colour in colour_bins(cloud.rgb):
        fig.add_trace(go.Scatter3d(
            x=xyz[index, 0], y=xyz[index, 1], z=xyz[index, 2], mode="markers", marker=dict(size=1.6, color=hex_colour),
            hoverinfo="skip", legendgroup=comp.label, showlegend=False), row=1, col=1)
    depth = default_frustum_depth(np.vstack([centres, xyz]))
    segments, labels = [], []
    for image in comp.images:
        v = frustum_vertices(image.cam2world, image.K, image.size, depth) + offset
        segments += [(v[a], v[b]) for a, b in FRUSTUM_EDGES]
        labels += [image.name] * (3 * len(FRUSTUM_EDGES))
    lines = segment_polyline(segments)
    fig.add_trace(go.Scatter3d(
        x=lines[:, 0], y=lines[:, 1], z=lines[:, 2], mode="lines", text=labels, line=dict(color=colour, width=3),
        hovertemplate="%{text}<extra></extra>", legendgroup=comp.label, showlegend=False), row=1, col=1)
    fig.add_trace(go.Scatter3d(
        x=centres[:, 0], y=centres[:, 1], z=centres[:, 2], mode="markers", name=name,
        text=[im.name for im in comp.images], marker=dict(size=3, color=colour),
        hovertemplate=f"%{{text}}<extra>{comp.label}</extra>", legendgroup=comp.label), row=1, col=1)
    n = len(fig.data)
    return {"frusta": n - 2, "centres": n - 1, "names": [im.name for im in comp.images], "labels": labels}


def _add_edges(fig, go, scene: ViewerScene, centres: dict[str, np.ndarray], traces: SliderTraces) -> None:
    """Kept (solid) and dropped (dashed) edges, coloured by score, with hover markers at their midpoints.

    Both traces exist even when empty, for the tau slider to fill."""
    drawn = [e for e in scene.edges if e.image_i in centres and e.image_j in centres]
    colourscale = _score_colourscale(scene.tau)
    tick = {} if scene.tau is None else dict(tickvals=[0, scene.tau, 1], ticktext=["0", f"tau = {scene.tau:.2f}", "1"])
    colourbar = dict(title=dict(text="pair score"), x=0.76, xanchor="left", y=0.02, yanchor="bottom", len=0.4,
                     thickness=14, **tick)
    for kept, dash, name in ((True, "solid", "kept edges"), (False, "dash", "dropped edges")):
        edges = [e for e in drawn if e.kept == kept]
        scores = np.nan_to_num(np.array([e.score for e in edges], float), nan=1.0)
        lines = segment_polyline([(centres[e.image_i], centres[e.image_j]) for e in edges])
        fig.add_trace(go.Scatter3d(
            x=lines[:, 0], y=lines[:, 1], z=lines[:, 2], mode="lines", name=f"{name} ({len(edges)})",
            line=dict(color=np.repeat(scores, 3), colorscale=colourscale, cmin=0, cmax=1, width=6, dash=dash),
            hoverinfo="skip", legendgroup=name), row=1, col=1)
        mid = np.array([(centres[e.image_i] + centres[e.image_j]) / 2 for e in edges]).reshape(-1, 3)
        fig.add_trace(go.Scatter3d(
            x=mid[:, 0], y=mid[:, 1], z=mid[:, 2], mode="markers", text=[_edge_hover(e, scene.tau) for e in edges],
            marker=dict(size=4, color=scores, colorscale=colourscale, cmin=0, cmax=1, showscale=kept,
                        colorbar=colourbar),
            hovertemplate="%{text}<extra></extra>", legendgroup=name, showlegend=False), row=1, col=1)
        lines_index, marks_index = len(fig.data) - 2, len(fig.data) - 1
        if kept:
            traces.kept_lines, traces.kept_marks = lines_index, marks_index
        else:
            traces.dropped_lines, traces.dropped_marks = lines_index, marks_index


def _add_histogram(fig, go, scene: ViewerScene, row: int, traces: SliderTraces) -> None:
    bins = dict(start=0.0, end=1.0, size=0.05)
    for kept, colour, name in ((True, KEPT_COLOUR, "kept"), (False, DROPPED_COLOUR, "dropped")):
        scores = np.array([e.score for e in scene.edges if e.kept == kept], float)
        fig.add_trace(go.Histogram(x=scores[np.isfinite(scores)], xbins=bins, marker_color=colour,
                                   name=f"{name} pairs", legendgroup="histogram", showlegend=False,
                                   hovertemplate=f"{name}: %{{y}} pairs in %{{x}}<extra></extra>"), row=row, col=2)
        if kept:
            traces.histogram_kept = len(fig.data) - 1
        else:
            traces.histogram_dropped = len(fig.data) - 1
    fig.update_layout(barmode="stack")
    fig.update_xaxes(title_text="score", range=[0, 1], row=row, col=2)
    fig.update_yaxes(title_text="pairs", row=row, col=2)
    if scene.tau is not None:
        fig.add_vline(x=scene.tau, line_dash="dash", line_color="black", row=row, col=2,
                      annotation_text=f"tau = {scene.tau:.2f}", annotation_position="top left")
        traces.tau_shape, traces.tau_annotation = len(fig.layout.shapes) - 1, len(fig.layout.annotations) - 1


def _add_geo(fig, go, scene: ViewerScene, centres: dict[str, np.ndarray], row: int) -> None:
    cams = [c for comp in scene.geo.get("components", []) for c in comp.get("cameras", [])]
    if not cams:
        return
    geotag = np.array([c["geotag_enu"] for c in cams], float)
    aligned = np.array([c["aligned_enu"] for c in cams], float)
    inlier = np.array([bool(c["inlier"]) for c in cams])
    names = [c["name"] for c in cams]
    links = segment_polyline(list(zip(geotag, aligned)))
    fig.add_trace(go.Scatter(x=links[:, 0], y=links[:, 1], mode="lines", line=dict(color="#999999", width=1),
                             hoverinfo="skip", showlegend=False), row=row, col=2)
    ratio = scene.geo.get("weighted_inlier_ratio")
    fig.add_trace(go.Scatter(x=geotag[:, 0], y=geotag[:, 1], mode="markers",
                             name="geotags" + ("" if ratio is None else f" (inlier ratio {ratio:.2f})"),
                             marker=dict(symbol="x", color="black", size=7), text=names, legendgroup="geo",
                             hovertemplate="%{text}: geotag<extra></extra>"), row=row, col=2)
    for mask, colour, name in ((inlier, KEPT_COLOUR, "inliers"), (~inlier, DROPPED_COLOUR, "outliers")):
        residual = [f"{names[k]}: {cams[k]['residual_m']:.2f} m" for k in np.flatnonzero(mask)]
        fig.add_trace(go.Scatter(x=aligned[mask, 0], y=aligned[mask, 1], mode="markers",
                                 name=f"cameras, {name} ({int(mask.sum())})", marker=dict(color=colour, size=7),
                                 text=residual, legendgroup="geo", hovertemplate="%{text}<extra></extra>"),
                      row=row, col=2)
    ringed = np.array([centres[n] for n, ok in zip(names, inlier) if not ok and n in centres]).reshape(-1, 3)
    if len(ringed):
        fig.add_trace(go.Scatter3d(x=ringed[:, 0], y=ringed[:, 1], z=ringed[:, 2], mode="markers",
                                   name="geo outlier cameras", legendgroup="geo",
                                   marker=dict(size=9, color="rgba(0,0,0,0)", line=dict(color=DROPPED_COLOUR, width=3)),
                                   hoverinfo="skip"), row=1, col=1)
    fig.update_xaxes(title_text="east (m)", row=row, col=2)
    fig.update_yaxes(title_text="north (m)", scaleanchor=f"x{'' if row == 1 else row}", row=row, col=2)


def _layout(fig, scene: ViewerScene, side_by_side: bool, legend_below: bool, up: np.ndarray, back: np.ndarray) -> None:
    eye = 0.6 * back + up  # about 60 degrees above the horizon
    eye /= np.linalg.norm(eye)
    n_images = sum(len(c.images) for c in scene.components)
    subtitle = [f"{len(scene.components)} component(s), {n_images} registered image(s)"]
    if scene.unregistered:
        subtitle.append(f"{len(scene.unregistered)} unregistered")
    if scene.record is not None:
        subtitle.append(f"tau {scene.tau:.2f} (keep iff score >= tau)" if scene.record.filter_enabled
                        else f"doppelganger filter off (tau {scene.tau:.2f} marked for reference)")
    if side_by_side and len(scene.components) > 1:
        subtitle.append("components shown side by side (each in its own frame)")
    axis = dict(showbackground=False, showspikes=False, title=dict(text=""))
    fig.update_layout(
        title=dict(text=f"{scene.title}<br><sup>{'; '.join(subtitle)}</sup>", x=0.01),
        height=820, margin=dict(l=10, r=10, t=70, b=10),
        legend=dict(itemsizing="constant", **(dict(x=0.84, y=0.42, yanchor="top") if legend_below else {})),
        scene=dict(aspectmode="data", xaxis=axis, yaxis=axis, zaxis=axis, dragmode="orbit",
                   camera=dict(up=dict(zip("xyz", up.tolist())), eye=dict(zip("xyz", (2.2 * eye).tolist())))),
        template="plotly_white")
    if scene.unregistered:
        lines = [f"{name}: {why}" for name, why in sorted(scene.unregistered.items())[:12]]
        if len(scene.unregistered) > 12:
            lines.append(f"... and {len(scene.unregistered) - 12} more")
        fig.add_annotation(text="unregistered:<br>" + "<br>".join(lines), xref="paper", yref="paper", x=0, y=0,
                           xanchor="left", yanchor="bottom", showarrow=False, align="left", font=dict(size=10))


# ---------------------------------------------------------------------------------------------- HTML
READY_FLAG = "viewerReady"
"""``window.viewerReady`` holds ``performance.now()`` (ms) once the plot has been drawn (and the tau slider wired)."""


def viewer_html(scene: ViewerScene, max_points: int = DEFAULT_MAX_POINTS, seed: int = 0,
                side_by_side: bool = True) -> str:
    """One self-contained HTML page (plotly.js inline) of ``scene``."""
    fig, slider = _build(scene, max_points, seed, side_by_side)
    html = fig.to_html(include_plotlyjs=True, full_html=True, include_mathjax=False, div_id="viewer",
                       config={"displaylogo": False, "responsive": True, "scrollZoom": True},
                       post_script=f"window.{TAU_INIT} && window.{TAU_INIT}(); "
                                   f"window.{READY_FLAG} = performance.now();")
    title = f"<title>{escape(scene.title)} - mast3r_sfm_dpp viewer</title>"
    html = html.replace("<head>", f"<head>{title}", 1)
    if slider is not None:  # the tau slider above the plot; its data and code before the plot's script
        controls, script = page_parts(slider)
        html = html.replace("<body>", f"<body>{controls}{script}", 1)
    return html


def write_viewer(source: Path, html_path: Path | None = None, max_points: int = DEFAULT_MAX_POINTS,
                 seed: int = 0, side_by_side: bool = True, lock: bool = True) -> Path:
    """Write the viewer of ``source`` (run output folder or COLMAP model folder) and return its path.

    ``html_path`` defaults to ``source/viewer.html``; points are subsampled with ``seed``. ``lock``: hold the
    lock of the output folder that holds ``source`` (:func:`viewer_folder`) meanwhile, so that the viewer
    never reads a folder another command is rewriting (:class:`~mast3r_sfm_dpp.core.lock.FolderBusy`
    otherwise); off when the caller writes that folder itself.
    """
    source = Path(source)
    if lock and source.is_dir():
        with folder_lock(viewer_folder(source), "view"):
            return write_viewer(source, html_path, max_points, seed, side_by_side, lock=False)
    scene = load_scene(source)
    html_path = Path(html_path) if html_path is not None else source / OutputLayout(source).viewer.name
    data = viewer_html(scene, max_points, seed, side_by_side).encode("utf-8")
    atomic_write_bytes(html_path, lambda f: f.write(data))
    log.info("viewer: %s (%.1f MB, %d component(s))", html_path, len(data) / 1e6, len(scene.components))
    return html_path


VIEWER_FOLDER_DEPTH = 3
"""How far up :func:`viewer_folder` looks for the output folder of a model folder (``OUT/sparse/0``,
``OUT/components/000/sparse``)."""


def viewer_folder(source: Path) -> Path:
    """The output folder that holds ``source``: the nearest of it and its parents (up to
    :data:`VIEWER_FOLDER_DEPTH` levels) with a run manifest, else ``source`` itself."""
    source = Path(source).absolute()
    for folder in [source, *source.parents][:VIEWER_FOLDER_DEPTH + 1]:
        if (folder / CONFIG).is_file():
            return folder
    return source
