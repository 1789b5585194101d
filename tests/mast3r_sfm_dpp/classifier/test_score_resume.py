"""``score`` resumes: an interrupted scoring keeps every finished pair, a rerun scores only the rest.

The cache itself is checked without the network (orientation, damaged lines, other producers); the
resume end to end runs the ``score`` command in-process with the tiny reference network on 4 photos, a
``KeyboardInterrupt`` injected after k pairs.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from backbone.inference import PairInference
from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.classifier.score_cache import ScoreCache
from mast3r_sfm_dpp.cli import main

N_IMAGES = 4
N_PAIRS = N_IMAGES * (N_IMAGES - 1) // 2


def _images(tmp_path, n=2):
    paths = []
    for k in range(n):
        paths.append(tmp_path / f"im{k}.jpg")
        paths[-1].write_bytes(f"image {k}".encode())
    return paths


def test_cache_round_trip_orientation_and_producer(tmp_path):
    paths = _images(tmp_path, 3)
    logits = np.arange(8, dtype=np.float32).reshape(2, 2, 2) / 7  # values that are not short decimals
    cache = ScoreCache(tmp_path / "c", "producer-a")
    assert cache.load(paths, [(0, 1)]) == {}
    cache.save(0, 1, logits)
    cache.close()
    again = ScoreCache(tmp_path / "c", "producer-a")
    got = again.load(paths, [(0, 1), (1, 0), (0, 2)])
    assert set(got) == {(0, 1), (1, 0)}
    assert np.array_equal(got[(0, 1)], logits)  # bit for bit
    assert np.array_equal(got[(1, 0)], logits[::-1])  # the other order first
    assert ScoreCache(tmp_path / "c", "producer-b").load(paths, [(0, 1)]) == {}


def test_damaged_lines_are_ignored_and_appending_goes_on(tmp_path, caplog):
    paths = _images(tmp_path, 3)
    cache = ScoreCache(tmp_path / "c", "p")
    cache.load(paths, [(0, 1), (0, 2)])
    cache.save(0, 1, np.ones((2, 2, 2)))
    cache.save(0, 2, np.zeros((2, 2, 2)))
    cache.close()
    path = tmp_path / "c" / "scores-r0.jsonl"
    first, second = path.read_text().splitlines()
    record = json.loads(first)
    record["l"][0] = 2.0  # edited value: the check fails
    path.write_text(json.dumps(record) + "\n" + second[: len(second) // 2])  # torn last line, no newline
    fresh = ScoreCache(tmp_path / "c", "p")
    assert fresh.load(paths, [(0, 1), (0, 2)]) == {}
    assert "2 damaged line(s)" in caplog.text
    fresh.save(1, 2, np.full((2, 2, 2), 0.5))  # appended after the torn line, not glued to it
    fresh.close()
    assert set(ScoreCache(tmp_path / "c", "p").load(paths, [(1, 2)])) == {(1, 2)}


@pytest.fixture(scope="module")
def four_photos(photo_subset):
    return photo_subset("nle_tower", N_IMAGES)


class _Injected:
    """Counts the pairs the decoder yields; raises ``KeyboardInterrupt`` after ``stop_after`` of them."""

    def __init__(self, monkeypatch, stop_after: int | None = None):
        self.count, original = 0, PairInference.iter_pairs

        def iter_pairs(runner, *args, **kwargs):
            for res in original(runner, *args, **kwargs):
                if stop_after is not None and self.count == stop_after:
                    raise KeyboardInterrupt
                self.count += 1
                yield res

        monkeypatch.setattr(PairInference, "iter_pairs", iter_pairs)


def _score(folder, out, checkpoint, *extra) -> int:
    return main(["score", str(folder), "--weights", str(checkpoint), "--size", "224", "--batch-size", "1",
                 "--out", str(out), "-q", *extra])


@pytest.mark.slow
def test_interrupted_score_resumes_with_the_same_csv(four_photos, tiny_checkpoint, tmp_path, monkeypatch):
    reference = tmp_path / "ref" / "scores.csv"
    assert _score(four_photos, reference, tiny_checkpoint) == 0

    out = tmp_path / "run" / "scores.csv"
    k = 2
    with monkeypatch.context() as m:
        _Injected(m, stop_after=k)
        assert _score(four_photos, out, tiny_checkpoint) == 130  # the CLI's interrupt exit code
    assert not out.exists()
    lines = (out.parent / "scores.csv.cache" / "scores-r0.jsonl").read_text().splitlines()
    assert len(lines) == k

    with monkeypatch.context() as m:
        counter = _Injected(m)
        assert _score(four_photos, out, tiny_checkpoint) == 0
    assert counter.count == N_PAIRS - k  # only the remaining pairs were decoded
    assert out.read_text() == reference.read_text()

    with monkeypatch.context() as m:  # another vote rule and tau: everything from the cache
        counter = _Injected(m)
        assert _score(four_photos, out, tiny_checkpoint, "--vote", "two", "--tau", "0.3") == 0
    assert counter.count == 0
    assert len(out.read_text().splitlines()) == N_PAIRS + 1


def test_preprocessing_is_part_of_the_key(tmp_path):
    a = ScoreCache.producer_id("w", PreprocessConfig(size=224), None)
    assert a != ScoreCache.producer_id("w", PreprocessConfig(size=512), None)
    assert a != ScoreCache.producer_id("w", PreprocessConfig(size=224), "bf16")
    assert a != ScoreCache.producer_id("w2", PreprocessConfig(size=224), None)
