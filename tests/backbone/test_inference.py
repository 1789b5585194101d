"""Encode-once pair inference against the plain per-pair forward of the same network.

Small synthetic images (a few tokens per side, including a portrait image and an odd token grid)
keep this fast; the tiny reference checkpoint gives realistic weights.
"""
from __future__ import annotations

import math

import pytest
import torch

from backbone.checkpoint import load_model
from backbone.inference import PairInference, default_device
from mast3r_sfm_dpp.core.errors import UserError

pytestmark = pytest.mark.usefixtures("one_thread")  # many small ops: one thread is faster

SHAPES = {"a": (32, 48), "b": (32, 48), "c": (32, 48), "portrait": (48, 32), "odd": (48, 80)}
VIEW_NAMES = {"ii": ("ij", 0, "pts3d"), "ji": ("ij", 1, "pts3d_in_other_view"),
              "jj": ("ji", 0, "pts3d"), "ij": ("ji", 1, "pts3d_in_other_view")}


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


@pytest.fixture(scope="module")
def images() -> dict[str, torch.Tensor]:
    """Smooth deterministic images in [-1, 1]: sums of random low-frequency waves."""
    g = torch.Generator().manual_seed(7)
    out = {}
    for name, (H, W) in SHAPES.items():
        y, x = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
        f = torch.rand(3, 3, 2, generator=g) * 6
        phase = torch.rand(3, 3, generator=g) * 2 * math.pi
        img = sum(torch.sin(2 * math.pi * (f[:, k, 0, None, None] * x + f[:, k, 1, None, None] * y)
                            + phase[:, k, None, None]) for k in range(3)) / 3
        out[name] = img.clamp(-1, 1)[None]
    return out


def close(ours: torch.Tensor, ref: torch.Tensor, what: str) -> None:
    """The fidelity rule: max|ours - ref| <= 1e-4 * max|ref|."""
    assert ours.shape == ref.shape, f"{what}: {tuple(ours.shape)} != {tuple(ref.shape)}"
    err, scale = (ours - ref).abs().max().item(), ref.abs().max().item()
    assert err <= 1e-4 * scale, f"{what}: max|diff| {err:.3g} > 1e-4 * {scale:.3g}"


def engine(model, images, **kwargs) -> PairInference:
    inf = PairInference(model, device="cpu", progress=False, **kwargs)
    inf.encode_images(images)
    return inf


def forward_pair(model, images, v1: str, v2: str):
    shape = lambda k: torch.tensor([images[k].shape[-2:]])  # noqa: E731
    with torch.no_grad():
        return model(images[v1], shape(v1), images[v2], shape(v2))


@pytest.mark.slow
def test_encode_once_equals_full_forward(model, images):
    """Logits and the four views of every pair equal two official-style forwards (i->j, j->i)."""
    pairs = [("a", "b"), ("c", "a"), ("a", "portrait"), ("odd", "b")]
    results = engine(model, images, batch_size=2).run_pairs(pairs, geometry=True)
    assert [(r.i, r.j) for r in results] == pairs
    for res in results:
        ref = {"ij": forward_pair(model, images, res.i, res.j), "ji": forward_pair(model, images, res.j, res.i)}
        for o, order in enumerate(("ij", "ji")):
            for h in range(2):
                close(res.logits[o, h], ref[order][2 + h][0], f"{res.i}-{res.j} logits {order} head{3 + h}")
        for view, (order, branch, pts_key) in VIEW_NAMES.items():
            got, want = getattr(res.geometry, view), ref[order][branch]
            image = res.i if view[0] == "i" else res.j
            assert got.pts3d.shape == (*SHAPES[image], 3), "natural layout, full resolution"
            close(got.pts3d, want[pts_key][0], f"{res.i}-{res.j} {view} pts3d")
            for name in ("conf", "desc", "desc_conf"):
                close(getattr(got, name), want[name][0], f"{res.i}-{res.j} {view} {name}")
            assert torch.isfinite(got.pts3d).all()


def test_both_orders_come_from_one_decoder_call(model, images):
    """Equal shapes: one decoder call holds both orders of every pair of the batch; the result equals
    separate calls and the reversed pair (orders swapped)."""
    calls = []
    hook = model.dec_blocks[0].register_forward_hook(lambda mod, args, out: calls.append(args[0].shape[0]))
    try:
        inf = engine(model, images, batch_size=2)
        batched = inf.run_pairs([("a", "b"), ("b", "c")])
        assert calls == [4], f"expected one decoder call of 2 pairs x 2 orders, got row counts {calls}"
        calls.clear()
        inf.run_pairs([("a", "portrait")])
        assert calls == [1, 1], "different shapes: one call per order"
    finally:
        hook.remove()
    alone = inf.run_pairs([("a", "b")])[0]
    reverse = inf.run_pairs([("b", "a")])[0]
    close(batched[0].logits, alone.logits, "batched vs alone")
    close(reverse.logits, alone.logits.flip(0), "reversed pair = swapped orders")


def test_geometry_heads_only_when_asked(model, images):
    counts = {1: 0, 2: 0}
    hooks = [getattr(model, f"downstream_head{b}").register_forward_hook(
        lambda mod, args, out, b=b: counts.__setitem__(b, counts[b] + 1)) for b in (1, 2)]
    try:
        inf = engine(model, images)
        scores = inf.run_pairs([("a", "b"), ("a", "portrait")])
        assert counts == {1: 0, 2: 0}, "3D/descriptor heads ran for a scores-only call"
        assert all(r.geometry is None and r.tokens is None for r in scores)
        full = inf.run_pairs([("a", "b")], geometry=True)
        assert counts == {1: 1, 2: 1}
    finally:
        for h in hooks:
            h.remove()
    torch.testing.assert_close(full[0].logits, scores[0].logits, rtol=0, atol=0)


def test_geometry_decided_per_pair_from_logits(model, images):
    """A callable ``geometry`` sees each pair's logits; heads run only on the rows of chosen pairs."""
    pairs = [("a", "b"), ("b", "c"), ("c", "a"), ("a", "portrait")]
    inf = engine(model, images, batch_size=4)
    logits = {(r.i, r.j): r.logits for r in inf.run_pairs(pairs)}
    chosen = {("b", "c"), ("a", "portrait")}
    rows = []
    hook = model.downstream_head1.register_forward_hook(lambda mod, args, out: rows.append(args[0][0].shape[0]))
    seen = []

    def decide(lg):
        seen.append(lg)
        return any(torch.equal(lg, logits[p]) for p in chosen)

    try:
        results = inf.run_pairs(pairs, geometry=decide)
    finally:
        hook.remove()
    assert len(seen) == len(pairs)
    assert {(r.i, r.j) for r in results if r.geometry is not None} == chosen
    assert sorted(rows) == [1, 1, 2], "same-shape pair: its 2 rows in one head call; portrait pair: 1 + 1"
    ref = inf.run_pairs([("b", "c")], geometry=True)[0].geometry
    got = next(r for r in results if (r.i, r.j) == ("b", "c")).geometry
    for view in VIEW_NAMES:
        close(getattr(got, view).pts3d, getattr(ref, view).pts3d, f"b-c {view}")


@pytest.mark.slow
def test_batching_equals_one_by_one(model, images):
    pairs = [("a", "b"), ("portrait", "a"), ("b", "c"), ("c", "a")]
    streamed = {(r.i, r.j): r for r in engine(model, images, batch_size=3).iter_pairs(pairs, geometry=True)}
    assert set(streamed) == set(pairs)
    single = engine(model, images, batch_size=1).run_pairs(pairs, geometry=True)
    for y in single:
        x = streamed[(y.i, y.j)]
        close(x.logits, y.logits, f"{x.i}-{x.j} logits")
        for view in VIEW_NAMES:
            close(getattr(x.geometry, view).pts3d, getattr(y.geometry, view).pts3d, f"{x.i}-{x.j} {view}")


def test_encodings_and_token_lists(model, images):
    """Cached encodings are the encoder output; token lists are the decoder lists, usable for training."""
    inf = engine(model, images)
    enc = inf.encodings["portrait"]
    with torch.no_grad():
        tok, pos = model.encode(images["portrait"], torch.tensor([SHAPES["portrait"]]))
        ref1, ref2 = model.decode(*model.encode(images["a"], torch.tensor([SHAPES["a"]])), tok, pos)
    assert enc.shape == SHAPES["portrait"] and torch.equal(enc.pos, pos[0])
    assert enc.pos[-1].tolist() == [SHAPES["portrait"][0] // 16 - 1, SHAPES["portrait"][1] // 16 - 1]
    close(enc.tokens, tok[0], "encoder tokens")
    res = inf.run_pairs([("a", "portrait")], tokens=True)[0]
    branch1, branch2 = res.tokens.forward
    assert len(branch1) == len(branch2) == model.config.dec_depth + 1
    for k, (x, y) in enumerate(zip(branch1 + branch2, ref1 + ref2)):
        close(x, y[0], f"token list entry {k}")
    # ordinary tensors: a training step on the cached tokens can backpropagate into the heads
    logits = model.head3([t[None] for t in res.tokens.backward[0]])
    logits.sum().backward()
    assert model.head3.proj.weight.grad is not None
    model.zero_grad(set_to_none=True)


def test_errors(model, images, tiny_checkpoint):
    inf = engine(model, {"a": images["a"]})
    with pytest.raises(KeyError, match="'b' has not been encoded"):
        inf.run_pairs([("a", "b")])
    with pytest.raises(ValueError, match="itself"):
        inf.run_pairs([("a", "a")])
    with pytest.raises(ValueError, match="autocast_dtype"):
        PairInference(model, device="cpu", autocast_dtype=torch.float64)
    with pytest.raises(ValueError, match="true_shape"):
        model.encode(images["a"], torch.tensor([[48, 32]]))
    plain = load_model(tiny_checkpoint, require_dg_heads=False)
    res = engine(plain, images).run_pairs([("a", "b")])[0]
    assert res.logits is None
    with pytest.raises(UserError, match="no Doppelgangers"):
        plain.classify([], [])
    assert default_device().type in ("cuda", "mps", "cpu")


def test_autocast_keeps_heads_in_float32(model, images):
    """Under (CPU bf16) autocast the decoder runs in bf16 while every head sees float32 inputs."""
    dtypes = {}
    watched = {"decoder": model.dec_blocks[0].attn.qkv, "head3": model.head3.feat_proj,
               "dpt": model.downstream_head1.dpt.act_postprocess[0][0],
               "local": model.downstream_head2.head_local_features.fc1}

    def record(name):
        def hook(mod, args, out):
            dtypes.setdefault(name, (args[0].dtype, out.dtype))
        return hook

    hooks = [m.register_forward_hook(record(n)) for n, m in watched.items()]
    try:
        low = engine(model, images, autocast_dtype=torch.bfloat16).run_pairs([("a", "b")], geometry=True)[0]
    finally:
        for h in hooks:
            h.remove()
    assert dtypes["decoder"][1] == torch.bfloat16, "autocast not active in the decoder"
    for name in ("head3", "dpt", "local"):
        assert dtypes[name] == (torch.float32, torch.float32), f"{name} ran in {dtypes[name]}"
    ref = engine(model, images).run_pairs([("a", "b")])[0]
    assert low.logits.dtype == torch.float32 and low.geometry.ii.pts3d.dtype == torch.float32
    assert (low.logits - ref.logits).abs().max() < 0.1 * ref.logits.abs().max()
