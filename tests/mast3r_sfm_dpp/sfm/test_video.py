"""Video input: sampling by fps / every N, blurred and near-duplicate frames skipped with reasons, resuming."""
from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs, sequential_graph
from mast3r_sfm_dpp.sfm.video import VideoConfig, extract_frames, frame_name

FPS = 10
N_FRAMES = 24
BLURRED = (5, 13)
DUPLICATES = (9, 17)
"""Frame k in DUPLICATES repeats frame k - 1."""


@pytest.fixture(scope="module")
def video(tmp_path_factory, write_video) -> Path:
    return write_video(tmp_path_factory.mktemp("video") / "walk.mp4", n=N_FRAMES, blurred=BLURRED,
                       duplicates=DUPLICATES, fps=FPS)


def test_blurred_and_duplicated_frames_are_skipped_with_their_reason(video, tmp_path):
    sel = extract_frames(video, tmp_path / "frames", VideoConfig(every=1), progress=False)
    assert sel.decoded == N_FRAMES and [f.index for f in sel.frames] == list(range(N_FRAMES))
    skipped = {f.index: f.reason for f in sel.frames if not f.used}
    assert sorted(skipped) == sorted(BLURRED + DUPLICATES)
    for k in BLURRED:
        assert skipped[k].startswith("blurred")
    for k in DUPLICATES:
        assert skipped[k].startswith(f"near-duplicate of {frame_name(k - 1, (k - 1) / FPS)}")
    names = sorted(p.name for p in (tmp_path / "frames").iterdir())
    assert names == sorted(f.name for f in sel.used)
    assert "frame_000004_t0000.400s.jpg" in names
    with Image.open(tmp_path / "frames" / names[0]) as im:
        assert im.size == (160, 120)
    record = sel.to_dict()
    assert record["used"] == N_FRAMES - 4 and record["skipped"] == 4 and len(record["frames"]) == N_FRAMES


def test_fps_sampling_resumes_and_replaces_an_earlier_selection(video, tmp_path):
    folder = tmp_path / "frames"
    keep_all = dict(blur_ratio=0.0, duplicate_diff=0.0)
    sel = extract_frames(video, folder, VideoConfig(fps=2, **keep_all), progress=False)
    assert [f.index for f in sel.frames] == [0, 5, 10, 15, 20] and all(f.used for f in sel.frames)
    assert [f.time for f in sel.frames] == [0.0, 0.5, 1.0, 1.5, 2.0]
    stamps = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    (folder / "notes.txt").write_text("kept: not a frame of ours")
    again = extract_frames(video, folder, VideoConfig(fps=2, **keep_all), progress=False)
    assert [f.name for f in again.frames] == [f.name for f in sel.frames]
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir() if p.suffix == ".jpg"} == stamps  # reused
    extract_frames(video, folder, VideoConfig(fps=1, **keep_all), progress=False)
    assert sorted(p.name for p in folder.iterdir()) == ["frame_000000_t0000.000s.jpg", "frame_000010_t0001.000s.jpg",
                                                       "frame_000020_t0002.000s.jpg", "notes.txt"]


def test_a_folder_of_frames_is_selected_the_same_way(video, tmp_path):
    frames = tmp_path / "src"
    extract_frames(video, frames, VideoConfig(every=1, blur_ratio=0.0, duplicate_diff=0.0), progress=False)
    sel = extract_frames(frames, tmp_path / "chosen", VideoConfig(every=1, frames=True), progress=False)
    assert [f.index for f in sel.frames] == list(range(N_FRAMES))
    assert sorted(f.index for f in sel.frames if not f.used) == sorted(BLURRED + DUPLICATES)
    thinned = extract_frames(frames, tmp_path / "thinned", VideoConfig(every=3, frames=True), progress=False)
    assert [f.index for f in thinned.frames] == list(range(0, N_FRAMES, 3))
    chosen = tmp_path / "chosen"
    for f in sel.used:
        assert (chosen / f.name).read_bytes() == (frames / f.name).read_bytes()


def test_bad_inputs_are_named(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video")
    with pytest.raises(UserError, match="broken.mp4: cannot read video"):
        extract_frames(bad, tmp_path / "frames", VideoConfig(), progress=False)
    assert not (tmp_path / "frames").exists()
    with pytest.raises(UserError, match="every"):
        VideoConfig(every=0)
    with pytest.raises(UserError, match="fps"):
        VideoConfig(fps=-1.0)


def test_sequential_graph_is_a_window_with_log_spaced_loops():
    pairs = set(make_pairs(20, sequential_graph(20)))
    assert {(i, j) for i, j in pairs} == {(i, i + d) for d in (1, 2, 4, 8, 16) for i in range(20 - d)}
    assert sequential_graph(2) == "logwin-1-noncyclic"
