"""``run`` driven from the CLI on photo files whose pair artefacts are synthetic (exact geometry, no network work).

:func:`prepared_run` writes one PNG per camera of a synthetic scene (twice the network size, so that the run
maps network pixels to original ones), and stores the scene's artefacts under the keys that ``run`` computes for
these files with the tiny reference weights at ``--size 96``: the pairwise stage then loads every pair instead of
computing it, and the rest of the pipeline (filter, alignment, export) runs for real.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.network import weights_id
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, pair_key
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig

NETWORK_SIZE = 96
"""``--size`` of the runs: the synthetic scenes' 96x64 images are the network images of 192x128 photos."""


@dataclass
class PreparedRun:
    photos: Path
    out: Path
    pairs_file: Path
    args: list[str]
    """The ``run`` command line (without ``-q`` / extra options)."""


def write_photos(scene, folder: Path, names=None) -> dict[str, str]:
    """A 2x upscaled PNG of each synthetic image (distinct content); returns name -> sha256."""
    folder.mkdir(parents=True, exist_ok=True)
    hashes = {}
    for name in scene.names if names is None else names:
        rng = np.random.default_rng(1000 + scene.names.index(name))
        h, w = scene.artefacts[0].shape_i
        pixels = rng.integers(0, 255, (2 * h, 2 * w, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / name)
        hashes[name] = file_sha256(folder / name)
    return hashes


@pytest.fixture
def prepared_run(tiny_checkpoint):
    """``make(scene, root, names=None)``: photos of ``names`` (default all) and their artefacts under ``root``."""
    producer = PairwiseConfig().producer_id(weights_id(tiny_checkpoint), PreprocessConfig(size=NETWORK_SIZE))

    def make(scene, root: Path, names=None, out: Path | None = None) -> PreparedRun:
        names = list(scene.names if names is None else names)
        photos, out = root / "photos", out or root / "out"
        hashes = write_photos(scene, photos, names)
        store = ArtefactStore(OutputLayout(out).artefacts)
        lines = []
        for art in scene.artefacts:
            if art.image_i in hashes and art.image_j in hashes:
                hi, hj = hashes[art.image_i], hashes[art.image_j]
                store.save(pair_key(hi, hj, producer), replace(art, hash_i=hi, hash_j=hj))
                lines.append(f"{art.image_i} {art.image_j}\n")
        pairs_file = root / "pairs.txt"
        pairs_file.write_text("".join(lines))
        args = ["run", str(photos), "--out", str(out), "--weights", str(tiny_checkpoint), "--size",
                str(NETWORK_SIZE), "--pairs", str(pairs_file), "--level", "coarse", "--niter1", "150", "--no-viewer",
                "--no-depth-maps"]
        return PreparedRun(photos, out, pairs_file, args)

    return make
