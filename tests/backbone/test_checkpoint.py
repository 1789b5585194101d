"""Safe reading, strict loading and writing of checkpoints (backbone.checkpoint)."""
from __future__ import annotations

import argparse
import pickletools
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from backbone.checkpoint import (
    CheckpointError,
    load_model,
    read_checkpoint,
    save_checkpoint,
)
from backbone.config import ModelConfig
from mast3r_sfm_dpp.core.errors import UserError

HEADS = ("head3.", "head4.")


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def tiny(tiny_checkpoint):
    """(state dict, config) of the tiny reference checkpoint. Do not modify the tensors."""
    state, config, _ = read_checkpoint(tiny_checkpoint)
    return state, config


@pytest.fixture(scope="module")
def tiny_model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


def _without(state: dict, *prefixes: str) -> dict:
    return {k: v for k, v in state.items() if not k.startswith(prefixes)}


def _save(path: Path, obj) -> Path:
    torch.save(obj, path)
    return path


def _small_state() -> dict[str, torch.Tensor]:
    return {"w": torch.arange(4000, dtype=torch.float32), "b": torch.ones(3)}


# ---------------------------------------------------------------------- the reference checkpoint
def test_tiny_reference_checkpoint_loads_completely(tiny_model, tiny, reference_entries):
    state, _ = tiny
    loaded = tiny_model.state_dict()
    assert reference_entries, "the reference state-dict listing is empty"
    assert set(loaded) == set(reference_entries) == set(state)
    for key, row in reference_entries.items():
        assert tuple(loaded[key].shape) == tuple(int(s) for s in row["shape"].split(",")), key
        assert torch.equal(loaded[key], state[key]), key
    assert not tiny_model.training and not any(m.training for m in tiny_model.modules())
    assert tiny_model.has_dg_heads and hasattr(tiny_model, "head3") and hasattr(tiny_model, "head4")


def test_tiny_reference_aliases_share_storage_after_loading(tiny_model, reference_entries):
    loaded = tiny_model.state_dict()
    aliases = {k: row["same_tensor_as"] for k, row in reference_entries.items() if row["same_tensor_as"]}
    assert len(aliases) == 8
    for key, other in aliases.items():
        assert loaded[key].data_ptr() == loaded[other].data_ptr()


def test_read_checkpoint_reports_layout_and_config(tiny_checkpoint, tiny):
    _, config, info = read_checkpoint(tiny_checkpoint)
    assert info.layout == "official" and info.source == str(tiny_checkpoint)
    assert set(info.keys) == {"model", "optimizer", "args", "epoch", "best_so_far"}
    assert info.constructor.startswith("AsymmetricMASt3R(") and "desc4" in info.constructor
    assert (config.desc_dim, config.dec_depth, config.dec_embed_dim, config.add_dg_pred_head) == (4, 10, 64, True)


# ---------------------------------------------------------------------- unreadable files
@pytest.mark.parametrize("keep", [0.5, 0.99])
def test_truncated_checkpoint_is_reported(tmp_path, keep):
    good = _save(tmp_path / "good.pth", {"model": _small_state()})
    data = good.read_bytes()
    bad = tmp_path / "cut.pth"
    bad.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(CheckpointError, match="truncated") as err:
        read_checkpoint(bad)
    assert str(bad) in str(err.value)


@pytest.mark.parametrize("where", [0.3, 0.5, 0.7])
def test_flipped_byte_in_the_tensor_data_is_refused(tmp_path, where):
    """A flipped byte inside the tensor data is invisible to torch.load (the weights just change); the CRC
    check refuses the file, naming it and the member."""
    good = _save(tmp_path / "good.pth", {"model": {"w": torch.arange(20000, dtype=torch.float32)}})
    with zipfile.ZipFile(good) as zf:
        info = next(i for i in zf.infolist() if i.filename.endswith("/data/0"))
    data = bytearray(good.read_bytes())
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26:info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len  # the local header, then the member's data
    data[start + int(info.compress_size * where)] ^= 0x10
    bad = tmp_path / "flipped.pth"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="fails its CRC check") as err:
        read_checkpoint(bad)
    assert str(bad) in str(err.value) and "data/0" in str(err.value)
    state, _, _ = read_checkpoint(good)
    assert torch.equal(state["w"], torch.arange(20000, dtype=torch.float32))


@pytest.mark.parametrize("content", [b"", b"hello, not a checkpoint\n", b"\x93NUMPY\x01\x00garbage"])
def test_not_a_checkpoint_is_reported(tmp_path, content):
    bad = tmp_path / "weights.pth"
    bad.write_bytes(content)
    with pytest.raises(CheckpointError, match="not a PyTorch checkpoint") as err:
        read_checkpoint(bad)
    assert str(bad) in str(err.value)


def test_missing_file_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_model(tmp_path / "absent.pth")


# ---------------------------------------------------------------------- refused globals
def _side_effect(marker: str) -> int:
    Path(marker).write_text("executed")
    return 0


class ReducePayload:
    """Unpickling calls ``_side_effect`` (a classic pickle exploit)."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return _side_effect, (self.marker,)


class SetstatePayload:
    """Unpickling runs ``__setstate__``."""

    def __init__(self, marker: str):
        self.marker = marker

    def __getstate__(self):
        return {"marker": self.marker}

    def __setstate__(self, state):
        _side_effect(state["marker"])


@pytest.mark.parametrize("payload, refused", [
    (ReducePayload, f"{_side_effect.__module__}.{_side_effect.__qualname__}"),
    (SetstatePayload, f"{SetstatePayload.__module__}.{SetstatePayload.__qualname__}"),
])
def test_unknown_global_is_refused_and_nothing_runs(tmp_path, payload, refused):
    marker = tmp_path / "marker.txt"
    path = _save(tmp_path / "evil.pth", {"model": _small_state(), "extra": payload(str(marker))})
    with pytest.raises(CheckpointError) as err:
        read_checkpoint(path)
    message = str(err.value)
    assert str(path) in message and repr(refused) in message and "nothing from the file was executed" in message
    assert not marker.exists()
    # Control: an unrestricted unpickler does run the payload, so the check above can fail.
    torch.load(path, weights_only=False)
    assert marker.read_text() == "executed"


@pytest.mark.parametrize("constructor", ["AsymmetricCroCo3DStereo(enc_depth=1)", "AsymmetricMASt3R(dec_depth='x')"])
def test_unusable_constructor_is_reported(tmp_path, constructor):
    path = _save(tmp_path / "odd_args.pth", {"model": _small_state(), "args": argparse.Namespace(model=constructor)})
    with pytest.raises(CheckpointError, match="unusable model constructor") as err:
        read_checkpoint(path)
    assert str(path) in str(err.value)


def test_constructor_string_is_parsed_not_evaluated(tmp_path):
    marker = tmp_path / "marker.txt"
    args = argparse.Namespace(model=f"__import__('pathlib').Path({str(marker)!r}).write_text('x')")
    path = _save(tmp_path / "evil_args.pth", {"model": _small_state(), "args": args})
    with pytest.raises(CheckpointError, match="unusable model constructor") as err:
        read_checkpoint(path)
    assert str(path) in str(err.value)
    assert not marker.exists()


def test_other_namespace_fields_are_kept_as_data(tmp_path, tiny):
    _, config = tiny
    args = argparse.Namespace(model=config.to_constructor_string(), train_criterion="ConfLoss(Regr3D(L21))")
    path = _save(tmp_path / "args.pth", {"model": _small_state(), "args": args, "epoch": 0})
    _, read_config, info = read_checkpoint(path)
    assert read_config == config and info.layout == "official"


def test_numpy_scalars_are_allowed(tmp_path):
    path = _save(tmp_path / "np.pth", {"model": _small_state(), "best_so_far": np.float64(0.25),
                                       "epoch": np.int64(3)})
    state, config, info = read_checkpoint(path)
    assert config is None and info.layout == "model-only" and torch.equal(state["w"], _small_state()["w"])


def test_numpy_1x_scalar_name_is_allowed(tmp_path):
    """Files written under NumPy 1.x name the helper ``numpy.core.multiarray.scalar``."""
    legacy = tmp_path / "legacy.pth"
    torch.save({"model": _small_state(), "best_so_far": np.float64(0.25)}, legacy,
               _use_new_zipfile_serialization=False)
    data = legacy.read_bytes()
    assert b"cnumpy._core.multiarray\nscalar\n" in data  # protocol-2 GLOBAL opcode as written by NumPy 2
    legacy.write_bytes(data.replace(b"cnumpy._core.multiarray\nscalar\n", b"cnumpy.core.multiarray\nscalar\n"))
    state, _, _ = read_checkpoint(legacy)
    assert torch.equal(state["b"], torch.ones(3))


def test_non_tensor_state_entries_are_reported(tmp_path):
    path = _save(tmp_path / "odd.pth", {"model": {"w": torch.ones(2), "step": 3}})
    with pytest.raises(CheckpointError, match="non-tensor entries: step"):
        read_checkpoint(path)


# ---------------------------------------------------------------------- strict key check
# Each successful load of the tiny model costs a second or more: tests below build as few as possible.
def test_layouts_without_constructor_need_explicit_config(tmp_path):
    for name, obj, layout in (("bare.pth", _small_state(), "state-dict"),
                              ("model_only.pth", {"model": _small_state(), "epoch": 1}, "model-only")):
        path = _save(tmp_path / name, obj)
        state, config, info = read_checkpoint(path)
        assert config is None and info.layout == layout and torch.equal(state["w"], _small_state()["w"])
        with pytest.raises(CheckpointError, match="pass a config") as err:
            load_model(path)
        assert str(path) in str(err.value)


def test_bare_state_dict_with_explicit_config_and_aliases_under_one_name(tiny, reference_entries):
    state, config = tiny
    alias_of = {k: row["same_tensor_as"] for k, row in reference_entries.items() if row["same_tensor_as"]}
    assert len(alias_of) == 8
    model = load_model({k: v for k, v in state.items() if k not in alias_of}, config=config)
    loaded = model.state_dict()
    assert set(loaded) == set(state)
    assert all(torch.equal(loaded[k], state[k]) for k in state)
    for key, other in alias_of.items():
        assert loaded[key].data_ptr() == loaded[other].data_ptr()


def test_missing_dg_heads_required_is_an_error(tiny):
    state, config = tiny
    with pytest.raises(CheckpointError) as err:
        load_model(_without(state, *HEADS), config=config, require_dg_heads=True)
    assert "no Doppelgangers++ heads (head3/head4)" in str(err.value) and "plain MASt3R" in str(err.value)


@pytest.mark.parametrize("require", [None, False])
def test_missing_dg_heads_not_required_builds_plain_mast3r(tiny, caplog, require):
    state, config = tiny
    plain = _without(state, *HEADS)
    with caplog.at_level("WARNING", logger="backbone.checkpoint"):
        model = load_model(plain, config=config, require_dg_heads=require)
    assert "no Doppelgangers++ heads" in caplog.text
    assert not model.has_dg_heads and not hasattr(model, "head3")
    assert model.config == config.with_(add_dg_pred_head=False)
    assert set(model.state_dict()) == set(plain)


def test_dg_heads_not_wanted_are_skipped(tiny):
    state, config = tiny
    model = load_model(state, config=config, require_dg_heads=False)
    assert not model.has_dg_heads
    assert set(model.state_dict()) == set(_without(state, *HEADS))


@pytest.mark.parametrize("removed", [("head3.proj.", "head3.feat_proj."), ("dec_blocks2.3.",), ("enc_norm.",)])
def test_missing_tensors_are_reported_by_group(tiny, reference_entries, removed):
    state, config = tiny
    group = removed[0].split(".")[0]
    n_removed = sum(k.startswith(removed) for k in reference_entries)
    n_group = sum(k.split(".")[0] == group for k in reference_entries)
    with pytest.raises(CheckpointError) as err:
        load_model(_without(state, *removed), config=config)
    assert f"missing {n_removed} of {n_group} tensors of {group}: " in str(err.value)


def test_one_missing_dg_head_is_named(tiny):
    state, config = tiny
    with pytest.raises(CheckpointError) as err:
        load_model(_without(state, "head4."), config=config)
    assert "this checkpoint has no Doppelgangers++ heads (head4)" in str(err.value)


def test_wrong_shape_is_reported(tiny):
    state, config = tiny
    bad = {**state, "decoder_embed.weight": torch.zeros(64, 512)}
    with pytest.raises(CheckpointError) as err:
        load_model(bad, config=config)
    assert "decoder_embed.weight (64, 512) (model: (64, 1024))" in str(err.value)


def test_unexpected_tensor_is_reported(tiny):
    state, config = tiny
    bad = {**state, "dec_blocks2.10.norm1.weight": torch.zeros(64)}
    with pytest.raises(CheckpointError) as err:
        load_model(bad, config=config)
    assert "1 unexpected tensors: dec_blocks2.10.norm1.weight (64,)" in str(err.value)


def test_explicit_config_that_does_not_fit_is_reported(tiny):
    state, config = tiny
    with pytest.raises(CheckpointError) as err:
        load_model(state, config=config.with_(desc_dim=8))
    assert "downstream_head1.head_local_features" in str(err.value) and "wrong shape" in str(err.value)


def test_aliases_that_differ_are_rejected(tiny):
    state, config = tiny
    key = "downstream_head2.dpt.scratch.layer_rn.2.weight"
    with pytest.raises(CheckpointError, match="layer_rn.2.weight"):
        load_model({**state, key: state[key] + 1}, config=config)


def test_dec_blocks2_is_duplicated_from_dec_blocks_when_absent(tiny):
    """Also: an in-memory checkpoint dict with ``args`` (no explicit config)."""
    state, config = tiny
    args = argparse.Namespace(model=config.to_constructor_string())
    model = load_model({"model": _without(state, "dec_blocks2."), "args": args})
    assert model.config == config
    loaded = model.state_dict()
    dec2 = [k for k in loaded if k.startswith("dec_blocks2.")]
    assert len(dec2) == 240
    for key in dec2:
        source = state["dec_blocks." + key[len("dec_blocks2."):]]
        assert torch.equal(loaded[key], source)
    # the two decoders are independent parameters after loading (trainable separately)
    assert model.dec_blocks[0].norm1.weight is not model.dec_blocks2[0].norm1.weight


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_load_to_cuda(tiny_checkpoint, tiny):
    state, _ = tiny
    model = load_model(tiny_checkpoint, device="cuda")
    loaded = model.state_dict()
    assert all(v.device.type == "cuda" for v in loaded.values())
    assert all(torch.equal(loaded[k].cpu(), state[k]) for k in state)


# ---------------------------------------------------------------------- writing
OPTIMIZER = {"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]}


@pytest.fixture(scope="module")
def saved(tmp_path_factory, tiny_model) -> Path:
    path = tmp_path_factory.mktemp("saved") / "out" / "checkpoint-last.pth"
    assert save_checkpoint(path, tiny_model, {"lr": 1e-4, "epochs": 5}, optimizer=OPTIMIZER, epoch=3,
                           best_so_far=0.25) == path
    return path


def test_save_writes_the_official_layout(saved, tiny):
    state, config = tiny
    assert sorted(p.name for p in saved.parent.iterdir()) == [saved.name]  # no temp file left
    # Independent reader: plain torch.load with only argparse.Namespace allow-listed.
    with torch.serialization.safe_globals([argparse.Namespace]):
        raw = torch.load(saved, map_location="cpu", weights_only=True)
    assert set(raw) == {"model", "args", "optimizer", "epoch", "best_so_far"}
    assert vars(raw["args"]) == {"model": config.to_constructor_string(), "lr": 1e-4, "epochs": 5}
    assert raw["optimizer"] == OPTIMIZER and raw["epoch"] == 3 and raw["best_so_far"] == 0.25
    assert set(raw["model"]) == set(state)


def test_save_then_read_and_load_round_trip(saved, tiny, tiny_model):
    state, config = tiny
    read_state, read_config, info = read_checkpoint(saved)
    assert read_config == config == tiny_model.config and info.layout == "official"
    assert ModelConfig.from_constructor_string(info.constructor) == tiny_model.config
    assert all(torch.equal(read_state[k], state[k]) for k in state)
    reloaded = load_model(saved, require_dg_heads=True)
    assert all(torch.equal(v, state[k]) for k, v in reloaded.state_dict().items())


def test_saved_file_pickles_only_allowed_globals(saved):
    """The written pickle needs nothing beyond torch's rebuild helpers and argparse.Namespace."""
    with zipfile.ZipFile(saved) as z:
        data = z.read(next(n for n in z.namelist() if n.endswith("data.pkl")))
    globals_ = {arg for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"}
    assert "argparse Namespace" in globals_
    assert all(g.startswith(("torch", "collections OrderedDict", "argparse Namespace")) for g in globals_), globals_


def test_save_refuses_what_would_not_load_back(tmp_path, tiny_model):
    path = tmp_path / "bad.pth"
    with pytest.raises(TypeError, match="epoch"):
        save_checkpoint(path, tiny_model, None, epoch=np.int64(3))
    with pytest.raises(TypeError, match="criterion"):
        save_checkpoint(path, tiny_model, {"criterion": object()})
    with pytest.raises(ValueError, match="model"):
        save_checkpoint(path, tiny_model, {"model": "AsymmetricMASt3R()"})
    assert list(tmp_path.iterdir()) == []
