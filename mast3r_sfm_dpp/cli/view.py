"""``view SOURCE [--open]``: write the self-contained ``viewer.html`` of an output folder or a COLMAP model."""
from __future__ import annotations

import argparse
import webbrowser
from pathlib import Path

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.integrations.viewer.browser import render_in_browser
from mast3r_sfm_dpp.integrations.viewer.demo import DEFAULT_MAX_POINTS, write_demo
from mast3r_sfm_dpp.sfm.export.viewer import write_viewer

HELP = "write viewer.html (offline 3D viewer of components, cameras and the scene graph) and optionally open it"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, metavar="SOURCE",
                        help="a `run` output folder, a COLMAP sparse model folder (e.g. sparse/0) or a folder of "
                             "numbered models; with --demo, the output folder to create")
    parser.add_argument("--output", type=Path, default=None, metavar="HTML",
                        help="where to write the page (default: SOURCE/viewer.html)")
    parser.add_argument("--open", action="store_true", help="open the page in the default browser")
    parser.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS, metavar="N",
                        help="points drawn in total, uniformly subsampled (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, metavar="N",
                        help="seed of the subsampling (default: %(default)s)")
    parser.add_argument("--overlap", action="store_true",
                        help="draw components in their own frames (overlapping) instead of side by side")
    parser.add_argument("--demo", action="store_true",
                        help="first export a synthetic doppelganger scene (two components, dropped edges) into SOURCE")
    parser.add_argument("--demo-align", action="store_true",
                        help="with --demo: align the synthetic pairs (minutes on a CPU) instead of using the truth")
    parser.add_argument("--screenshot", type=Path, default=None, metavar="PNG",
                        help="also render the page in headless Chromium (needs playwright) and save a screenshot")
    parser.add_argument("--browser", default=None, metavar="PATH",
                        help="Chromium executable for --screenshot (default: chromium on PATH)")


def run(args: argparse.Namespace) -> int:
    if args.max_points < 1:
        raise UserError(f"--max-points must be at least 1, got {args.max_points}")
    if args.demo:
        if args.output is not None:
            raise UserError("--output cannot be combined with --demo (the page goes to SOURCE/viewer.html)")
        html = write_demo(args.source, align=args.demo_align, max_points=args.max_points)
    else:
        html = write_viewer(args.source, args.output, max_points=args.max_points, seed=args.seed,
                            side_by_side=not args.overlap)
    print(f"viewer: {html} ({html.stat().st_size / 1e6:.1f} MB)")
    if args.screenshot is not None:
        result = render_in_browser(html, args.screenshot, browser=args.browser)
        if result.errors or result.ready_ms is None:
            raise UserError(f"{html}: the page did not render cleanly: {'; '.join(result.errors) or 'never drawn'}")
        print(f"screenshot: {args.screenshot} (drawn {result.ready_ms / 1000:.1f} s after opening)")
    if args.open:
        webbrowser.open(html.resolve().as_uri())
    return 0
