"""The allow-list unpickler rebuilds NumPy arrays and plain containers and refuses every other global unrun."""
import io
import os
import pickle

import numpy as np
import pytest

from mast3r_sfm_dpp.core.unpickle import RefusedGlobal, load_allowed


class _Hostile:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def test_numpy_arrays_and_containers_are_rebuilt():
    rows = np.empty(2, dtype=object)
    rows[0], rows[1] = ["a.jpg", "b.jpg", 1], ("c.jpg", "d.jpg", 0.5)
    value = {"centroids": np.arange(6, dtype=np.float32).reshape(2, 3), "rows": rows, "n": np.int64(7), "t": (1, "x")}
    for protocol in (3, 4):  # np.save writes protocol 3, pickle.dumps 4
        out = load_allowed(io.BytesIO(pickle.dumps(value, protocol=protocol)))
        np.testing.assert_array_equal(out["centroids"], value["centroids"])
        assert out["centroids"].dtype == np.float32 and list(out["rows"]) == list(rows)
        assert out["n"] == 7 and type(out["n"]) is np.int64 and out["t"] == (1, "x")


def test_a_global_outside_the_list_is_refused_before_it_runs(tmp_path):
    marker = tmp_path / "ran"
    data = pickle.dumps([np.zeros(2), _Hostile(str(marker))])
    with pytest.raises(RefusedGlobal, match=r"refused global posix\.mkdir \(nothing from the file was executed\)"):
        load_allowed(io.BytesIO(data))
    assert not marker.exists()
    assert isinstance(RefusedGlobal("m", "n"), pickle.UnpicklingError)


def test_the_allow_list_can_be_narrowed():
    with pytest.raises(RefusedGlobal, match=r"refused global numpy\.(_core|core)\.multiarray\._reconstruct"):
        load_allowed(io.BytesIO(pickle.dumps(np.zeros(2))), allowed={})
