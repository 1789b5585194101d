"""Shared fixtures: where the reference set and the photo sets live.

The reference set defaults to ``../shared/reference`` beside the repository and can be replaced
with ``MAST3R_REFERENCE_DIR`` (same layout, driven by its ``manifest.json``). Photo sets default to
``../shared/data`` (``MAST3R_DATA_DIR``). Tests that need them skip with a reason when absent.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def reference_dir() -> Path:
    return Path(os.environ.get("MAST3R_REFERENCE_DIR", REPO.parent / "shared" / "reference"))


def data_dir() -> Path:
    return Path(os.environ.get("MAST3R_DATA_DIR", REPO.parent / "shared" / "data"))


FULLSIZE_ENV = "MAST3R_FULLSIZE_TESTS"


def pytest_collection_modifyitems(config, items):
    """Full-size (ViT-L) tests run only when ``MAST3R_FULLSIZE_TESTS=1`` (minutes and GBs on a CPU)."""
    if os.environ.get(FULLSIZE_ENV) == "1":
        return
    skip = pytest.mark.skip(reason=f"full-size ViT-L test: opt in with {FULLSIZE_ENV}=1")
    for item in items:
        if "fullsize" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session", autouse=True)
def _float32_everywhere():
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    yield


@pytest.fixture(scope="session")
def reference() -> Path:
    root = reference_dir()
    if not (root / "manifest.json").is_file():
        pytest.skip(f"reference set not found at {root} (set MAST3R_REFERENCE_DIR)")
    return root


@pytest.fixture(scope="session")
def manifest(reference) -> dict:
    return json.loads((reference / "manifest.json").read_text())


@pytest.fixture(scope="session")
def reference_entries(reference, manifest) -> dict[str, dict]:
    """The tiny model's state-dict listing (key -> row), independent of our code."""
    with open(reference / manifest["state_dict"], newline="") as f:
        rows = csv.DictReader((line for line in f if not line.startswith("#")), delimiter="\t")
        return {row["key"]: row for row in rows}


@pytest.fixture(scope="session")
def tiny_checkpoint(reference, manifest) -> Path:
    path = reference / manifest["checkpoint"]
    if not path.is_file():
        pytest.skip(f"reference checkpoint {path} missing")
    return path


@pytest.fixture(scope="session")
def photo_sets() -> Path:
    root = data_dir()
    if not root.is_dir():
        pytest.skip(f"photo sets not found at {root} (set MAST3R_DATA_DIR)")
    return root


@pytest.fixture(scope="session")
def photo_subset(photo_sets, tmp_path_factory):
    """``make(name, n, size=None, first=0)``: a new folder with ``n`` photos of set ``name`` in name order from
    the ``first``, resized to ``size`` = (W, H) when given (EXIF kept); skips when the set is absent."""
    def make(name: str, n: int, size: tuple[int, int] | None = None, first: int = 0) -> Path:
        from PIL import Image

        src = photo_sets / name / "images"
        if not src.is_dir():
            pytest.skip(f"{src} missing")
        folder = tmp_path_factory.mktemp(name)
        for path in sorted(src.iterdir())[first:first + n]:
            if size is None:
                shutil.copy(path, folder / path.name)
                continue
            with Image.open(path) as im:
                im.resize(size, Image.LANCZOS).save(folder / path.name, quality=92, exif=im.info.get("exif", b""))
        return folder

    return make


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for modules of many small ops (much faster than two on a loaded 2-core machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def digest_tree(root: Path) -> dict[str, str]:
    """Relative path -> SHA-256 of every file (``dir`` for folders, ``link -> target`` for links) under ``root``."""
    import hashlib

    out = {}
    for path in sorted(Path(root).rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_symlink():
            out[rel] = f"link -> {os.readlink(path)}"
        elif path.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="session")
def tree_digest():
    """:func:`digest_tree`: a folder's whole contents, to check that a command left it byte-identical."""
    return digest_tree
