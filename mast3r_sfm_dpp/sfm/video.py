"""Video input: a video file (or a folder of a video's frames) -> the chosen frames in ``OUT/frames/``.

Frames are sampled (``fps`` per second of video, or every ``every``-th frame), then two checks skip frames
that would only cost time or hurt the reconstruction, each with its reason:

* **blurred**: sharpness (variance of the Laplacian of the grey image, at most 640 px wide) below
  ``blur_ratio`` x the median sharpness of the sampled frames;
* **near-duplicate**: mean absolute difference (grey levels 0-255, at 64 px wide) to the last kept frame
  below ``duplicate_diff`` (the camera did not move).

The kept frames are written as JPEG (quality 95) named after their index and time stamp
(``frame_000123_t0004.100s.jpg``); a frame already there with the same bytes is reused, and frames of an
earlier selection that are no longer chosen are removed, so the folder holds exactly this selection.
Frames of a folder (``frames=True``) are copied unchanged under their own names. Decoding uses PyAV
(``pip install 'mast3r_sfm_dpp[video]'``).
"""
from __future__ import annotations

import io
import logging
import os
import re
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.progress import progress_bar
from mast3r_sfm_dpp.sfm.images import scan_folder

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".wmv")
"""File extensions read as videos (compared case-insensitively)."""
SHARPNESS_WIDTH = 640
"""Frames are measured for blur at most this wide."""
THUMB_WIDTH = 64
"""Width of the grey thumbnails compared for near-duplicates."""
JPEG_QUALITY = 95
_FRAME_NAME = re.compile(r"^frame_\d{6,}_t\d+\.\d{3}s\.jpg$")


@dataclass(frozen=True)
class VideoConfig:
    """How frames are taken from a video (``run video.mp4``)."""

    fps: float = 2.0
    """Frames taken per second of video, before the blur and duplicate checks (not with --every)."""
    every: int | None = None
    """Take every N-th frame instead of --fps (1 = every frame; also for a folder of frames)."""
    blur_ratio: float = 0.3
    """Skip a frame as blurred when its sharpness (variance of the Laplacian) is below this fraction of the
    median of the sampled frames; 0 keeps every frame."""
    duplicate_diff: float = 1.5
    """Skip a frame as a near-duplicate when its mean absolute difference to the last kept frame (grey levels
    0-255, at 64 px wide) is below this; 0 keeps every frame."""
    frames: bool = False
    """The input folder holds the frames of a video, in name order: select them like a video's (--every,
    blurred and near-duplicate frames skipped) and pair them sequentially."""

    def __post_init__(self) -> None:
        if isinstance(self.fps, bool) or not (np.isfinite(self.fps) and self.fps > 0):
            raise UserError(f"fps (frames per second of video) must be a positive number, got {self.fps!r}")
        if self.every is not None and (isinstance(self.every, bool) or not isinstance(self.every, int)
                                       or self.every < 1):
            raise UserError(f"every (take every N-th frame) must be an integer >= 1, got {self.every!r}")
        if not (np.isfinite(self.blur_ratio) and 0 <= self.blur_ratio < 1):
            raise UserError(f"blur_ratio must be in [0, 1), got {self.blur_ratio!r}")
        if not (np.isfinite(self.duplicate_diff) and 0 <= self.duplicate_diff <= 255):
            raise UserError(f"duplicate_diff (grey levels) must be in [0, 255], got {self.duplicate_diff!r}")


@dataclass
class FrameRecord:
    """One sampled frame and what became of it."""

    index: int
    """Frame number in the video (0-based), or position in the folder of frames."""
    time: float | None
    """Time stamp in seconds (None for a folder of frames)."""
    name: str
    """File name in ``OUT/frames/`` (or in the folder of frames)."""
    sharpness: float
    """Variance of the Laplacian of the grey frame."""
    used: bool = True
    reason: str = ""
    """Why the frame was skipped ('' when used)."""


@dataclass
class FrameSelection:
    """The outcome of :func:`extract_frames` (``report.json``'s ``video`` section)."""

    source: str
    folder: str
    """Where the chosen frames are (``OUT/frames``)."""
    config: dict
    decoded: int
    """Frames of the video up to the last one sampled, or images in the folder of frames."""
    frames: list[FrameRecord] = field(default_factory=list)
    """Every sampled frame, used or skipped."""

    @property
    def used(self) -> list[FrameRecord]:
        return [f for f in self.frames if f.used]

    def to_dict(self) -> dict:
        skipped = [f for f in self.frames if not f.used]
        return {"source": self.source, "folder": self.folder, "config": self.config, "decoded": self.decoded,
                "sampled": len(self.frames), "used": len(self.frames) - len(skipped), "skipped": len(skipped),
                "frames": [asdict(f) for f in self.frames]}


def is_video(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a file with one of :data:`VIDEO_EXTENSIONS`."""
    path = Path(path)
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


def _av():
    try:
        import av
    except ImportError:
        raise UserError("video input needs PyAV: pip install 'mast3r_sfm_dpp[video]'") from None
    return av


def check_video(path: str | os.PathLike) -> None:
    """:class:`UserError` naming the file unless it opens as a video with a video stream (nothing decoded)."""
    av = _av()
    try:
        with av.open(os.fspath(path)) as container:
            if not container.streams.video:
                raise UserError(f"{path}: no video stream in this file")
    except (av.FFmpegError, OSError) as exc:
        raise UserError(f"{path}: cannot read video ({exc})") from None


def sampled_frames(path: str | os.PathLike, config: VideoConfig) -> Iterator[tuple[int, float, Image.Image]]:
    """``(index, time in s, RGB image)`` of the frames taken by ``config`` (every N-th, or ``fps`` per second)."""
    av = _av()
    try:
        with av.open(os.fspath(path)) as container:
            stream = container.streams.video[0]
            next_time = 0.0
            for index, frame in enumerate(container.decode(stream)):
                t = float(frame.time) if frame.time is not None else index / float(stream.average_rate or 1)
                if config.every is not None:
                    if index % config.every:
                        continue
                elif t + 1e-6 < next_time:
                    continue
                else:  # the next slot of 1/fps seconds after this frame
                    next_time = (np.floor(t * config.fps + 1e-6) + 1) / config.fps
                yield index, t, frame.to_image().convert("RGB")
    except av.FFmpegError as exc:
        raise UserError(f"{path}: cannot decode video ({exc})") from None


def _grey(image: Image.Image, width: int) -> np.ndarray:
    if image.width > width:
        image = image.resize((width, max(1, round(image.height * width / image.width))), Image.Resampling.BILINEAR)
    return np.asarray(image.convert("L"), np.float64)


def sharpness(image: Image.Image) -> float:
    """Variance of the 4-neighbour Laplacian of the grey image (at most :data:`SHARPNESS_WIDTH` wide)."""
    g = _grey(image, SHARPNESS_WIDTH)
    if min(g.shape) < 3:
        return 0.0
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4 * g[1:-1, 1:-1]
    return float(lap.var())


def thumbnail(image: Image.Image) -> np.ndarray:
    """Grey thumbnail :data:`THUMB_WIDTH` wide (what near-duplicates are compared on)."""
    return np.asarray(image.convert("L").resize(
        (THUMB_WIDTH, max(1, round(image.height * THUMB_WIDTH / image.width))), Image.Resampling.BOX), np.float64)


def select_frames(records: list[FrameRecord], thumbs: list[np.ndarray], config: VideoConfig) -> None:
    """Mark blurred and near-duplicate frames of ``records`` as skipped, with the reason (in place)."""
    if not records:
        return
    median = float(np.median([r.sharpness for r in records]))
    last: tuple[FrameRecord, np.ndarray] | None = None
    for record, thumb in zip(records, thumbs):
        if record.sharpness < config.blur_ratio * median:
            record.used, record.reason = False, (f"blurred: sharpness {record.sharpness:.1f} < {config.blur_ratio:g} "
                                                 f"x median {median:.1f}")
            continue
        if last is not None and thumb.shape == last[1].shape:
            diff = float(np.abs(thumb - last[1]).mean())
            if diff < config.duplicate_diff:
                record.used, record.reason = False, (f"near-duplicate of {last[0].name}: mean abs difference "
                                                     f"{diff:.2f} < {config.duplicate_diff:g}")
                continue
        last = (record, thumb)


def frame_name(index: int, time: float) -> str:
    """``frame_000123_t0004.100s.jpg``."""
    return f"frame_{index:06d}_t{time:08.3f}s.jpg"


def _jpeg(image: Image.Image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def _write_if_changed(path: Path, data: bytes) -> bool:
    """Write ``data`` atomically unless ``path`` already holds it; whether it was written."""
    if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
        return False
    atomic_write_bytes(path, lambda f: f.write(data))
    return True


def _video_frames(path: Path, config: VideoConfig) -> Iterator[tuple[int, float, str, Image.Image]]:
    """``(index, time, file name, image)`` of the sampled frames of a video."""
    for index, t, rgb in sampled_frames(path, config):
        yield index, round(t, 3), frame_name(index, t), rgb


def _folder_frames(folder: Path, config: VideoConfig) -> Iterator[tuple[int, None, str, Image.Image]]:
    """``(position, None, file name, image)`` of every ``every``-th image of a folder of frames, in name order."""
    for k, f in enumerate(scan_folder(folder).images):
        if k % (config.every or 1) == 0:
            try:
                with Image.open(f.path) as im:
                    rgb = im.convert("RGB")
            except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
                raise UserError(f"{f.path}: cannot read frame ({exc})") from None
            yield k, None, f.name, rgb


def extract_frames(source: str | os.PathLike, folder: str | os.PathLike, config: VideoConfig,
                   progress: bool = True) -> FrameSelection:
    """Sample, check and write the frames of ``source`` (a video, or a folder of frames with
    ``config.frames``) into ``folder`` (see the module docstring).

    Raises:
        UserError: unreadable video, PyAV missing, or fewer than two frames left.
    """
    source, folder = Path(source), Path(folder)
    from_folder = source.is_dir()
    if not from_folder:
        check_video(source)
    records, thumbs = [], []
    decoded = 0
    with progress_bar(enabled=progress, desc="frames", unit="frame") as bar:
        for index, t, name, rgb in (_folder_frames(source, config) if from_folder
                                    else _video_frames(source, config)):
            records.append(FrameRecord(index, t, name, sharpness(rgb)))
            thumbs.append(thumbnail(rgb))
            decoded = max(decoded, index + 1)
            bar.update()
    if from_folder:
        decoded = len(scan_folder(source).images)
    select_frames(records, thumbs, config)
    for r in records:
        if not r.used:
            log.info("frame %s skipped: %s", r.name, r.reason)
    chosen = {r.name: r for r in records if r.used}
    if len(chosen) < 2:
        raise UserError(f"{source}: {len(chosen)} frame(s) left of {len(records)} sampled ({decoded} in all); at "
                        "least 2 needed (lower --blur-ratio or --duplicate-diff, raise --fps or lower --every)")
    folder.mkdir(parents=True, exist_ok=True)
    written = 0
    if from_folder:
        for name in chosen:
            written += _write_if_changed(folder / name, (source / name).read_bytes())
    else:
        wanted = {r.index for r in chosen.values()}
        for index, t, rgb in sampled_frames(source, config):
            if index in wanted:
                written += _write_if_changed(folder / frame_name(index, t), _jpeg(rgb))
    for path in folder.iterdir():  # frames of an earlier selection
        if path.is_file() and path.name not in chosen and (from_folder or _FRAME_NAME.match(path.name)):
            path.unlink()
    log.info("video %s: %d frame(s) decoded, %d sampled, %d used (%d written, %d reused), %d skipped; frames in %s",
             source.name, decoded, len(records), len(chosen), written, len(chosen) - written,
             len(records) - len(chosen), folder)
    return FrameSelection(str(source.resolve()), str(folder.resolve()), asdict(config), decoded, records)
