"""``run ... --intrinsics cameras.txt`` and ``align OUT --poses images.txt`` from the CLI (synthetic artefacts, see
``tests/mast3r_sfm_dpp/conftest.py``): the files are recorded in ``config.json`` and the reported cameras keep the
given intrinsics; bad files stop the run before the output folder exists."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=3, width=96, height=64, span_deg=40, graph="complete", seed=5))


def _cameras_txt(scene, path) -> dict[str, np.ndarray]:
    """One PINHOLE camera per image (the true ones at the photos' 192x128, COLMAP corner convention); returns
    name -> K_orig in the pixel-centre convention."""
    lines, out = [], {}
    for i, name in enumerate(scene.names):
        K = scene.images[name].to_orig @ scene.K[i]
        fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))
        lines.append(f"{i + 1} PINHOLE 192 128 {fx!r} {fy!r} {cx!r} {cy!r}\n")
        out[name] = K
    path.write_text("".join(lines))
    return out


def _images_txt(scene, path) -> None:
    from mast3r_sfm_dpp.core.geometry import rotmat_to_qvec

    lines = []
    for i, name in enumerate(scene.names):
        w2c = np.linalg.inv(scene.cam2world[i])
        q, t = rotmat_to_qvec(w2c[:3, :3]), w2c[:3, 3]
        lines.append(f"{i + 1} {' '.join(repr(float(v)) for v in (*q, *t))} {i + 1} {name}\n\n")
    path.write_text("".join(lines))


@pytest.mark.slow
def test_run_with_known_intrinsics_records_them_and_keeps_them(scene, tmp_path, prepared_run):
    prep = prepared_run(scene, tmp_path)
    cams = tmp_path / "model" / "cameras.txt"
    cams.parent.mkdir()
    given = _cameras_txt(scene, cams)
    _images_txt(scene, cams.parent / "images.txt")  # beside cameras.txt: each image's camera id
    assert main([*prep.args, "-q", "--intrinsics", str(cams)]) == 0
    layout = OutputLayout(prep.out)
    saved = json.loads(layout.config.read_text())
    assert saved["config"]["intrinsics"] == str(cams.resolve()) and saved["config"]["align"]["known_intrinsics"]
    assert saved["known_cameras"]["intrinsics"] == {"path": str(cams.resolve()), "sha256": file_sha256(cams)}
    assert saved["config"]["poses"] is None and saved["config"]["align"]["known_poses"] == "none"
    (comp,) = layout.components()
    reported = {c["name"]: c for c in json.loads(comp.cameras_json.read_text())["images"]}
    assert set(reported) == set(scene.names)
    for i, name in enumerate(scene.names):
        np.testing.assert_allclose(reported[name]["K"], scene.K[i], atol=1e-9)
        np.testing.assert_allclose(reported[name]["K_orig"], given[name], atol=1e-9)

    # align OUT reuses the recorded file; --poses adds known poses, held 'fixed' by default
    poses = tmp_path / "poses.txt"
    _images_txt(scene, poses)
    assert main(["align", str(prep.out), "-q", "--poses", str(poses), "--level", "refine", "--no-viewer",
                 "--no-depth-maps"]) == 0  # refine: the bundle adjustment holds the poses
    saved = json.loads(layout.config.read_text())
    assert saved["config"]["intrinsics"] == str(cams.resolve())
    assert saved["config"]["poses"] == str(poses.resolve()) and saved["config"]["align"]["known_poses"] == "fixed"
    assert saved["config"]["align"]["fine_solver"] == "ba"  # the solver that uses known poses
    assert saved["known_cameras"]["poses"]["sha256"] == file_sha256(poses)
    (comp,) = layout.components()
    reported = {c["name"]: c for c in json.loads(comp.cameras_json.read_text())["images"]}
    for i, name in enumerate(scene.names):
        np.testing.assert_allclose(reported[name]["K"], scene.K[i], atol=1e-9)
        np.testing.assert_allclose(reported[name]["cam2world"], scene.cam2world[i], atol=1e-6)  # fixed: as given

    # --intrinsics none: estimated again
    assert main(["align", str(prep.out), "-q", "--intrinsics", "none", "--poses", "none", "--no-viewer",
                 "--no-depth-maps"]) == 0
    saved = json.loads(layout.config.read_text())
    assert saved["config"]["intrinsics"] is None and not saved["config"]["align"]["known_intrinsics"]
    assert saved["config"]["align"]["known_poses"] == "none" and saved["known_cameras"] == {}


@pytest.mark.slow
def test_bad_known_cameras_stop_the_run_before_the_output_folder_exists(scene, tmp_path, prepared_run, capsys):
    prep = prepared_run(scene, tmp_path, out=tmp_path / "elsewhere")  # photos and pairs; OUT not created
    out = tmp_path / "out"
    args = [a if a != str(prep.out) else str(out) for a in prep.args]
    cams = tmp_path / "K.json"
    cams.write_text(json.dumps({scene.names[0]: np.eye(3).tolist()}))
    assert main([*args, "-q", "--intrinsics", str(cams)]) == 2
    err = capsys.readouterr().err
    assert f"{cams}: no intrinsics for 2 of 3 input image(s): {scene.names[1]}, {scene.names[2]}" in err
    bad = tmp_path / "cameras.txt"
    bad.write_text("1 PINHOLE 192 128 100 100 96 64\n2 KANNALA 192 128 1\n")
    assert main([*args, "-q", "--intrinsics", str(bad)]) == 2
    assert f"{bad}:2: camera 2: unknown camera model 'KANNALA'" in capsys.readouterr().err
    assert not out.exists()
