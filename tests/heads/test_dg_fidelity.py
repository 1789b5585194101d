"""Doppelgangers++ heads and vote rules against the official outputs of the reference set.

Driven by ``manifest.json``: every DG key of every case (token sequences, pooled vectors, logits,
softmaxes of head3/head4 for both orders, batch-1 and SfM-front-end logits, 2-score and 4-score
results with their vote branches) is compared; logits and scores within the manifest's absolute
tolerance, token tensors with the dense relative-to-max rule.
"""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from backbone.checkpoint import load_model, read_checkpoint
from heads.doppelganger import DoppelgangerHead
from heads.vote import four_score_vote, softmax_probs, two_score_vote

DG_KEY = re.compile(r".*(head3|head4|dg_).*|score_.*")


@pytest.fixture(scope="module")
def state_dict(tiny_checkpoint):
    return read_checkpoint(tiny_checkpoint)[0]


@pytest.fixture(scope="module")
def config(tiny_checkpoint):
    return read_checkpoint(tiny_checkpoint)[1]


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


def _head(state_dict, config, name: str) -> DoppelgangerHead:
    head = DoppelgangerHead(config.dec_embed_dim, config.dec_depth, config.enc_embed_dim)
    prefix = f"{name}."
    head.load_state_dict({k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}, strict=True)
    return head.eval()


def _close_rel(ours, ref, tol, key):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"{key}: shape {ours.shape} != {ref.shape}"
    err = np.abs(ours - ref).max()
    assert err <= tol * np.abs(ref).max(), f"{key}: max|diff| {err:.3g} > {tol} * max|ref| {np.abs(ref).max():.3g}"


def _close_abs(ours, ref, tol, key):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"{key}: shape {ours.shape} != {ref.shape}"
    err = np.abs(ours - ref).max()
    assert err <= tol, f"{key}: max|diff| {err:.3g} > {tol}"


def _branch_expectations(reference, case) -> dict:
    """Vote branches/counts published in results.json for this case (keyed like the npz score keys)."""
    path = reference / "results.json"
    if not path.is_file():
        return {}
    results = json.loads(path.read_text())
    for key in (f"scores_{case['name']}", f"scores_{case['size']}"):
        if key in results:
            return results[key]
    return {}


def test_every_dg_key_is_compared(manifest, reference):
    """The keys this file claims are exactly the DG keys of each case (none silently ignored)."""
    handled = re.compile(
        r"(pq|qp)_head[34]_(tok_in|tok_out|pooled)|(B_|map_)?(pq|qp)_dg_head[34]_(logits|softmax)"
        r"|score_four_score|score_two_score_(B_|map_)?(pq|qp)"
    )
    for case in manifest["cases"]:
        keys = [k for k in np.load(reference / case["npz"]).files if DG_KEY.fullmatch(k)]
        unknown = [k for k in keys if not handled.fullmatch(k)]
        assert not unknown, f"{case['name']}: DG keys this suite does not understand: {unknown}"


@pytest.mark.slow
def test_head_alone_on_stored_decoder_tokens(manifest, reference, state_dict, config):
    """head3/head4 fed the official per-block decoder tokens reproduce sequences, pooled vectors, logits."""
    tol = manifest["tolerance"]
    compared = 0
    for case in manifest["cases"]:
        z = np.load(reference / case["npz"])
        for order in ("pq", "qp"):
            for branch, name in ((1, "head3"), (2, "head4")):
                if f"{order}_{name}_tok_in" not in z.files:
                    continue
                own = "p" if (order == "pq") == (branch == 1) else "q"
                blocks = [f"{order}_dec{branch}_{i:02d}" for i in range(1, config.dec_depth)]
                if not all(b in z.files for b in blocks):
                    continue
                tokens = [torch.from_numpy(z[f"enc_{own}"])] + [torch.from_numpy(z[b]) for b in blocks]
                tokens.append(torch.from_numpy(z[f"{order}_dec{branch}_final_norm"]))
                head = _head(state_dict, config, name)
                with torch.no_grad():
                    seq = head.token_sequence(tokens)
                    out = head.transformer_encoder(seq)
                    pooled = out.amax(1)
                    logits = head.proj(pooled)
                produced = {f"{order}_{name}_tok_in": (seq, "rel"), f"{order}_{name}_tok_out": (out, "rel"),
                            f"{order}_{name}_pooled": (pooled, "rel"), f"{order}_dg_{name}_logits": (logits, "abs")}
                for key, (ours, kind) in produced.items():
                    if key not in z.files:  # a reference set may store any subset of these
                        continue
                    if kind == "rel":
                        _close_rel(ours, z[key], tol["dense_rel_to_max"], f"{case['name']}:{key}")
                    else:
                        _close_abs(ours, z[key], tol["logits_scores_abs"], f"{case['name']}:{key}")
                    compared += 1
    print(f"head-alone tensors compared: {compared}")
    if compared == 0:
        pytest.skip("no case stores per-block decoder tokens")


def test_vote_rules_on_reference_softmaxes(manifest, reference):
    """2-score and 4-score rules applied to the official softmaxes give the official scores and branches."""
    tol = manifest["tolerance"]["logits_scores_abs"]
    for case in manifest["cases"]:
        z = np.load(reference / case["npz"])
        expected = _branch_expectations(reference, case)
        sm = {o: {h: z[f"{o}_dg_{h}_softmax"][0] for h in ("head3", "head4")} for o in ("pq", "qp")}
        np.testing.assert_allclose(softmax_probs(z["pq_dg_head3_logits"])[0], sm["pq"]["head3"], atol=1e-6)
        results = {
            "four_score": four_score_vote(sm["pq"]["head3"], sm["pq"]["head4"], sm["qp"]["head3"], sm["qp"]["head4"]),
            "two_score_pq": two_score_vote(sm["pq"]["head3"], sm["pq"]["head4"]),
            "two_score_qp": two_score_vote(sm["qp"]["head3"], sm["qp"]["head4"]),
        }
        for prefix in ("B_", "map_"):
            for o in ("pq", "qp"):
                if f"{prefix}{o}_dg_head3_logits" in z.files:
                    results[f"two_score_{prefix}{o}"] = two_score_vote(
                        *(softmax_probs(z[f"{prefix}{o}_dg_{h}_logits"])[0] for h in ("head3", "head4")))
        for name, res in results.items():
            if f"score_{name}" in z.files:
                _close_abs(res.score, z[f"score_{name}"], tol, f"{case['name']}:score_{name}")
            if name in expected:
                exp = expected[name]
                got = (res.branch, res.votes_pos, res.votes_neg)
                assert got == (exp["branch"], exp["votes_pos"], exp["votes_neg"]), name


@pytest.mark.slow
def test_network_dg_outputs(manifest, reference, model):
    """Full network: pooled vectors, logits, softmaxes (both orders, batch of 2), batch-1 logits,
    SfM front-end logits, and every stored score with its branch."""
    from backbone.preprocess import load_image_sfm

    tol = manifest["tolerance"]
    compared = 0
    for case in manifest["cases"]:
        z = np.load(reference / case["npz"])
        expected = _branch_expectations(reference, case)
        img = {k: torch.from_numpy(z[f"img_{k}"]) for k in "pq"}
        shape = {k: torch.from_numpy(z[f"true_shape_{k}"]) for k in "pq"}
        with torch.no_grad():
            if img["p"].shape == img["q"].shape:
                a = torch.cat([img["p"], img["q"]]), torch.cat([shape["p"], shape["q"]])
                b = torch.cat([img["q"], img["p"]]), torch.cat([shape["q"], shape["p"]])
                tok1, pos1 = model.encode(*a)
                tok2, pos2 = model.encode(*b)
                l1, l2 = model.decode(tok1, pos1, tok2, pos2)
                pooled3 = model.head3.pooled(model.head3.token_sequence(l1))
                pooled4 = model.head4.pooled(model.head4.token_sequence(l2))
                lg3, lg4 = model.classify(l1, l2)
                rows = {"pq": 0, "qp": 1}
            else:
                rows = None
        if rows is not None:
            for o, r in rows.items():
                for name, pooled, logits in (("head3", pooled3, lg3), ("head4", pooled4, lg4)):
                    _close_rel(pooled[r:r + 1], z[f"{o}_{name}_pooled"], tol["dense_rel_to_max"], f"{o}_{name}_pooled")
                    _close_abs(logits[r:r + 1], z[f"{o}_dg_{name}_logits"], tol["logits_scores_abs"],
                               f"{o}_dg_{name}_logits")
                    _close_abs(softmax_probs(logits[r:r + 1]), z[f"{o}_dg_{name}_softmax"], tol["logits_scores_abs"],
                               f"{o}_dg_{name}_softmax")
                    compared += 3
        # batch-1 single-order forwards (what the MASt3R-SfM integration does)
        single = {}
        for o in ("pq", "qp"):
            v1, v2 = o[0], o[1]
            with torch.no_grad():
                t1, p1 = model.encode(img[v1], shape[v1])
                t2, p2 = model.encode(img[v2], shape[v2])
                single[o] = model.classify(*model.decode(t1, p1, t2, p2))
            for name, lg in zip(("head3", "head4"), single[o]):
                if f"B_{o}_dg_{name}_logits" in z.files:
                    _close_abs(lg, z[f"B_{o}_dg_{name}_logits"], tol["logits_scores_abs"], f"B_{o}_dg_{name}_logits")
                    compared += 1
        sm = {o: [softmax_probs(lg)[0] for lg in single[o]] for o in single}
        scores = {"four_score": four_score_vote(*sm["pq"], *sm["qp"]),
                  "two_score_pq": two_score_vote(*sm["pq"]), "two_score_qp": two_score_vote(*sm["qp"]),
                  "two_score_B_pq": two_score_vote(*sm["pq"]), "two_score_B_qp": two_score_vote(*sm["qp"])}
        # SfM front-end (map_ keys): preprocess the raw images ourselves
        if "map_pq_dg_head3_logits" in z.files:
            ims = {k: load_image_sfm(reference / case[k], size=case["size"]) for k in "pq"}
            with torch.no_grad():
                t1, p1 = model.encode(ims["p"].img, torch.as_tensor(ims["p"].true_shape))
                t2, p2 = model.encode(ims["q"].img, torch.as_tensor(ims["q"].true_shape))
                lgm = model.classify(*model.decode(t1, p1, t2, p2))
            for name, lg in zip(("head3", "head4"), lgm):
                _close_abs(lg, z[f"map_pq_dg_{name}_logits"], tol["logits_scores_abs"], f"map_pq_dg_{name}_logits")
                compared += 1
            scores["two_score_map_pq"] = two_score_vote(*(softmax_probs(lg)[0] for lg in lgm))
        for name, res in scores.items():
            if f"score_{name}" in z.files:
                _close_abs(res.score, z[f"score_{name}"], tol["logits_scores_abs"], f"{case['name']}:score_{name}")
                compared += 1
            if name in expected:
                exp = expected[name]
                got = (res.branch, res.votes_pos, res.votes_neg)
                assert got == (exp["branch"], exp["votes_pos"], exp["votes_neg"]), name
    print(f"network DG tensors compared: {compared}")
