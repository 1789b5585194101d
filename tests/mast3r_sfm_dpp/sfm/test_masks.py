"""Masks: reading and placing them like their images, what they remove from the pairs, and a moving object."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.types import AlignedComponent, Reconstruction, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.sfm.align.cache import component_key
from mast3r_sfm_dpp.sfm.align.component import align_component
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.images import ImageFile
from mast3r_sfm_dpp.sfm.masks import (
    MASKED_CONF,
    check_masks,
    mask_artefact,
    mask_artefacts,
    mask_depth_confidence,
    network_mask,
)
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

BOX = (150, 100, 420, 300)
"""x0, y0, x1, y1 of the white box in the 640x480 test image (and the black box of its mask)."""


def box_image(path, size=(640, 480), box=BOX, value=255, background=0, mode="RGB"):
    a = np.full((size[1], size[0]), background, np.uint8)
    a[box[1]:box[3], box[0]:box[2]] = value
    Image.fromarray(a).convert(mode).save(path)
    return path


@pytest.mark.parametrize("frontend, size", [("loader", 512), ("loader", 224), ("sfm", 512)])
@pytest.mark.parametrize("mask_scale", [1.0, 0.5])
def test_network_mask_follows_the_crop_and_resize_of_its_image(tmp_path, frontend, size, mask_scale):
    # the image is white where the mask is black: the front-end's own output must agree with the mask
    image = box_image(tmp_path / "a.png", size=(640, 400))
    w, h = int(640 * mask_scale), int(400 * mask_scale)
    mask = box_image(tmp_path / "a.png.png", size=(w, h), box=tuple(int(v * mask_scale) for v in BOX), value=0,
                     background=255, mode="L")
    im = PreprocessConfig(frontend=frontend, size=size).load(image)
    net = network_mask(mask, im.to_orig, im.orig_size, im.shape[::-1])
    grey = im.rgb[..., 0].astype(int)
    assert net.shape == im.shape
    assert (~net).sum() > 0.1 * net.size
    sure = (grey < 20) | (grey > 235)  # away from the resampled edge
    assert np.array_equal(net[sure], grey[sure] < 128)


def test_check_masks_finds_full_names_and_stems_and_reports_bad_files(tmp_path):
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir(), masks.mkdir()
    files = [ImageFile(images, n) for n in ("a.jpg", "b.jpg", "c.jpg")]
    for f in files:
        box_image(f.path)
    box_image(masks / "a.jpg.png", value=0, background=255, mode="L")
    box_image(masks / "b.png", size=(320, 240), value=0, background=255, mode="L")  # stem, half size
    found = check_masks(masks, files)
    assert sorted(found) == ["a.jpg", "b.jpg"] and found["b.jpg"].path.name == "b.png"
    assert len(found["a.jpg"].sha256) == 64 and found["a.jpg"].sha256 != found["b.jpg"].sha256

    box_image(masks / "c.jpg.png", size=(300, 300), mode="L")  # other aspect ratio
    with pytest.raises(UserError, match=r"c\.jpg\.png.*300x300.*640x480"):
        check_masks(masks, files)
    (masks / "c.jpg.png").write_bytes(b"not a png")
    with pytest.raises(UserError, match=r"c\.jpg\.png: cannot read mask"):
        check_masks(masks, files)
    with pytest.raises(UserError, match="mask folder not found"):
        check_masks(tmp_path / "nope", files)
    with pytest.raises(UserError, match="no mask for any"):
        check_masks(images, files)


def test_mask_artefact_drops_matches_and_lowers_confidence_only_where_masked():
    scene = make_scene(SyntheticConfig(n_images=3, width=128, height=96))
    art = scene.artefacts[0]
    t = int(np.median(art.geometry["xy_i"][:, 0]))  # half of the matches lie left of column t
    keep_i = np.ones((96, 128), bool)
    keep_i[:, :t] = False  # left band of image i
    out = mask_artefact(art, keep_i, None)
    g, m = art.geometry, out.geometry
    inside = g["xy_i"][:, 0] < t
    assert inside.any() and (~inside).any()
    assert np.array_equal(m["xy_i"], g["xy_i"][~inside]) and np.array_equal(m["xy_j"], g["xy_j"][~inside])
    assert np.array_equal(m["match_conf"], g["match_conf"][~inside])
    assert (m["conf_ii"][:, :t] == MASKED_CONF).all() and np.array_equal(m["conf_ii"][:, t:], g["conf_ii"][:, t:])
    s = art.partner_stride
    masked_cols = (np.arange(m["conf_ij"].shape[1]) * s + s // 2) < t
    assert (m["conf_ij"][:, masked_cols] == MASKED_CONF).all()
    assert np.array_equal(m["conf_ij"][:, ~masked_cols], g["conf_ij"][:, ~masked_cols])
    assert np.array_equal(m["conf_jj"], g["conf_jj"]) and np.array_equal(m["conf_ji"], g["conf_ji"])
    assert art.geometry["conf_ii"].min() >= 1 and g is art.geometry  # the input is untouched
    # the other orientation gives the same pair
    swapped = mask_artefact(art.swapped(), None, keep_i).swapped()
    assert np.array_equal(swapped.geometry["xy_i"], m["xy_i"])


def test_masked_pixels_have_no_dense_confidence():
    keep = np.ones((4, 5), bool)
    keep[1:3, 2:] = False
    im = RegisteredImage(name="a", cam2world=np.eye(4), K=np.eye(3), size=(5, 4), depth=np.ones((4, 5), np.float32),
                         depth_conf=np.full((4, 5), 3.0, np.float32))
    comp = AlignedComponent(images=[im], sparse=SparsePoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), []),
                            edges=[], stats={})
    mask_depth_confidence(Reconstruction([comp], {}), {"a": ImageMeta("a", (5, 4), mask=keep)})
    assert np.array_equal(im.depth_conf, np.where(keep, 3.0, 0.0))


def test_masks_enter_the_alignment_cache_key():
    scene = make_scene(SyntheticConfig(n_images=3, width=128, height=96))
    cfg = AlignConfig()

    def key(rows: int) -> str:
        keep = np.ones((96, 128), bool)
        keep[:rows] = False
        metas = {n: replace(m, mask=keep) for n, m in scene.images.items()}
        return component_key(mask_artefacts(scene.artefacts, metas), metas, cfg)

    plain = component_key(scene.artefacts, scene.images, cfg)
    assert key(0) != plain  # an all-keep mask changes no pair, but is recorded
    assert len({plain, key(0), key(10), key(20)}) == 4 and key(10) == key(10)


@pytest.mark.slow
def test_a_mask_over_a_moving_object_restores_the_poses():
    # an object that moves with the camera (same pixels in every frame) gives many consistent but wrong
    # matches in the top-left corner of every image; they fold the alignment unless masked
    w, h = 128, 96
    scene = make_scene(SyntheticConfig(n_images=5, width=w, height=h, preset="mild", graph="complete"))
    ys, xs = np.mgrid[0:48:2, 0:64:2]
    obj = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.int32)

    def with_object(art):
        g = dict(art.geometry)
        g["xy_i"], g["xy_j"] = np.concatenate([g["xy_i"], obj]), np.concatenate([g["xy_j"], obj])
        g["match_conf"] = np.concatenate([g["match_conf"], np.full(len(obj), 5.0, np.float32)])
        return replace(art, geometry=g)

    moving = [with_object(a) for a in scene.artefacts]
    keep = np.ones((h, w), bool)
    keep[:48, :64] = False
    metas = {n: replace(m, mask=keep) for n, m in scene.images.items()}
    cfg = AlignConfig(num_threads=1, level="coarse", niter1=200)
    errors = {}
    for label, arts, images in (("clean", scene.artefacts, scene.images), ("moving", moving, scene.images),
                                ("masked", mask_artefacts(moving, metas), metas)):
        errors[label] = scene.evaluate(align_component(arts, images, cfg, progress=False))
    assert errors["clean"]["ate_rel"] < 0.05
    assert errors["moving"]["ate_rel"] > 0.3 and errors["moving"]["rre_max"] > 20
    # back to normal: the mask also removes the true matches of that corner, hence the margin
    assert errors["masked"]["ate_rel"] < 0.08 and errors["masked"]["rre_max"] < 3
