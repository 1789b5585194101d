"""mast3r_sfm_dpp: doppelganger-robust 3D reconstruction (Doppelgangers++ in a MASt3R-SfM pipeline).

Where things are (imports point down only, see ``tests/test_layers.py``)::

    core/          errors, atomic files, content hashes, result types and conventions
    network.py     the network by weights name or path; distributed.py: torchrun ranks
    sfm/           the pipeline stages in order: images -> scene_graph -> pairwise -> filter -> align -> export,
                   and pipeline.py, which calls them
    classifier/    scoring pair lists, training and evaluating the heads, datasets, metrics
    geo/           geodesy, Sim(3), geotags, geotag evaluation, pair mining
    integrations/  COLMAP (pycolmap), viewer tooling
    cli/           one module per command

The short API below is imported on first use (``import mast3r_sfm_dpp`` stays cheap)::

    from mast3r_sfm_dpp import reconstruct, RunConfig, score_pairs
"""
from __future__ import annotations

import importlib

from mast3r_sfm_dpp.core import __version__

_API = {
    "RunConfig": "mast3r_sfm_dpp.sfm.pipeline",
    "RunResult": "mast3r_sfm_dpp.sfm.pipeline",
    "reconstruct": "mast3r_sfm_dpp.sfm.pipeline",
    "reconstruct_from_artefacts": "mast3r_sfm_dpp.sfm.pipeline",
    "align_output": "mast3r_sfm_dpp.sfm.pipeline",
    "score_pairs": "mast3r_sfm_dpp.classifier.scoring",
    "load_network": "mast3r_sfm_dpp.network",
    "PairArtefact": "mast3r_sfm_dpp.sfm.pairwise.artefact",
    "ArtefactStore": "mast3r_sfm_dpp.sfm.pairwise.artefact",
    "filter_graph": "mast3r_sfm_dpp.sfm.filter",
    "Reconstruction": "mast3r_sfm_dpp.core.types",
    "UserError": "mast3r_sfm_dpp.core.errors",
}
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'mast3r_sfm_dpp' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
