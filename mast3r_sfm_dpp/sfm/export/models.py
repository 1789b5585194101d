"""Finding the COLMAP models of a folder (a model, a run output folder, numbered models)."""
from __future__ import annotations

from pathlib import Path

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.export.colmap_model import (
    detect_format,
)
from mast3r_sfm_dpp.sfm.layout import OutputLayout

WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""


# ---------------------------------------------------------------------------------------------- models
def find_models(recon: str | Path) -> list[tuple[str, Path]]:
    """The COLMAP models of ``recon``, as ``(label, folder)`` pairs.

    ``recon`` is one model folder, a ``run`` output folder (``components/*/sparse``), a folder with a
    ``sparse/`` model or numbered models (``0/``, ``1/``, ... also under ``sparse/``).
    """
    recon = Path(recon)
    if not recon.is_dir():
        raise UserError(f"{recon}: reconstruction folder not found")
    if detect_format(recon):
        return [(recon.name, recon)]

    def subdirs(folder: Path) -> list[Path]:
        if not folder.is_dir():
            return []
        return sorted((p for p in folder.iterdir() if p.is_dir()),
                      key=lambda p: (0, int(p.name), "") if p.name.isdigit() else (1, 0, p.name))

    candidates = [
        [(c.root.name, c.sparse_model) for c in OutputLayout(recon).components()],
        [("sparse", recon / "sparse")],
        [(c.name, c) for c in subdirs(recon / "sparse")],
        [(c.name, c) for c in subdirs(recon)],
    ]
    for group in candidates:
        found = [(label, path) for label, path in group if detect_format(path)]
        if found:
            return found
    raise UserError(f"{recon}: no COLMAP model found (looked for cameras/images/points3D .bin or .txt here, "
                    "in components/*/sparse/, sparse/ and numbered sub-folders)")
