"""Fixtures of the command-line tests: the tiny reference network with its points in front of the cameras."""
from __future__ import annotations

import pytest
import torch

from backbone.checkpoint import load_model, read_checkpoint, save_checkpoint
from backbone.preprocess import load_image

SIZE = 224
"""Network size of the end-to-end runs."""


@pytest.fixture(scope="session")
def checkpoint(tiny_checkpoint, reference, manifest, tmp_path_factory):
    """The tiny reference weights (random) with the bias of the last 3D-head convolution shifted so that the
    predicted points lie in front of the cameras (99 % lie behind them otherwise, which no alignment can use);
    the classifier, descriptors and everything else are the reference weights."""
    model = load_model(tiny_checkpoint)
    im = load_image(reference / manifest["cases"][0]["p"], size=SIZE)
    with torch.no_grad():
        tok, pos = model.encode(im.img, torch.as_tensor(im.true_shape))
        lists = model.decode(tok, pos, tok, pos)
        for branch, head in ((1, model.downstream_head1), (2, model.downstream_head2)):
            raw = model.head_3d_raw(branch, lists[branch - 1], im.shape)[0, :3].mean((1, 2))
            head.dpt.head[4].bias[:3] += torch.tensor([0.0, 0.0, 1.5]) - raw  # points ~expm1(1.5) ahead
    path = tmp_path_factory.mktemp("ckpt") / "tiny_in_front.pth"
    save_checkpoint(path, model)
    assert read_checkpoint(path)[1] == model.config
    return path
