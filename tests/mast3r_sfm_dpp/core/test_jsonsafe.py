"""The package's one JSON policy: plain-JSON values, the atomic writer and the bounded reader."""
import errno
import json
import os

import numpy as np
import pytest

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.jsonsafe import JsonFileError, json_safe, read_json, write_json


def test_numpy_values_become_plain_json_that_round_trips():
    value = {1: np.float32(0.5), "a": (np.int64(3), np.bool_(True)), "m": np.arange(4).reshape(2, 2),
             "bad": [float("nan"), np.float64("inf")], "none": None, "obj": complex(1, 2)}
    out = json_safe(value)
    assert out == {"1": 0.5, "a": [3, True], "m": [[0, 1], [2, 3]], "bad": [None, None], "none": None,
                   "obj": "(1+2j)"}
    assert type(out["a"][0]) is int and type(out["a"][1]) is bool and type(out["1"]) is float
    assert json.loads(json.dumps(out, allow_nan=False)) == out



def test_write_json_has_one_policy_and_round_trips(tmp_path):
    path = write_json(tmp_path / "sub" / "a.json", {"x": np.float32(0.25), "nan": float("nan"), "t": (1, 2),
                                                    "path": tmp_path})
    text = path.read_text()
    assert "NaN" not in text and text.startswith('{\n "x": 0.25')  # indent 1, never NaN
    assert read_json(path) == {"x": 0.25, "nan": None, "t": [1, 2], "path": str(tmp_path)}
    assert oct(path.stat().st_mode & 0o777) == oct(0o666 & ~_umask())  # usual permissions, not mkstemp's 0600


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_a_failed_write_leaves_the_previous_file_and_no_temporary(tmp_path, monkeypatch):
    path = write_json(tmp_path / "a.json", {"v": 1})

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match="a.json"):
        write_json(path, {"v": 2})
    assert read_json(path) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


@pytest.mark.parametrize("content, message", [
    (b'{"a": 1,\n "b": }', r"bad\.json:2: settings file is not valid JSON \(Expecting value\)"),
    (b"", r"bad\.json:1: settings file is not valid JSON"),
    (b'{"a": "\xff"}', r"bad\.json: settings file is not UTF-8 text"),
    (b"[" * 100_000 + b"]" * 100_000, r"bad\.json: settings file is nested too deeply"),
])
def test_corrupt_json_is_a_clear_error_naming_the_file(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(JsonFileError, match=message) as info:
        read_json(path, "settings file")
    assert isinstance(info.value, UserError) and isinstance(info.value, ValueError)


def test_oversize_and_missing_json_are_refused_unread(tmp_path):
    path = tmp_path / "big.json"
    path.write_text("[" + "0," * 600 + "0]")
    with pytest.raises(JsonFileError, match=r"big\.json: history of 1203 bytes, more than the 1000 read"):
        read_json(path, "history", max_bytes=1000)
    assert len(read_json(path, "history", max_bytes=1203)) == 601
    with pytest.raises(JsonFileError, match=r"gone\.json: history not found"):
        read_json(tmp_path / "gone.json", "history")
    with pytest.raises(JsonFileError, match=r"cannot read the history"):
        read_json(tmp_path, "history")  # a folder
