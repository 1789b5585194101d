"""Opening a viewer page in headless Chromium (playwright): page errors, outside requests, time to draw, screenshot,
and the tau slider moved and read back."""
from __future__ import annotations

import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.export.viewer import READY_FLAG

if TYPE_CHECKING:
    pass


KEPT_COLOUR, DROPPED_COLOUR = "#2ca02c", "#d62728"

BROWSER_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--enable-unsafe-swiftshader", "--use-gl=swiftshader")
"""Chromium flags of :func:`render_in_browser` (offline, software WebGL)."""


# ---------------------------------------------------------------------------------------------- browser
@dataclass
class BrowserResult:
    """What a headless browser saw when opening a viewer."""

    errors: list[str]
    """Uncaught page errors and console errors."""
    requests: list[str]
    """URLs requested other than the file itself (``file:``/``data:``/``blob:`` URLs excluded)."""
    ready_ms: float | None
    """Milliseconds from navigation start until the plot was drawn (``None``: never)."""
    canvas_box: dict | None
    """Bounding box (x, y, width, height in CSS px) of the 3D canvas, ``None`` if absent."""


def find_browser() -> str | None:
    """Path of a Chromium executable (``chromium``, ``chromium-browser``, ``google-chrome``), or ``None``."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    return None


@contextmanager
def _open_page(html_path: Path, browser: str | None, size: tuple[int, int], timeout_s: float):
    """Headless Chromium on ``html_path`` (offline, fresh profile, outside requests aborted and recorded),
    waited until the plot is drawn: yields ``(page, errors, requests, ready_ms)``."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise UserError("rendering the viewer needs playwright: pip install playwright") from None
    browser = browser or find_browser()
    if browser is None:
        raise UserError("rendering the viewer needs Chromium (e.g. apt-get install chromium)")
    errors: list[str] = []
    requests: list[str] = []

    def route(r):
        url = r.request.url
        if url.startswith(("file:", "data:", "blob:")):
            r.continue_()
        else:
            requests.append(url)
            r.abort()

    with tempfile.TemporaryDirectory(prefix="viewer-profile-") as profile, sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=browser, headless=True, args=list(BROWSER_ARGS),
            viewport={"width": size[0], "height": size[1]}, offline=True)
        try:
            page = context.new_page()
            page.on("pageerror", lambda exc: errors.append(f"pageerror: {exc}"))
            page.on("console", lambda msg: errors.append(f"console: {msg.text}") if msg.type == "error" else None)
            page.route("**/*", route)
            page.goto(Path(html_path).resolve().as_uri(), wait_until="load", timeout=timeout_s * 1000)
            deadline = time.monotonic() + timeout_s
            ready = None
            while time.monotonic() < deadline and ready is None and not errors:
                ready = page.evaluate(f"window.{READY_FLAG} ?? null")
                if ready is None:
                    page.wait_for_timeout(100)
            yield page, errors, requests, ready
        finally:
            context.close()


def render_in_browser(html_path: Path, screenshot: Path | None = None, browser: str | None = None,
                      size: tuple[int, int] = (1400, 820), timeout_s: float = 120.0) -> BrowserResult:
    """Open ``html_path`` in headless Chromium (playwright, offline, fresh profile); optionally screenshot it.

    Every non-file request is recorded and aborted, so the page must render with no network.
    Needs ``pip install playwright`` and a Chromium executable (``browser`` or :func:`find_browser`).
    """
    with _open_page(html_path, browser, size, timeout_s) as (page, errors, requests, ready):
        page.wait_for_timeout(500)  # let WebGL finish its first frames
        canvas = page.locator("#viewer .gl-container canvas").first
        box = canvas.bounding_box() if canvas.count() else None
        if screenshot is not None:
            Path(screenshot).parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(screenshot))
    return BrowserResult(errors, requests, ready, box)


_TRACES = """() => document.getElementById('viewer')._fullData.map((t) => ({
  name: t.name || '', type: t.type, n: t.x ? t.x.length : 0,
  marker_color: (t.marker && t.marker.color && typeof t.marker.color !== 'string') ? Array.from(t.marker.color) : null,
  line_color: (t.line && t.line.color && typeof t.line.color !== 'string') ? Array.from(t.line.color) : null,
  text: Array.isArray(t.text) && t.type === 'scatter3d' && t.mode === 'markers' ? t.text.slice(0, 200) : null}))"""
"""Summary of every trace as plotly.js resolved it (``_fullData``: binary-encoded arrays decoded)."""


def slider_states(html_path: Path, taus: list[float], browser: str | None = None, size: tuple[int, int] = (1400, 820),
                  timeout_s: float = 120.0, screenshot: Path | None = None) -> tuple[BrowserResult, list[dict]]:
    """Move the page's tau slider to each of ``taus`` in turn (as a user would: the input's value, then its
    ``input`` event) and read back, once redrawn, ``window.viewerState`` (see
    :mod:`mast3r_sfm_dpp.sfm.export.viewer_tau`) plus a summary of every plotly trace (``traces``: name,
    type, point count, per-point marker / line colours, hover texts). The first state is the page as
    opened (before any move); ``screenshot`` is taken after the last move."""
    states = []
    with _open_page(html_path, browser, size, timeout_s) as (page, errors, requests, ready):
        if ready is not None:
            states.append({**page.evaluate("window.viewerState"), "traces": page.evaluate(_TRACES)})
            slider = page.locator("#tau-slider")
            for tau in taus:
                slider.fill(f"{tau:.2f}")
                page.wait_for_function("window.viewerState && window.viewerState.rendered",
                                       timeout=timeout_s * 1000)
                states.append({**page.evaluate("window.viewerState"), "traces": page.evaluate(_TRACES)})
            if screenshot is not None:
                Path(screenshot).parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(screenshot))
        box = None
    return BrowserResult(errors, requests, ready, box), states
