"""2D RoPE against the official stand-alone outputs (``rope_unit`` of the manifest) and analytic properties."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from backbone.blocks import grid_positions
from backbone.config import ModelConfig
from backbone.rope import RoPE2D, rope_2d

ROPE_KEY = re.compile(r"rope_(?P<grid>\d+x\d+)_hd(?P<hd>\d+)")
BASE = ModelConfig().rope_base  # the reference file was made with RoPE100, the released setting


def test_rope_matches_reference(manifest, reference):
    z = np.load(reference / manifest["rope_unit"])
    keys = [k for k in z.files if k.startswith("rope_")]
    assert keys, "the RoPE unit file holds no rope_* key"
    for key in keys:
        m = ROPE_KEY.fullmatch(key)
        assert m, f"unrecognised RoPE key {key}"
        grid, hd = m["grid"], int(m["hd"])
        tokens, pos, ref = z[f"tokens_{grid}_hd{hd}"], z[f"pos_{grid}"], z[key]
        assert tokens.shape[-1] == hd, f"{key}: head size {tokens.shape[-1]} != {hd} from the key"
        ours = rope_2d(torch.from_numpy(tokens), torch.from_numpy(pos), BASE).numpy()
        assert ours.shape == ref.shape
        err = np.abs(ours - ref).max()
        assert err <= manifest["tolerance"]["dense_rel_to_max"] * np.abs(ref).max(), f"{key}: max|diff| {err:.3g}"
    print(f"rope tensors compared: {len(keys)}")


def test_rope_is_a_rotation_with_relative_dot_products():
    """Position (0, 0) is the identity, norms are kept, and q.k depends only on the position difference."""
    torch.manual_seed(0)
    hd, D = 16, 8
    q, k = torch.randn(1, 1, 1, hd, dtype=torch.float64), torch.randn(1, 1, 1, hd, dtype=torch.float64)
    origin = torch.zeros(1, 1, 2, dtype=torch.int64)
    torch.testing.assert_close(rope_2d(q, origin, BASE), q)

    def at(x, r, c):
        return rope_2d(x, torch.tensor([[[r, c]]]), BASE)

    torch.testing.assert_close(at(q, 3, 5).norm(), q.norm())
    d1 = (at(q, 7, 2) * at(k, 4, 9)).sum()
    d2 = (at(q, 3, 0) * at(k, 0, 7)).sum()
    torch.testing.assert_close(d1, d2, rtol=1e-5, atol=1e-6)  # angles are float32, as in the reference
    # analytic: rows rotate channel 0 with channel D/2 by angle r * base**0 = r
    r = 2
    x = torch.zeros(1, 1, 1, hd, dtype=torch.float64)
    x[..., 0] = 1.0
    y = at(x, r, 0)
    assert math.isclose(y[..., 0].item(), math.cos(r), abs_tol=1e-6)
    assert math.isclose(y[..., D // 2].item(), math.sin(r), abs_tol=1e-6)
    # columns act on the second half only
    assert torch.equal(at(x, 0, 3), x)


def test_rope_module_and_shape_errors():
    pos = grid_positions(2, 3, 4)
    assert pos.shape == (2, 12, 2) and pos[0, 5].tolist() == [1, 1]
    x = torch.randn(2, 3, 12, 8)
    torch.testing.assert_close(RoPE2D(BASE)(x, pos), rope_2d(x, pos, BASE))
    with pytest.raises(ValueError, match="divisible by 4"):
        rope_2d(torch.randn(2, 3, 12, 6), pos)
    with pytest.raises(ValueError, match="do not match"):
        rope_2d(torch.randn(2, 3, 11, 8), pos)
