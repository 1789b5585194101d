"""The run report: ``report.json`` (what was reconstructed and what was cut) and ``report.png``.

``report.json``::

    {"format": "mast3r_sfm_dpp/report", "version": 1, "tau": 0.8, "filter_enabled": true,
     "num_images": 12, "num_registered": 11,
     "components": [{"index": 0, "folder": "components/000", "num_images": 6, "images": [...],
                     "num_sparse_points": 900, "num_dense_points": 120000 | null,
                     "num_edges": 9, "stage": "refine" | "coarse" | ..., "stats": {...}}, ...],
     "unregistered": {"name": "reason", ...},
     "edges": {"evaluated": 20, "kept": 15, "dropped": 5, "dropped_by_reason": {"reason": 5},
               "dropped_edges": [{"image_i", "image_j", "score", "reason"}, ...]},
     "score_histogram": {"bin_edges": [0, 0.05, ..., 1], "kept": [...], "dropped": [...]},
     "timings": {"stage": seconds, ...}}

``stage``: the alignment stage whose result the component is (the fine stage's when it lowered its
objective, else the coarse one's; ``null`` for components that were not aligned here).
Histogram bins are ``[e_k, e_{k+1})`` with the last one closed; NaN scores are not counted.
``report.png``: the camera layout of each component seen from above (the x/z plane; y is the root
camera's down axis) with centres and viewing directions, and the histogram of pair scores with tau.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.jsonsafe import json_safe, write_json
from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.sfm.filter import EdgeRecord, SceneGraphRecord
from mast3r_sfm_dpp.sfm.layout import COMPONENTS, OutputLayout

log = logging.getLogger(__name__)

FORMAT = "mast3r_sfm_dpp/report"
VERSION = 1
HISTOGRAM_BINS = 20
"""Equal bins over [0, 1]."""
MAX_PANELS = 6
"""Component top views drawn in report.png (largest first)."""


def score_histogram(edges: list[EdgeRecord], bins: int = HISTOGRAM_BINS) -> dict:
    """Counts of kept and dropped edges per score bin over [0, 1]."""
    edges_ = np.linspace(0.0, 1.0, bins + 1)
    out = {"bin_edges": edges_.round(10).tolist()}
    for name, kept in (("kept", True), ("dropped", False)):
        scores = np.array([e.score for e in edges if e.kept == kept], float)
        out[name] = np.histogram(scores[np.isfinite(scores)], bins=edges_)[0].tolist()
    return out


def build_report(recon: Reconstruction, record: SceneGraphRecord | None,
                 dense_counts: list[int | None] | None = None, timings: dict[str, float] | None = None) -> dict:
    """The ``report.json`` content (see the module docstring).

    ``record``: the scene graph filtering record (``None``: no scene graph, e.g. an imported model);
    ``dense_counts``: exported dense points per component (``None`` entries when not exported).
    """
    edges = record.edges if record is not None else []
    dense_counts = dense_counts or [None] * len(recon.components)
    components = []
    for k, (comp, dense) in enumerate(zip(recon.components, dense_counts)):
        components.append({
            "index": k, "folder": f"{COMPONENTS}/{k:03d}", "num_images": len(comp.images), "images": comp.names,
            "num_sparse_points": int(len(comp.sparse.xyz)), "num_dense_points": dense,
            "num_edges": len(comp.edges), "stage": comp.stats.get("stage"), "stats": json_safe(comp.stats)})
    dropped = [e for e in edges if not e.kept]
    by_reason: dict[str, int] = {}
    for e in dropped:
        by_reason[e.reason] = by_reason.get(e.reason, 0) + 1
    registered = len({n for c in recon.components for n in c.names})  # images, not model memberships
    return {
        "format": FORMAT, "version": VERSION, "tau": None if record is None else record.tau,
        "filter_enabled": None if record is None else record.filter_enabled,
        "num_images": registered + len(recon.unregistered), "num_registered": registered,
        "components": components, "unregistered": dict(recon.unregistered),
        "edges": {"evaluated": len(edges), "kept": len(edges) - len(dropped), "dropped": len(dropped),
                  "dropped_by_reason": by_reason,
                  "dropped_edges": [{"image_i": e.image_i, "image_j": e.image_j, "score": json_safe(e.score),
                                     "reason": e.reason} for e in dropped]},
        "score_histogram": score_histogram(edges),
        "timings": json_safe(dict(timings or {})),
    }


def report_figure(recon: Reconstruction, report: dict):
    """The matplotlib figure of ``report.png``: top views of the components and the score histogram."""
    from matplotlib.figure import Figure

    shown = recon.components[:MAX_PANELS]
    panels = len(shown) + 1
    cols = min(3, panels)
    rows = math.ceil(panels / cols)
    fig = Figure(figsize=(4.4 * cols, 4.2 * rows + 0.4), layout="constrained")
    fig.suptitle(f"{report['num_registered']}/{report['num_images']} images registered in "
                 f"{len(recon.components)} component(s); {report['edges']['kept']} kept / "
                 f"{report['edges']['dropped']} dropped edges")
    for k, comp in enumerate(shown):
        ax = fig.add_subplot(rows, cols, k + 1)
        _top_view(ax, comp)
        ax.set_title(f"component {k:03d}: {len(comp.images)} images", fontsize=10)
    _histogram(fig.add_subplot(rows, cols, panels), report)
    return fig


def _top_view(ax, comp) -> None:
    centres = np.array([im.center for im in comp.images])
    forward = np.array([im.cam2world[:3, 2] for im in comp.images])
    sparse = np.asarray(comp.sparse.xyz, float).reshape(-1, 3)
    if len(sparse):
        step = max(1, len(sparse) // 5000)
        ax.scatter(sparse[::step, 0], sparse[::step, 2], s=1, color="0.75", zorder=1, label="sparse points")
    span = np.ptp(np.vstack([centres, sparse]) if len(sparse) else centres, axis=0)[[0, 2]].max()
    length = 0.08 * span if span > 0 else 1.0
    direction = forward[:, [0, 2]]
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    direction = np.divide(direction, norm, out=np.zeros_like(direction), where=norm > 1e-9) * length
    ax.quiver(centres[:, 0], centres[:, 2], direction[:, 0], direction[:, 1], angles="xy", scale_units="xy",
              scale=1, color="tab:blue", width=0.006, zorder=3)
    ax.scatter(centres[:, 0], centres[:, 2], s=16, color="tab:blue", zorder=4, label="cameras")
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)


def _histogram(ax, report: dict) -> None:
    hist = report["score_histogram"]
    edges = np.array(hist["bin_edges"])
    width = np.diff(edges)
    ax.bar(edges[:-1], hist["kept"], width=width, align="edge", color="tab:green", label="kept")
    ax.bar(edges[:-1], hist["dropped"], width=width, align="edge", bottom=hist["kept"], color="tab:red",
           label="dropped")
    if report["tau"] is not None:
        ax.axvline(report["tau"], color="k", ls="--", label=f"tau = {report['tau']:.2f}")
    ax.set_xlim(0, 1)
    ax.set_xlabel("doppelganger score (keep iff >= tau)")
    ax.set_ylabel("pairs")
    ax.set_title("pair scores", fontsize=10)
    ax.legend(fontsize=8)


def empty_output_warnings(recon: Reconstruction, dense_counts: list[int | None] | None = None) -> list[str]:
    """One line per empty output (a ``points.ply`` without points, a component without sparse points)."""
    warnings = []
    for k, comp in enumerate(recon.components):
        dense = None if dense_counts is None or k >= len(dense_counts) else dense_counts[k]
        if dense == 0:
            warnings.append(f"component {k:03d}: points.ply is empty (the confidence threshold and the dense "
                            "clean-up removed every point; try --no-clean-depth or a lower --conf-threshold)")
        if len(comp.sparse.xyz) == 0:
            warnings.append(f"component {k:03d}: no sparse points (sparse.ply and the COLMAP model have none)")
    return warnings


def write_report(out: Path, recon: Reconstruction, record: SceneGraphRecord | None,
                 dense_counts: list[int | None] | None = None, timings: dict[str, float] | None = None,
                 extra: dict | None = None) -> dict:
    """Write ``out/report.json`` and ``out/report.png`` atomically; returns the report.

    ``extra``: more keys for the report. Empty outputs (:func:`empty_output_warnings`) are logged as warnings
    and listed under ``warnings``.
    """
    layout = OutputLayout(out)
    report = build_report(recon, record, dense_counts, timings)
    report.update(extra or {})
    report["warnings"] = list(report.get("warnings", [])) + empty_output_warnings(recon, dense_counts)
    for line in report["warnings"]:
        log.warning("%s", line)
    write_json(layout.report_json, report)
    figure = report_figure(recon, report)
    atomic_write_bytes(layout.report_png, lambda f: figure.savefig(f, format="png", dpi=100))
    return report
