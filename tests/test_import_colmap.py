"""`gridnerf import colmap DIR --out FILE` through the real CLI entry: the transforms.json it writes loads to
the cameras, images and box of the COLMAP folder itself; bad inputs are one line, exit 2, nothing written."""
from __future__ import annotations

import json
import os
import struct

import numpy as np
import pytest
import torch

from gridnerf.data import load_dataset
from helpers import assert_error, gridnerf, snapshot
from test_captures import colmap_capture

pytestmark = pytest.mark.usefixtures("one_cli_thread")


def assert_same_scene(a, b):
    """Two SceneData with equal cameras (poses, intrinsics, lens), images and box."""
    assert torch.equal(a.aabb, b.aabb)
    for x, y in ((a.train, b.train), (a.test, b.test)):
        assert len(x) == len(y) and torch.equal(x.images, y.images)
        cx, cy = x.cameras, y.cameras
        assert torch.equal(cx.c2w, cy.c2w) and torch.equal(cx.intrinsics, cy.intrinsics)
        assert (cx.width, cx.height, cx.distortion) == (cy.width, cy.height, cy.distortion)
        assert (cx.distortion_coeffs is None) == (cy.distortion_coeffs is None)
        if cx.distortion_coeffs is not None:
            assert torch.equal(cx.distortion_coeffs, cy.distortion_coeffs)
        assert [n.rsplit("/", 1)[-1] for n in x.names] == [n.rsplit("/", 1)[-1] for n in y.names]


def test_import_loads_like_the_colmap_folder(tmp_path):
    cap = colmap_capture(tmp_path / "cap")
    direct = load_dataset(cap)
    rc, out, err = gridnerf("import", "colmap", cap, "--out", cap / "transforms.json")
    assert rc == 0, err
    assert out.strip().splitlines() == [f"wrote {cap / 'transforms.json'}: 9 views, 1 camera (OPENCV 12x9), 200 points "
                                        f"(from {cap / 'sparse/0'})"]
    meta = json.loads((cap / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and meta["frames"][0]["file_path"] == "images/img_00.png"
    assert np.allclose(meta["aabb"], direct.aabb.numpy(), atol=1e-6)
    assert_same_scene(load_dataset(cap / "transforms.json"), direct)
    assert_same_scene(load_dataset(cap), direct)  # the folder now holds transforms.json: read that way too

    # elsewhere, from the model folder itself: the photographs through a relative link beside the file
    rc, out, err = gridnerf("import", "colmap", cap / "sparse/0", "--out", tmp_path / "new/dir/transforms.json")
    assert rc == 0, err
    link = tmp_path / "new/dir/images"
    assert link.is_symlink() and os.readlink(link) == "../../cap/images" and f"{link} links to" in out
    moved = load_dataset(tmp_path / "new/dir")
    assert_same_scene(moved, direct)
    assert moved.train.names[0] == "images/img_01.png"


def test_import_text_model_with_images_elsewhere(tmp_path):
    """A .txt model, --images naming the photographs, two cameras (intrinsics per frame)."""
    from gridnerf.data.colmap import ColmapCamera, read_images, write_cameras, write_images

    cap = colmap_capture(tmp_path / "cap", model="PINHOLE", params=(9.0, 8.5, 6.25, 4.5), points=False)
    model = cap / "sparse/0"
    images = read_images(model / "images.bin")
    for iid in list(images)[::2]:
        images[iid].camera_id = 2
    write_cameras(model / "cameras.txt", {1: ColmapCamera(1, "PINHOLE", 12, 9, np.array([9.0, 8.5, 6.25, 4.5])),
                                          2: ColmapCamera(2, "SIMPLE_PINHOLE", 12, 9, np.array([10.0, 6.0, 4.5]))})
    write_images(model / "images.txt", images)
    for f in ("cameras.bin", "images.bin"):
        (model / f).unlink()
    (cap / "images").rename(tmp_path / "photos")
    rc, out, err = gridnerf("import", "colmap", cap, "--images", tmp_path / "photos", "--out", cap / "t.json")
    assert rc == 0, err
    assert "2 cameras (PINHOLE 12x9, SIMPLE_PINHOLE 12x9), no points3D" in out
    scene = load_dataset(cap / "t.json")
    intr = torch.cat([scene.train.cameras.intrinsics, scene.test.cameras.intrinsics])
    assert sorted({tuple(r) for r in intr.tolist()}) == [(9.0, 8.5, 6.25, 4.5), (10.0, 10.0, 6.0, 4.5)]
    assert (scene.aabb[0] < -4).all() and (scene.aabb[1] > 4).all()  # the box of the cameras (no points)


def _bad(tmp_path, case):
    cap = colmap_capture(tmp_path / "cap")
    if case == "missing_image":
        (cap / "images/img_04.png").unlink()
        return cap, ["img_04.png", "1 image(s)", "not found"]
    if case == "unknown_model_id":
        path = cap / "sparse/0/cameras.bin"
        raw = bytearray(path.read_bytes())
        struct.pack_into("<i", raw, 12, 99)  # camera 1's model id
        path.write_bytes(bytes(raw))
        return cap, ["cameras.bin", "unsupported camera model id 99 (unknown)"]
    if case == "truncated_cameras":
        path = cap / "sparse/0/cameras.bin"
        path.write_bytes(path.read_bytes()[:-12])
        return cap, ["cameras.bin", "truncated"]
    if case == "no_model":
        (tmp_path / "nomodel/images").mkdir(parents=True)
        return tmp_path / "nomodel", ["nomodel", "no COLMAP model"]
    if case == "no_images":
        (cap / "images").rename(cap / "photos")
        return cap, ["images folder not found", "--images"]
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["missing_image", "unknown_model_id", "truncated_cameras", "no_model", "no_images"])
@pytest.mark.parametrize("where", ["beside", "elsewhere"])
def test_bad_inputs_write_nothing(tmp_path, case, where):
    folder, needles = _bad(tmp_path, case)
    out = folder / "transforms.json" if where == "beside" else tmp_path / "new/transforms.json"
    before = snapshot(tmp_path)
    assert_error(gridnerf("import", "colmap", folder, "--out", out), *needles)
    assert not out.exists() and not (tmp_path / "new").exists() and snapshot(tmp_path) == before


def test_existing_out_needs_force(tmp_path):
    cap = colmap_capture(tmp_path / "cap")
    (tmp_path / "o").mkdir()
    out = tmp_path / "o/transforms.json"
    out.write_text("mine")
    assert_error(gridnerf("import", "colmap", cap, "--out", out), str(out), "exists", "--force")
    assert out.read_text() == "mine" and not (tmp_path / "o/images").exists()
    assert_error(gridnerf("import", "colmap", cap, "--out", tmp_path / "o"), "is a folder")
    (tmp_path / "o/images").mkdir()  # a real folder where the link would go: never replaced
    assert_error(gridnerf("import", "colmap", cap, "--out", out, "--force"), "o/images", "exists and is not")
    assert out.read_text() == "mine"
    (tmp_path / "o/images").rmdir()
    (tmp_path / "o/images").symlink_to("elsewhere")  # a link of an earlier import: --force moves it
    rc, _, err = gridnerf("import", "colmap", cap, "--out", out, "--force")
    assert rc == 0, err
    assert os.readlink(tmp_path / "o/images") == "../cap/images" and len(load_dataset(out).train) == 7


@pytest.mark.parametrize("box, needle", [([[0, 0, 0], [1, 1]], "'aabb' must be"), ([[0, 2, 0], [1, 1, 1]], "min < max"),
                                         ([[0, 0, 0], [1, "x", 1]], "finite number")])
def test_bad_aabb_key_is_one_line(tmp_path, box, needle):
    from gridnerf.errors import DataError

    cap = colmap_capture(tmp_path / "cap")
    assert gridnerf("import", "colmap", cap, "--out", cap / "transforms.json")[0] == 0
    meta = json.loads((cap / "transforms.json").read_text())
    (cap / "transforms.json").write_text(json.dumps({**meta, "aabb": box}))
    with pytest.raises(DataError) as e:
        load_dataset(cap)
    assert "transforms.json" in str(e.value) and needle in str(e.value) and "\n" not in str(e.value)
