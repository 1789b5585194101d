"""Fixtures of the package tests.

:func:`prepared_run`: ``run`` driven from the CLI on photo files whose pair artefacts are synthetic (exact geometry,
no network work). It writes one PNG per camera of a synthetic scene (twice the network size, so that the run
maps network pixels to original ones), and stores the scene's artefacts under the keys that ``run`` computes for
these files with the tiny reference weights at ``--size 96``: the pairwise stage then loads every pair instead of
computing it, and the rest of the pipeline (filter, alignment, export) runs for real.
:func:`write_video`: a synthetic video.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.ndimage import gaussian_filter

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


@pytest.fixture(scope="session")
def write_video():
    """``write(path, n, blurred, duplicates, fps=10, size=(160, 120))``: a textured pattern moving 6 px per
    frame, the frames in ``blurred`` strongly blurred, each frame in ``duplicates`` a repeat of the one before
    (lossless H.264, so a repeat decodes identical). Skips without PyAV."""
    av = pytest.importorskip("av", reason="video input needs PyAV (pip install '.[video]')")

    def write(path: Path, n: int, blurred=(), duplicates=(), fps: int = 10, size=(160, 120)) -> Path:
        rng = np.random.default_rng(1)
        w, h = size
        texture = gaussian_filter(rng.random((h, w + 6 * n)), 1.5)
        texture = (255 * (texture - texture.min()) / np.ptp(texture)).astype(np.uint8)
        with av.open(str(path), "w") as container:
            stream = container.add_stream("libx264", rate=fps, options={"qp": "0"})
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv444p"
            shift = 0
            for k in range(n):
                if k not in duplicates:
                    shift = 6 * k
                grey = texture[:, shift:shift + w]
                if k in blurred:
                    grey = gaussian_filter(grey.astype(float), 4).astype(np.uint8)
                frame = av.VideoFrame.from_ndarray(np.repeat(grey[..., None], 3, -1), format="rgb24")
                for packet in stream.encode(frame):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        return path

    return write
