"""The stage timer logs a stage's wall time, CPU time and peak RSS, also when the stage fails."""
import logging
import re
import time

import numpy as np
import pytest

from mast3r_sfm_dpp.core.timing import peak_memory, peak_rss_mb, stage_timer

LINE = re.compile(r"stage (?P<name>.+): (?P<wall>[\d.]+) s wall, (?P<cpu>[\d.]+) s CPU, peak RSS (?P<rss>\d+) MiB")


def test_stage_timer_logs_wall_cpu_and_peak_rss(caplog):
    timings = {"before": 1.0}
    with caplog.at_level(logging.INFO, logger="mast3r_sfm_dpp.core.timing"):
        with stage_timer("busy stage", timings) as timing:
            block = np.ones(40 * 2**20 // 8)  # 40 MiB touched
            end = time.process_time() + 0.05
            while time.process_time() < end:
                block.sum()
    (record,) = [r for r in caplog.records if r.name == "mast3r_sfm_dpp.core.timing"]
    m = LINE.fullmatch(record.getMessage())
    assert m and m["name"] == "busy stage" and record.levelno == logging.INFO
    assert float(m["wall"]) >= 0.05 and float(m["cpu"]) >= 0.05
    assert timing.wall_s >= timing.cpu_s * 0.5 and timing.cpu_s >= 0.05
    assert int(m["rss"]) == round(timing.peak_rss_mb) and timing.peak_rss_mb >= 40
    assert timings == {"before": 1.0, "busy stage": timing.wall_s}
    assert timing.cuda_peak_mb is None  # no CUDA in use here


def test_a_failed_stage_is_logged_too(caplog):
    with caplog.at_level(logging.INFO, logger="mast3r_sfm_dpp.core.timing"):
        with pytest.raises(KeyError), stage_timer("broken"):
            raise KeyError("x")
    assert [m["name"] for r in caplog.records if (m := LINE.fullmatch(r.getMessage()))] == ["broken"]


def test_peak_rss_never_decreases():
    first = peak_rss_mb()
    assert first > 0 and peak_rss_mb() >= first
    assert re.fullmatch(r"peak RSS \d+ MiB", peak_memory())
