"""The network against the official tensors of every case of the reference manifest.

Driven by ``manifest.json`` only: for each case the stored preprocessed images ``img_p``/``img_q``
are fed to the tiny reference checkpoint and every tensor of the ``.npz`` this suite owns is
compared (``max|ours - ref| <= tol * max|ref|``, integers exact):

* the staged path: both orders as rows of one batch when the two images share a shape (the
  official symmetric batch), else one order per call; positions, patch embedding, encoder,
  ``decoder_embed``, every decoder block, final norms, raw head tensors, dense outputs;
* the batch-1 path: :meth:`MASt3R.forward` once per order; dense outputs.

Every key of a case must be owned by some suite (this one, preprocessing, DG heads, matching);
an unknown key fails :func:`test_every_key_has_an_owner`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch

from backbone.checkpoint import load_model, read_checkpoint
from backbone.model import MASt3R

# Keys owned by other suites (checked first, in this order).
OTHER_OWNERS = (
    (re.compile(r".*_head[34]_.*|.*dg_.*|score_.*"), "tests/heads/test_dg_fidelity.py"),
    (re.compile(r"img_.*|true_shape_.*|map_.*"), "tests/backbone/test_preprocess.py"),
    (re.compile(r"nn_.*"), "tests/mast3r_sfm_dpp/sfm/pairwise/test_matching_fidelity.py"),
)
# Keys owned here: stage name -> pattern.
ORDER = r"(?P<order>pq|qp)"
OWN_KEYS = {
    "positions": re.compile(r"pos_(?P<img>[pq])"),
    "encoder": re.compile(r"patch_embed_out_(?P<imgs>[pq]+)|enc_(?P<img>[pq])"),
    "decoder": re.compile(ORDER + r"_dec(?:_embed(?P<eb>[12])|(?P<branch>[12])_(?:(?P<block>\d+)|final_norm))"),
    "head_raw": re.compile(ORDER + r"_head(?P<branch>[12])_raw"),
    "dense": re.compile(r"(?P<b1>B_)?" + ORDER + r"_view(?P<view>[12])_(?P<field>pts3d_in_other_view|pts3d|conf"
                        r"|desc_conf|desc)(?:_s(?P<s>\d+))?"),
}
STAGED, BATCH1 = "staged", "batch-1 forward"
VIEW_FIELDS = {"1": ("pts3d", "conf", "desc", "desc_conf"), "2": ("pts3d_in_other_view", "conf", "desc", "desc_conf")}


@dataclass(frozen=True)
class KeySpec:
    """How one reference key is compared: stage, our tensor's name, subsampling, paths."""

    stage: str
    ours: str
    subsample: int = 1
    paths: tuple[str, ...] = (STAGED,)


@dataclass
class Comparison:
    case: str
    key: str
    path: str
    stage: str
    ok: bool
    detail: str


@dataclass
class CaseReport:
    name: str
    own: list[str] = field(default_factory=list)
    comparisons: list[Comparison] = field(default_factory=list)


def classify_key(key: str, dec_depth: int, subsample: int) -> KeySpec | str:
    """A :class:`KeySpec` for keys owned here, the owning test file for others, or
    ``"unknown: <why>"``."""
    for pattern, owner in OTHER_OWNERS:
        if pattern.fullmatch(key):
            return owner
    for stage, pattern in OWN_KEYS.items():
        m = pattern.fullmatch(key)
        if not m:
            continue
        g = m.groupdict()
        if stage == "decoder" and g["block"] is not None and not 1 <= int(g["block"]) <= dec_depth:
            return f"unknown: decoder block {g['block']} outside 1..{dec_depth}"
        if stage == "dense":
            if g["field"] not in VIEW_FIELDS[g["view"]]:
                return f"unknown: view{g['view']} has no field {g['field']}"
            s = int(g["s"]) if g["s"] else 1
            if s != subsample:
                return f"unknown: subsampling {s} but the case says dense_subsample={subsample}"
            name = f"{g['order']}_view{g['view']}_{g['field']}"
            return KeySpec(stage, name, s, (BATCH1,) if g["b1"] else (STAGED, BATCH1))
        return KeySpec(stage, key)
    return "unknown: no suite owns this key"


def _compare(ours: torch.Tensor, ref: np.ndarray, tol: float) -> tuple[bool, str]:
    ours = ours.detach().cpu().numpy()
    if ours.shape != ref.shape:
        return False, f"shape {ours.shape} != {ref.shape}"
    if ref.dtype.kind in "iub":
        bad = int((ours != ref).sum())
        return bad == 0, f"{bad} integer entries differ"
    err = float(np.abs(ours.astype(np.float64) - ref).max())
    scale = float(np.abs(ref).max())
    return err <= tol * scale, (f"max|diff| {err:.3g} vs limit {tol * scale:.3g} "
                                f"({err / max(scale, 1e-30):.2g} of max|ref|)")


# ---------------------------------------------------------------------- running the network
def _dense_names(order: str, branch: int, res: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for name, t in res.items():
        name = "pts3d_in_other_view" if (branch == 2 and name == "pts3d") else name
        out[f"{order}_view{branch}_{name}"] = t
    return out


def staged_outputs(model: MASt3R, img: dict, shape: dict) -> dict[str, torch.Tensor]:
    """Every intermediate under its reference name (``patch_<img>`` for single patch embeddings)."""
    out: dict[str, torch.Tensor] = {}
    L = model.config.dec_depth
    enc, pos = {}, {}
    if img["p"].shape == img["q"].shape:
        tokens, positions = model.encode(torch.cat([img["p"], img["q"]]), torch.cat([shape["p"], shape["q"]]))
        for r, name in enumerate("pq"):
            enc[name], pos[name] = tokens[r : r + 1], positions[r : r + 1]
        batches = [("pq", "qp")]
    else:
        for name in "pq":
            enc[name], pos[name] = model.encode(img[name], shape[name])
        batches = [("pq",), ("qp",)]
    for name in "pq":
        out[f"pos_{name}"], out[f"enc_{name}"] = pos[name], enc[name]
        out[f"patch_{name}"] = model.patch_embed(img[name])[0]
    for orders in batches:
        views = [[o[b] for o in orders] for b in (0, 1)]
        tok = [torch.cat([enc[v] for v in vs]) for vs in views]
        ps = [torch.cat([pos[v] for v in vs]) for vs in views]
        states = model.decoder_states(tok[0], ps[0], tok[1], ps[1])
        for b in (1, 2):
            lst = model.head_inputs(tok[b - 1], states[b - 1])
            raw = model.head_3d_raw(b, lst, img[views[b - 1][0]].shape[-2:])
            dense = model.activate(raw)
            for r, o in enumerate(orders):
                row = slice(r, r + 1)
                out[f"{o}_dec_embed{b}"] = states[b - 1][0][row]
                for i in range(1, L):
                    out[f"{o}_dec{b}_{i:02d}"] = lst[i][row]
                out[f"{o}_dec{b}_{L:02d}"] = states[b - 1][L][row]
                out[f"{o}_dec{b}_final_norm"] = lst[L][row]
                out[f"{o}_head{b}_raw"] = raw[row]
                out.update(_dense_names(o, b, {k: v[row] for k, v in dense.items()}))
    return out


def batch1_outputs(model: MASt3R, img: dict, shape: dict) -> dict[str, torch.Tensor]:
    """Dense outputs of one :meth:`MASt3R.forward` per order, batch size 1."""
    out = {}
    for o in ("pq", "qp"):
        res1, res2, *_ = model(img[o[0]], shape[o[0]], img[o[1]], shape[o[1]])
        out.update({f"{o}_view1_{k}": v for k, v in res1.items()})
        out.update({f"{o}_view2_{k}": v for k, v in res2.items()})
    return out


def _ours(outputs: dict[str, torch.Tensor], spec: KeySpec) -> torch.Tensor | None:
    if spec.ours.startswith("patch_embed_out_"):
        letters = spec.ours[len("patch_embed_out_"):]
        return torch.cat([outputs[f"patch_{c}"] for c in letters])
    t = outputs.get(spec.ours)
    if t is not None and spec.subsample > 1:
        t = t[:, :: spec.subsample, :: spec.subsample]
    return t


def run_case(model: MASt3R, reference, case: dict, tol: float) -> CaseReport:
    z = np.load(reference / case["npz"])
    report = CaseReport(case["name"])
    img = {k: torch.from_numpy(z[f"img_{k}"]) for k in "pq"}
    shape = {k: torch.from_numpy(z[f"true_shape_{k}"]) for k in "pq"}
    specs = {}
    for key in z.files:
        spec = classify_key(key, model.config.dec_depth, case.get("dense_subsample", 1))
        if isinstance(spec, KeySpec):
            specs[key] = spec
            report.own.append(key)
    with torch.no_grad():
        outputs = {STAGED: staged_outputs(model, img, shape), BATCH1: batch1_outputs(model, img, shape)}
    for key, spec in specs.items():
        ref = z[key]
        for path in spec.paths:
            ours = _ours(outputs[path], spec)
            if ours is None:
                report.comparisons.append(Comparison(case["name"], key, path, spec.stage, False, "not produced"))
                continue
            ok, detail = _compare(ours, ref, tol)
            report.comparisons.append(Comparison(case["name"], key, path, spec.stage, ok, detail))
    return report


# ---------------------------------------------------------------------- fixtures and tests
@pytest.fixture(scope="module")
def model(tiny_checkpoint) -> MASt3R:
    return load_model(tiny_checkpoint)


@pytest.fixture(scope="module")
def reports(manifest, reference, model, one_thread) -> dict[str, CaseReport]:
    tol = manifest["tolerance"]["dense_rel_to_max"]
    return {case["name"]: run_case(model, reference, case, tol) for case in manifest["cases"]}


def _check(reports: dict[str, CaseReport], stage: str, path: str | None = None) -> None:
    selected = [c for r in reports.values() for c in r.comparisons
                if c.stage == stage and (path is None or c.path == path)]
    if not selected:
        pytest.skip(f"no case of this reference set stores {stage} tensors")
    failed = [f"{c.case}:{c.key} [{c.path}]: {c.detail}" for c in selected if not c.ok]
    print(f"{stage}{f' ({path})' if path else ''}: {len(selected)} comparisons, {len(failed)} failed")
    assert not failed, f"{len(failed)} of {len(selected)} {stage} tensors differ:\n" + "\n".join(failed)


def test_every_key_has_an_owner(manifest, reference, tiny_checkpoint):
    """Each .npz key is compared here or by a named suite; an unknown key fails."""
    dec_depth = read_checkpoint(tiny_checkpoint)[1].dec_depth
    unknown = []
    for case in manifest["cases"]:
        for key in np.load(reference / case["npz"]).files:
            spec = classify_key(key, dec_depth, case.get("dense_subsample", 1))
            if isinstance(spec, str) and spec.startswith("unknown"):
                unknown.append(f"{case['name']}:{key} ({spec})")
    assert not unknown, "keys no suite compares:\n" + "\n".join(unknown)


def test_key_classification_rules():
    """The classifier itself: owners, derived block range, subsampling and field checks."""
    assert classify_key("pq_dec1_11", 12, 1) == KeySpec("decoder", "pq_dec1_11")
    assert classify_key("pq_dec1_11", 10, 1).startswith("unknown")
    assert classify_key("qp_view2_pts3d_in_other_view_s4", 10, 4) == KeySpec(
        "dense", "qp_view2_pts3d_in_other_view", 4, (STAGED, BATCH1))
    assert classify_key("B_pq_view1_desc", 10, 1).paths == (BATCH1,)
    assert classify_key("pq_view1_pts3d_in_other_view", 10, 1).startswith("unknown")
    assert classify_key("pq_view1_conf_s2", 10, 1).startswith("unknown")
    assert classify_key("map_pq_dg_head3_logits", 10, 1) == "tests/heads/test_dg_fidelity.py"
    assert classify_key("score_two_score_map_pq", 10, 1) == "tests/heads/test_dg_fidelity.py"
    assert classify_key("map_to_orig_p", 10, 1) == "tests/backbone/test_preprocess.py"
    assert classify_key("nn_frnn_xy1", 10, 1).endswith("test_matching_fidelity.py")
    assert classify_key("B_pq_dec1_final_norm", 10, 1).startswith("unknown")
    assert classify_key("pq_view3_conf", 10, 1).startswith("unknown")


@pytest.mark.slow
def test_positions_exact(reports):
    _check(reports, "positions")


@pytest.mark.slow
def test_patch_embedding_and_encoder(reports):
    _check(reports, "encoder")


@pytest.mark.slow
def test_decoder_states(reports):
    """``decoder_embed``, every block output of both branches and the final ``dec_norm``."""
    _check(reports, "decoder")


@pytest.mark.slow
def test_raw_head_tensors(reports):
    _check(reports, "head_raw")


@pytest.mark.slow
def test_dense_outputs_staged_batch(reports):
    """pts3d / conf / desc / desc_conf of both views and orders, both orders in one batch."""
    _check(reports, "dense", STAGED)


@pytest.mark.slow
def test_dense_outputs_batch1_forward(reports):
    """The same from :meth:`MASt3R.forward`, one ordered pair per call."""
    _check(reports, "dense", BATCH1)


@pytest.mark.slow
def test_every_owned_key_was_compared(reports, record_property):
    """Coverage: every key this suite owns was compared on each of its paths; counts are recorded."""
    for name, report in reports.items():
        done = {c.key for c in report.comparisons}
        assert set(report.own) == done, f"{name}: owned but not compared: {sorted(set(report.own) - done)}"
        assert report.own, f"{name}: the case holds no tensor of this suite"
        record_property(f"tensors_compared_{name}", len(report.comparisons))
        print(f"{name}: {len(report.own)} reference tensors, {len(report.comparisons)} comparisons")
