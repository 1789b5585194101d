"""Discovery and validation of the input images of a run.

:func:`discover_images` lists the image files of a folder (sorted names relative to it),
:func:`validate_images` decodes each one fully and hashes its bytes (the hash, not the path, keys every
cache downstream).
"""
from __future__ import annotations

import errno
import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from PIL import Image

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.core.progress import progress_bar

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
"""Accepted file extensions (compared case-insensitively)."""

ON_ERROR = ("skip", "fail")
"""What :func:`validate_images` does with an unreadable image."""


@dataclass(frozen=True)
class ImageFile:
    """One input image."""

    root: Path
    """The input folder."""
    name: str
    """Path relative to ``root``, with ``/`` separators (the image's name everywhere downstream)."""
    size: tuple[int, int] | None = None
    """Stored ``(W, H)`` (before any EXIF rotation); set by :func:`validate_images`."""
    sha256: str | None = None
    """Hex SHA-256 of the file's bytes; set by :func:`validate_images`."""

    @property
    def path(self) -> Path:
        return self.root / self.name


@dataclass
class FolderScan:
    """What a folder holds: image files and the other files that were skipped."""

    images: list[ImageFile]
    """Image files, sorted by name."""
    skipped: list[str] = field(default_factory=list)
    """Names of non-hidden files without an image extension, sorted."""


def is_image_name(name: str) -> bool:
    """Whether a file name has one of :data:`IMAGE_EXTENSIONS` (case-insensitive)."""
    return name.lower().endswith(IMAGE_EXTENSIONS)


def _raise(exc: OSError) -> None:
    """``os.walk`` error hook: surface unreadable sub-folders instead of skipping them silently."""
    raise exc


def scan_folder(folder: str | os.PathLike, recursive: bool = False) -> FolderScan:
    """Sort the files of ``folder`` into images and skipped files; hidden files and folders are ignored.

    Raises:
        UserError: the folder is missing, not a folder or unreadable.
    """
    root = Path(folder)
    if not root.exists():
        raise UserError(f"{root}: image folder does not exist")
    if not root.is_dir():
        raise UserError(f"{root}: not a folder")
    names: list[str] = []
    try:
        if recursive:
            for dirpath, dirnames, filenames in os.walk(root, onerror=_raise):
                dirnames[:] = [d for d in dirnames if not d.startswith(".")]
                rel = Path(dirpath).relative_to(root)
                names += [(rel / f).as_posix() for f in filenames if not f.startswith(".")]
        else:  # broken links too (is_file() is False for them): they are reported as bad images, not lost
            names = [p.name for p in root.iterdir() if not p.name.startswith(".")
                     and (p.is_file() or (p.is_symlink() and not p.is_dir()))]
    except OSError as exc:
        raise UserError(f"{root}: cannot read image folder ({exc.strerror or exc})") from None
    names.sort()
    images = [ImageFile(root, n) for n in names if is_image_name(n)]
    return FolderScan(images, [n for n in names if not is_image_name(n)])


def discover_images(folder: str | os.PathLike, recursive: bool = False) -> list[ImageFile]:
    """Image files of ``folder``, sorted by relative name; other files are skipped with a log line.

    Raises:
        UserError: the folder is missing/unreadable or holds no image file.
    """
    scan = scan_folder(folder, recursive)
    if scan.skipped:
        log.info("%s: skipped %d non-image file(s): %s", folder, len(scan.skipped), ", ".join(scan.skipped))
    if not scan.images:
        raise UserError(f"{folder}: no image files (extensions {', '.join(IMAGE_EXTENSIONS)})"
                        + (f"; skipped {len(scan.skipped)} other file(s)" if scan.skipped else ""))
    return scan.images


def name_problem(name: str) -> str | None:
    """Why an image name cannot go through the line-based outputs (pairs file, COLMAP text), or ``None``.

    Spaces inside a name are fine (``IMG 0001.jpg``, ``Photo (1).jpg``: pairs files then separate the two
    names with a tab, COLMAP's ``images.txt`` puts the name last on its line); tabs, line breaks and other
    control characters are not, nor is white space at the start or end of a name (lines are stripped).
    """
    if not name.isprintable():
        return "contains a tab, a line break or another control character"
    if name != name.strip():
        return "starts or ends with white space"
    return None


def check_name(name: str) -> None:
    """Raise :class:`UserError` if an image name cannot go into the outputs (:func:`name_problem`)."""
    problem = name_problem(name)
    if problem is not None:
        raise UserError(f"{name!r}: image name {problem} and cannot be written to a pairs file or COLMAP text "
                        "export; rename the file")


def check_image(path: str | os.PathLike, preprocess: PreprocessConfig | None = None) -> tuple[int, int]:
    """Verify and fully decode one image; return its stored ``(W, H)``.

    The size in the header is checked first (at most :data:`~backbone.preprocess.MAX_PIXELS`; with
    ``preprocess``, one it can prepare), so an oversized or degenerate image is refused without decoding.

    Raises:
        UserError: naming the file and the problem (a dangling link or a link loop, unknown format, truncated
            or corrupt data, size).
    """
    link = _link_problem(Path(path))
    if link is not None:
        raise UserError(f"{path}: {link}")
    try:
        with Image.open(path) as im:
            size = im.size
    except Exception as exc:  # noqa: BLE001 - Pillow raises many types for unknown or corrupt data
        raise UserError(f"{path}: unreadable image ({type(exc).__name__}: {exc})") from None
    (preprocess or PreprocessConfig()).check_size(*size, source=str(path))
    try:
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:  # verify() leaves the image unusable: reopen for the full decode
            im.load()
            return im.size
    except Exception as exc:  # Pillow's decoders raise many types for corrupt data; any of them means unusable
        raise UserError(f"{path}: unreadable image ({type(exc).__name__}: {exc})") from None


def _link_problem(path: Path) -> str | None:
    """Why the symbolic link ``path`` leads to no file (a loop, a missing target), or ``None``."""
    if not path.is_symlink():
        return None
    try:
        path.resolve(strict=True)
    except (RuntimeError, OSError) as exc:  # RuntimeError: a loop before Python 3.13
        if isinstance(exc, RuntimeError) or getattr(exc, "errno", None) == errno.ELOOP:
            return "symbolic link loop (the link leads back to itself)"
        return f"dangling symbolic link (its target {os.readlink(path)!r} does not exist)"
    return None


def validate_images(files: list[ImageFile], on_error: str = "skip", min_images: int = 2,
                    preprocess: PreprocessConfig | None = None, progress: bool = True
                    ) -> tuple[list[ImageFile], dict[str, str]]:
    """Check every name (:func:`check_name`), decode and hash every image.

    Args:
        files: from :func:`discover_images`.
        preprocess: the preprocessing the images are for (images it cannot prepare are bad images).
        on_error: ``'skip'`` drops unreadable images (logged and returned), ``'fail'`` raises on the first.
        min_images: fewest valid images a run needs (default 2: one pair).
        progress: a progress bar (from 50 images on).

    Returns:
        The valid files with ``size`` and ``sha256`` filled in (input order), and bad name -> problem.

    Raises:
        UserError: an unreadable image with ``on_error='fail'``, or fewer than ``min_images`` valid images.
    """
    if on_error not in ON_ERROR:
        raise UserError(f"on_error must be one of {', '.join(ON_ERROR)}, got {on_error!r}")
    good: list[ImageFile] = []
    bad: dict[str, str] = {}
    for f in progress_bar(files, enabled=progress and len(files) >= 50, desc="checking images", unit="img"):
        try:
            check_name(f.name)
            size = check_image(f.path, preprocess)
        except UserError as exc:
            if on_error == "fail":
                raise
            log.warning("skipping %s", exc)
            bad[f.name] = str(exc)
            continue
        good.append(replace(f, size=size, sha256=file_sha256(f.path)))
    if len(good) < min_images:
        folder = files[0].root if files else "<no folder>"
        raise UserError(f"{folder}: {len(good)} valid image(s) of {len(files)} ({len(bad)} unreadable); "
                        f"at least {min_images} needed")
    return good, bad
