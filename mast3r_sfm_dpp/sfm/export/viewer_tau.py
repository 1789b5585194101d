"""The viewer's tau slider: every edge's score in the page, the keep rule and union-find in a few lines of JS.

Moving the slider re-decides every evaluated edge with the rule of :func:`mast3r_sfm_dpp.sfm.filter.drop_reason`
(filter on: keep iff score >= tau, a NaN score is dropped, too few matches are dropped; self pairs and
repeated pairs stay dropped), finds the connected components of the kept graph (union-find, components
of >= 2 images ranked largest first, ties by first image name, as :func:`~mast3r_sfm_dpp.sfm.filter.filter_graph`)
and restyles the figure with ``Plotly.restyle`` / ``Plotly.relayout``: kept (solid) and dropped (dashed)
edges with their hover text, the colour break of the score scale, the histogram split and its tau line,
and the cameras coloured by the component they would belong to (grey when alone). Nothing is recomputed
but the graph: the reconstruction shown is still the run's; ``align OUT --tau T`` turns the chosen value
into one (from the pair artefacts, without the network).

``window.viewerState`` holds what the page shows (``tau``, ``keptEdges``, ``droppedEdges``,
``components``, ``componentSizes``, ``rendered``: whether the restyles of that value are done);
``window.viewerSetTau(t)`` sets the slider programmatically and returns a promise.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from mast3r_sfm_dpp.sfm.filter import SceneGraphRecord

ALONE_COLOUR = "#bbbbbb"
"""Colour of cameras in no component at the slider's tau."""


@dataclass
class SliderTraces:
    """Indices of the figure's traces and layout items that the slider restyles."""

    kept_lines: int = -1
    kept_marks: int = -1
    dropped_lines: int = -1
    dropped_marks: int = -1
    histogram_kept: int = -1
    histogram_dropped: int = -1
    tau_shape: int = -1
    """Index of the histogram's tau line in ``layout.shapes``."""
    tau_annotation: int = -1
    """Index of its label in ``layout.annotations``."""
    cameras: list[dict] = field(default_factory=list)
    """Per component: ``{"centres": trace index, "frusta": trace index, "names": [...], "labels": [...]}``
    (``labels``: image name of each frustum polyline vertex)."""


def slider_data(record: SceneGraphRecord, centres: dict[str, np.ndarray], traces: SliderTraces,
                hover: list[tuple[str, str]], palette: tuple[str, ...]) -> dict:
    """The JSON the page embeds: every edge (names, score, matches, fixed drop, drawn endpoints, hover parts),
    the rule's parameters, the traces to restyle and the colours."""
    seen: set[frozenset] = set()
    edges = []
    for e, (before, after) in zip(record.edges, hover):
        key = frozenset((e.image_i, e.image_j))
        fixed = e.image_i == e.image_j or key in seen  # dropped whatever tau: self pair, repeated pair
        seen.add(key)
        drawn = e.image_i in centres and e.image_j in centres
        edges.append({
            "i": e.image_i, "j": e.image_j,
            "s": float(e.score) if e.score is not None and math.isfinite(e.score) else None,
            "m": e.num_matches, "x": fixed,
            "a": [float(v) for v in centres[e.image_i]] if drawn else None,
            "b": [float(v) for v in centres[e.image_j]] if drawn else None,
            "h": [before, after],
        })
    names = list(dict.fromkeys([*(n for c in record.components for n in c), *record.isolated,
                                *(n for e in record.edges for n in (e.image_i, e.image_j))]))
    kept = sum(e.kept for e in record.edges)
    summary = {"keptEdges": kept, "droppedEdges": len(record.edges) - kept, "components": len(record.components),
               "componentSizes": [len(c) for c in record.components]}
    return {"tau": record.tau, "minMatches": record.min_matches, "filterEnabled": record.filter_enabled,
            "record": summary, "edges": edges, "images": names, "traces": traces.__dict__, "palette": list(palette),
            "alone": ALONE_COLOUR}


def controls_html(tau: float, filter_enabled: bool) -> str:
    """The slider bar above the plot."""
    note = "" if filter_enabled else " (this run had the filter off)"
    return (
        '<div id="tau-control" style="font:14px sans-serif;margin:8px 12px;display:flex;gap:10px;align-items:center">'
        '<label for="tau-slider"><b>tau</b></label>'
        f'<input type="range" id="tau-slider" min="0" max="1" step="0.01" value="{tau:.2f}" style="width:340px">'
        f'<span id="tau-value" style="font-family:monospace">{tau:.2f}</span>'
        '<span id="tau-summary"></span>'
        f'<button id="tau-reset" type="button">run\'s tau ({tau:.2f})</button>'
        '<span style="color:#666">keep iff score &gt;= tau; points and cameras are the run\'s: '
        f'<code>align OUT --tau T</code> aligns at T{note}</span></div>')


INIT = "viewerTauInit"
"""``window.viewerTauInit()`` wires the slider; the page calls it once the plot is drawn."""

SCRIPT = r"""
window.viewerTauInit = function () {
  const D = JSON.parse(document.getElementById('tau-data').textContent);
  const gd = document.getElementById('viewer');
  const T = D.traces, slider = document.getElementById('tau-slider');
  const fmt = (x) => x.toFixed(2);
  function scale(t) {
    return (t > 0 && t < 1) ? [[0, '#67000d'], [t, '#fc9272'], [t, '#a1d99b'], [1, '#00441b']]
                            : [[0, '#d62728'], [1, '#2ca02c']];
  }
  function dropped(e, t) {  // filter.drop_reason with the filter on
    if (e.x || e.s === null || e.s < t) return true;
    return e.m !== null && e.m < D.minMatches;
  }
  function components(kept) {  // union-find; groups of >= 2 images, largest first, ties by first name
    const parent = new Map(D.images.map((n) => [n, n]));
    const find = (x) => {
      while (parent.get(x) !== x) { parent.set(x, parent.get(parent.get(x))); x = parent.get(x); }
      return x;
    };
    for (const e of kept) { const a = find(e.i), b = find(e.j); if (a !== b) parent.set(a > b ? a : b, a > b ? b : a); }
    const groups = new Map();
    for (const n of D.images) { const r = find(n); if (!groups.has(r)) groups.set(r, []); groups.get(r).push(n); }
    const comps = [...groups.values()].filter((g) => g.length >= 2).map((g) => g.sort());
    comps.sort((a, b) => (b.length - a.length) || (a[0] < b[0] ? -1 : a[0] > b[0] ? 1 : 0));
    return comps;
  }
  function lines(edges) {
    const x = [], y = [], z = [], c = [];
    for (const e of edges) {
      x.push(e.a[0], e.b[0], null); y.push(e.a[1], e.b[1], null); z.push(e.a[2], e.b[2], null);
      const s = e.s === null ? 1 : e.s; c.push(s, s, s);
    }
    return {x, y, z, c};
  }
  function marks(edges, t, verdict) {
    const x = [], y = [], z = [], c = [], text = [];
    for (const e of edges) {
      x.push((e.a[0] + e.b[0]) / 2); y.push((e.a[1] + e.b[1]) / 2); z.push((e.a[2] + e.b[2]) / 2);
      c.push(e.s === null ? 1 : e.s); text.push(e.h[0] + ': ' + verdict + ' (tau ' + fmt(t) + ')' + e.h[1]);
    }
    return {x, y, z, c, text};
  }
  function cameraColours(comps) {
    const colourOf = new Map();
    comps.forEach((g, k) => g.forEach((n) => colourOf.set(n, D.palette[k % D.palette.length])));
    const pick = (n) => colourOf.get(n) || D.alone;
    return T.cameras.map((cam) => ({centres: cam.names.map(pick), frusta: cam.labels.map(pick)}));
  }
  let busy = Promise.resolve(), latest = null;
  function decide(t) {
    const kept = [], drop = [];
    for (const e of D.edges) (dropped(e, t) ? drop : kept).push(e);
    const comps = components(kept);
    window.viewerState = {tau: t, keptEdges: kept.length, droppedEdges: drop.length, components: comps.length,
                          componentSizes: comps.map((g) => g.length), componentImages: comps, rendered: false};
    document.getElementById('tau-value').textContent = fmt(t);
    document.getElementById('tau-summary').textContent =
      kept.length + ' kept / ' + drop.length + ' dropped edges, ' + comps.length + ' component(s)';
    return {kept, drop, comps};
  }
  function render(t, d) {  // one Plotly.update: every restyled trace and the layout at once (one redraw)
    const indices = [], update = {}, layout = {};
    function put(index, attrs) {  // per-trace values; undefined leaves an attribute of a trace untouched
      indices.push(index);
      for (const key of Object.keys(attrs)) {
        if (!(key in update)) update[key] = new Array(indices.length - 1).fill(undefined);
      }
      for (const key of Object.keys(update)) update[key].push(attrs[key]);
    }
    const cs = scale(t);
    if (T.kept_lines >= 0) {
      const dk = d.kept.filter((e) => e.a), dd = d.drop.filter((e) => e.a);
      const lk = lines(dk), ld = lines(dd), mk = marks(dk, t, 'kept'), md = marks(dd, t, 'dropped');
      put(T.kept_lines, {x: lk.x, y: lk.y, z: lk.z, 'line.color': lk.c, 'line.colorscale': cs,
                         name: 'kept edges (' + dk.length + ')'});
      put(T.dropped_lines, {x: ld.x, y: ld.y, z: ld.z, 'line.color': ld.c, 'line.colorscale': cs,
                            name: 'dropped edges (' + dd.length + ')'});
      put(T.kept_marks, {x: mk.x, y: mk.y, z: mk.z, text: mk.text, 'marker.color': mk.c, 'marker.colorscale': cs,
                         'marker.colorbar.tickvals': [0, t, 1],
                         'marker.colorbar.ticktext': ['0', 'tau = ' + fmt(t), '1']});
      put(T.dropped_marks, {x: md.x, y: md.y, z: md.z, text: md.text, 'marker.color': md.c, 'marker.colorscale': cs});
    }
    if (T.histogram_kept >= 0) {
      const score = (es) => es.filter((e) => e.s !== null).map((e) => e.s);
      put(T.histogram_kept, {x: score(d.kept)});
      put(T.histogram_dropped, {x: score(d.drop)});
    }
    if (T.tau_shape >= 0) {
      layout['shapes[' + T.tau_shape + '].x0'] = t; layout['shapes[' + T.tau_shape + '].x1'] = t;
      layout['annotations[' + T.tau_annotation + '].x'] = t;
      layout['annotations[' + T.tau_annotation + '].text'] = 'tau = ' + fmt(t);
    }
    cameraColours(d.comps).forEach((c, k) => {
      put(T.cameras[k].centres, {'marker.color': c.centres});
      put(T.cameras[k].frusta, {'line.color': c.frusta});
    });
    return Plotly.update(gd, update, layout, indices);
  }
  function setTau(t) {
    t = Math.min(1, Math.max(0, Number(t)));
    slider.value = t;
    const d = decide(t);
    latest = t;
    busy = busy.then(async () => {
      if (latest !== t) return;  // a newer value is queued: draw that one only
      await render(t, d);
      if (window.viewerState.tau === t) window.viewerState.rendered = true;
    }).catch((err) => console.error('tau slider: ' + err));
    return busy;
  }
  slider.addEventListener('input', () => setTau(parseFloat(slider.value)));
  document.getElementById('tau-reset').addEventListener('click', () => setTau(D.tau));
  window.viewerSetTau = setTau;
  decide(D.tau);  // the figure shows the run's decisions: nothing to restyle
  if (!D.filterEnabled) {  // the run kept edges whatever their score: say what it did, not what tau would do
    Object.assign(window.viewerState, D.record);
    document.getElementById('tau-summary').textContent = D.record.keptEdges + ' kept / ' +
      D.record.droppedEdges + ' dropped edges, ' + D.record.components + ' component(s) (filter off)';
  }
  window.viewerState.rendered = true;
};
"""


def page_parts(data: dict) -> tuple[str, str]:
    """(HTML of the controls, script block with the data and the JS defining ``window.viewerTauInit``), to go
    before the plot's own script (which calls it once drawn)."""
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    script = (f'<script type="application/json" id="tau-data">{payload}</script>\n'
              f"<script>{SCRIPT}</script>")
    return controls_html(data["tau"], data["filterEnabled"]), script
