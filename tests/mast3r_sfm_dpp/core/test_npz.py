"""Every ``.npz`` the package reads back survives hostile files: truncated, an oversized ``.npy`` header, a
deflate bomb, a pickled member, a flipped byte. Each reader refuses (a clear error) or treats the file as
"recompute" (a logged warning), never crashes and never allocates much more than a genuine file needs
(peak traced allocation under :data:`BUDGET`, while the bomb inflates to 64 MB).

Genuine files are made by the package's own writers; the hostile ones rewrite one member of them.
"""
from __future__ import annotations

import io
import logging
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.npz import NpzError, archive_size_limit, read_npz
from mast3r_sfm_dpp.core.types import AlignedComponent, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.sfm.align.cache import AlignCache
from mast3r_sfm_dpp.sfm.dense.depth_maps import depth_map_bytes, read_depth_map
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact

BUDGET = 8 << 20
"""Peak bytes a reader may allocate on any of the hostile files."""
BOMB = 64 << 20
"""Inflated size of the deflate bomb (about 64 KB on disk)."""
H, W = 24, 32
KEY = "ab" + "0" * 38


def image(name: str = "a.png") -> RegisteredImage:
    rng = np.random.default_rng(0)
    K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    return RegisteredImage(name, np.eye(4), K, (W, H), depth=1 + rng.random((H, W), np.float32),
                           depth_conf=1 + rng.random((H, W), np.float32))


def members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return {info.filename: zf.read(info) for info in zf.infolist()}


def rezip(parts: dict[str, bytes], compression: int = zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=compression) as zf:
        for name, payload in parts.items():
            zf.writestr(name, payload)
    return buf.getvalue()


def npy(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=allow_pickle)
    return buf.getvalue()


@pytest.fixture(scope="module")
def bomb_member() -> bytes:
    """The ``.npy`` bytes of BOMB bytes of zeros (compresses about 1000x)."""
    return npy(np.zeros(BOMB // 8, np.float64))


def hostile(genuine: bytes, member: str, defect: str, bomb: bytes) -> bytes:
    """``genuine`` with ``defect`` applied to its member ``member`` (an ``.npy`` name)."""
    parts = members(genuine)
    if defect.startswith("truncated"):
        return genuine[:int(len(genuine) * float(defect.split("-")[1]))]
    if defect == "flipped":
        data = bytearray(genuine)
        data[len(data) // 3] ^= 0xFF
        return bytes(data)
    if defect == "huge-header":
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
        parts[member] = header.getvalue() + b"\x00" * 64
    elif defect == "bomb":
        parts[member] = bomb
        return rezip(parts, zipfile.ZIP_DEFLATED)
    elif defect == "pickled":
        parts[member] = npy(np.array([{"evil": 1}, None], dtype=object), allow_pickle=True)
    elif defect == "not-npy":
        parts[member] = b"\x93NUMPY\x09\x00" + b"x" * 100
    return rezip(parts)


DEFECTS = ["truncated-0.1", "truncated-0.5", "truncated-0.97", "flipped", "huge-header", "bomb", "pickled",
           "not-npy"]


def traced(call):
    """``(result or exception, peak traced bytes)`` of ``call()``."""
    tracemalloc.start()
    try:
        try:
            result = call()
        except Exception as exc:  # noqa: BLE001 - the caller checks which
            result = exc
        return result, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# --- the readers: (write a genuine file, the member to damage, read it back -> "refused" | "recompute" | object)

def align_cache_case(folder: Path):
    cache = AlignCache(folder)
    comp = AlignedComponent([image("a.png"), image("b.png")],
                            SparsePoints(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.uint8),
                                         [[(0, 1.0, 2.0)], [(1, 3.0, 4.0)]]), [("a.png", "b.png")])
    path = cache.save("k" * 40, comp)

    def read():
        return "recompute" if AlignCache(folder).load("k" * 40) is None else "read"
    return path, "depth.npy", read


def depth_map_case(folder: Path):
    path = folder / "a.png.npz"
    im = image()
    path.write_bytes(depth_map_bytes(im, im.depth_conf > 1.5, 1.5))

    def read():
        try:
            read_depth_map(path)
        except UserError as exc:
            assert str(path) in str(exc)
            return "refused"
        return "read"
    return path, "depth.npy", read


def artefact_case(folder: Path):
    store = ArtefactStore(folder)
    probs = np.array([0.9, 0.8, 0.7, 0.95], np.float32)
    store.save(KEY, PairArtefact("a.png", "b.png", "a" * 64, "b" * 64, (H, W), (H, W), probs, 0.9, "max", None, 8))

    def read():
        return "recompute" if store.load_valid(KEY, "a" * 64, "b" * 64, need_geometry=False) is None else "read"
    return store.path(KEY), "probs.npy", read


def plain_case(folder: Path):
    path = folder / "plain.npz"
    np.savez(path, depth=np.ones((H, W), np.float32), K=np.eye(3))

    def read():
        try:
            read_npz(path, archive_size_limit(path))
        except NpzError:
            return "refused"
        return "read"
    return path, "depth.npy", read


CASES = {"align-cache": (align_cache_case, "recompute"), "depth-map": (depth_map_case, "refused"),
         "artefact": (artefact_case, "recompute"), "read_npz": (plain_case, "refused")}


@pytest.mark.parametrize("reader", sorted(CASES))
def test_genuine_files_are_read(reader, tmp_path):
    make, _ = CASES[reader]
    _, _, read = make(tmp_path)
    assert read() == "read"


@pytest.mark.parametrize("defect", DEFECTS)
@pytest.mark.parametrize("reader", sorted(CASES))
def test_hostile_files_are_refused_within_a_memory_budget(reader, defect, bomb_member, tmp_path, caplog):
    make, outcome = CASES[reader]
    path, member, read = make(tmp_path)
    path.write_bytes(hostile(path.read_bytes(), member, defect, bomb_member))
    with caplog.at_level(logging.WARNING):
        result, peak = traced(read)
    assert result == outcome, f"{reader} on a {defect} file: {result!r}"
    assert peak < BUDGET, f"{reader} allocated {peak / 1e6:.1f} MB on a {defect} file"
    if outcome == "recompute":
        assert str(path.name) in caplog.text or path.stem in caplog.text


def test_memory_error_inside_the_reader_means_unusable(tmp_path, monkeypatch):
    """Whatever allocation fails inside (MemoryError), the file is unusable, not a crash."""
    path, _, read = align_cache_case(tmp_path)

    def no_memory(*args, **kwargs):
        raise MemoryError
    monkeypatch.setattr(np.lib.format, "read_array", no_memory)
    with pytest.raises(NpzError, match="MemoryError"):
        read_npz(path, archive_size_limit(path))
    assert read() == "recompute"
