"""Fixtures of the package tests: a synthetic video."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter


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
