import json

import numpy as np

from mast3r_sfm_dpp.core.jsonsafe import json_safe


def test_numpy_values_become_plain_json_that_round_trips():
    value = {1: np.float32(0.5), "a": (np.int64(3), np.bool_(True)), "m": np.arange(4).reshape(2, 2),
             "bad": [float("nan"), np.float64("inf")], "none": None, "obj": complex(1, 2)}
    out = json_safe(value)
    assert out == {"1": 0.5, "a": [3, True], "m": [[0, 1], [2, 3]], "bad": [None, None], "none": None,
                   "obj": "(1+2j)"}
    assert type(out["a"][0]) is int and type(out["a"][1]) is bool and type(out["1"]) is float
    assert json.loads(json.dumps(out, allow_nan=False)) == out
