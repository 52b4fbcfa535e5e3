"""COLMAP model files (binary and text): round trips, byte layout, the fern model, bad files, and the
conversion to a nerfstudio transforms.json dict."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from gridnerf.data import load_nerfstudio
from gridnerf.data.colmap import (CAMERA_MODELS, SUPPORTED_MODELS, ColmapCamera, ColmapImage, ColmapPoints,
                                  colmap_to_transforms, qvec_to_rotmat, read_cameras, read_images, read_points3d,
                                  write_cameras, write_images, write_points3d)
from gridnerf.distortion import coeffs_from_transforms, project_distorted
from gridnerf.errors import DataError
from gridnerf.rays import project

FERN = Path("/work/shared/data/fern/sparse/0")
PARAMS = {  # realistic parameters of a 4032 x 3024 phone camera, one set per model
    "SIMPLE_PINHOLE": [3260.5, 2016.0, 1512.0],
    "PINHOLE": [3260.5, 3258.25, 2011.5, 1515.75],
    "SIMPLE_RADIAL": [3260.5, 2016.0, 1512.0, 0.0197],
    "RADIAL": [3260.5, 2016.0, 1512.0, 0.021, -0.043],
    "OPENCV": [3260.5, 3258.25, 2011.5, 1515.75, -0.12, 0.08, 1e-3, -5e-4],
    "OPENCV_FISHEYE": [1300.25, 1299.5, 2016.5, 1511.5, 0.05, -0.01, 0.003, -0.0005],
}


def all_cameras() -> dict[int, ColmapCamera]:
    return {i + 1: ColmapCamera(i + 1, m, 4032, 3024, np.array(PARAMS[m])) for i, m in enumerate(SUPPORTED_MODELS)}


def random_images(rng, n: int = 4, n_cams: int = 6) -> dict[int, ColmapImage]:
    out = {}
    for i in range(n):
        k = 0 if i == 1 else int(rng.integers(1, 9))  # one image without keypoints
        q = rng.normal(size=4)
        ids = rng.integers(-1, 50, size=k).astype(np.int64)
        ids[:1] = -1
        out[10 + i] = ColmapImage(10 + i, q / np.linalg.norm(q), rng.normal(size=3) * 3, 1 + i % n_cams,
                                  f"sub dir/IMG {i:04d}.JPG", rng.uniform(0, 4000, (k, 2)), ids)
    return out


def random_points(rng, n: int = 5) -> ColmapPoints:
    lengths = np.array([2, 0, 5, 1, 3][:n], np.int64)
    tracks = np.stack([rng.integers(1, 20, lengths.sum()), rng.integers(0, 9000, lengths.sum())], 1).astype(np.int32)
    return ColmapPoints(np.arange(n, dtype=np.int64) * 7 + 3, rng.normal(size=(n, 3)) * 10,
                        rng.integers(0, 256, (n, 3)).astype(np.uint8), rng.uniform(0.1, 2, n), lengths, tracks)


def assert_images_equal(a: dict, b: dict):
    assert list(a) == list(b)
    for iid in a:
        x, y = a[iid], b[iid]
        assert (x.image_id, x.camera_id, x.name) == (y.image_id, y.camera_id, y.name)
        for f in ("qvec", "tvec", "xys", "point3d_ids"):
            assert np.array_equal(getattr(x, f), getattr(y, f)), f
        assert x.point3d_ids.dtype == np.int64 and x.xys.shape == (len(x.point3d_ids), 2)


def assert_points_equal(a: ColmapPoints, b: ColmapPoints):
    for f in ("ids", "xyz", "rgb", "error", "track_lengths", "tracks"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
        assert getattr(a, f).dtype == getattr(b, f).dtype, f


@pytest.mark.parametrize("ext", [".bin", ".txt"])
def test_round_trip_every_model(tmp_path, ext):
    rng = np.random.default_rng(0)
    cams, images, points = all_cameras(), random_images(rng), random_points(rng)
    write_cameras(tmp_path / f"cameras{ext}", cams)
    write_images(tmp_path / f"images{ext}", images)
    write_points3d(tmp_path / f"points3D{ext}", points)
    back = read_cameras(tmp_path / f"cameras{ext}")
    assert list(back) == list(cams)
    for cid, c in cams.items():
        r = back[cid]
        assert (r.camera_id, r.model, r.width, r.height) == (cid, c.model, 4032, 3024)
        assert r.params.dtype == np.float64 and np.array_equal(r.params, c.params)
    assert_images_equal(read_images(tmp_path / f"images{ext}"), images)
    pts = read_points3d(tmp_path / f"points3D{ext}")
    assert_points_equal(pts, points)
    assert pts.track(2).tolist() == points.tracks[2:7].tolist() and len(pts.track(1)) == 0


def test_binary_layout_written_by_hand(tmp_path):
    """The documented byte layout, packed here without our writer."""
    cam = struct.pack("<Q", 1) + struct.pack("<iiQQ", 7, 4, 640, 480) + struct.pack("<8d", *PARAMS["OPENCV"])
    (tmp_path / "cameras.bin").write_bytes(cam)
    c = read_cameras(tmp_path / "cameras.bin")[7]
    assert (c.model, c.width, c.height, c.params.tolist()) == ("OPENCV", 640, 480, PARAMS["OPENCV"])
    img = (struct.pack("<Q", 1) + struct.pack("<i7di", 3, 0.5, 0.5, -0.5, 0.5, 1.0, 2.0, 3.0, 7) + b"a/b.png\0"
           + struct.pack("<Q", 2) + struct.pack("<ddq", 10.5, 20.25, 42) + struct.pack("<ddq", 1.0, 2.0, -1))
    (tmp_path / "images.bin").write_bytes(img)
    im = read_images(tmp_path / "images.bin")[3]
    assert (im.name, im.camera_id, im.qvec.tolist(), im.tvec.tolist()) == ("a/b.png", 7, [0.5, 0.5, -0.5, 0.5],
                                                                          [1.0, 2.0, 3.0])
    assert im.xys.tolist() == [[10.5, 20.25], [1.0, 2.0]] and im.point3d_ids.tolist() == [42, -1]
    pts = (struct.pack("<Q", 1) + struct.pack("<Q3d3BdQ", 2**40, 1.5, -2.0, 3.0, 1, 2, 250, 0.75, 2)
           + struct.pack("<4i", 3, 11, 5, 12))
    (tmp_path / "points3D.bin").write_bytes(pts)
    p = read_points3d(tmp_path / "points3D.bin")
    assert p.ids.tolist() == [2**40] and p.xyz.tolist() == [[1.5, -2.0, 3.0]] and p.rgb.tolist() == [[1, 2, 250]]
    assert p.error.tolist() == [0.75] and p.tracks.tolist() == [[3, 11], [5, 12]]


def test_text_written_by_hand(tmp_path):
    """COLMAP's documented text format: comments, a name with a space, an image without keypoints."""
    (tmp_path / "cameras.txt").write_text("# Camera list\n# Number of cameras: 2\n1 SIMPLE_PINHOLE 3072 2304 2559.81 "
                                          "1536 1152\n\n2 PINHOLE 3072 2304 2560.56 2560.56 1536 1152\n")
    (tmp_path / "images.txt").write_text(
        "# Image list with two lines of data per image:\n# Number of images: 2, mean observations per image: 1.5\n"
        "1 0.851773 0.0165051 0.503764 -0.142941 -0.737434 1.02973 3.74354 1 P1180141 copy.JPG\n"
        "2362.39 248.498 58396 1784.7 268.254 -1 1784.7 268.254 59027\n"
        "2 0.851773 0.0165051 0.503764 -0.142941 -0.737434 1.02973 3.74354 2 P1180142.JPG\n\n")
    (tmp_path / "points3D.txt").write_text("# Number of points: 1, mean track length: 2\n"
                                           "63390 1.67241 0.292931 0.609726 115 121 122 1.33927 16 6542 15 7345\n")
    cams = read_cameras(tmp_path / "cameras.txt")
    assert cams[1].model == "SIMPLE_PINHOLE" and cams[2].params.tolist() == [2560.56, 2560.56, 1536, 1152]
    images = read_images(tmp_path / "images.txt")
    assert images[1].name == "P1180141 copy.JPG" and images[1].point3d_ids.tolist() == [58396, -1, 59027]
    assert images[1].xys[1].tolist() == [1784.7, 268.254] and len(images[2].xys) == 0
    pts = read_points3d(tmp_path / "points3D.txt")
    assert pts.ids.tolist() == [63390] and pts.tracks.tolist() == [[16, 6542], [15, 7345]]


@pytest.mark.skipif(not (FERN / "cameras.bin").is_file(), reason="fern's sparse model not found")
def test_fern_model_reads_and_rewrites_byte_for_byte(tmp_path):
    cams = read_cameras(FERN / "cameras.bin")
    assert list(cams) == [1] and cams[1].model == "SIMPLE_RADIAL" and (cams[1].width, cams[1].height) == (4032, 3024)
    f, cx, cy, k = cams[1].params
    assert f == pytest.approx(3260.526, abs=1e-3) and (cx, cy) == (2016, 1512) and 0.01 < k < 0.03
    pts = read_points3d(FERN / "points3D.bin")
    assert len(pts) == 10091 and len(np.unique(pts.ids)) == len(pts)
    assert pts.tracks[:, 0].min() >= 1 and pts.tracks[:, 0].max() <= 20  # image ids of its 20 views
    assert (pts.track_lengths >= 2).all() and len(pts.tracks) == pts.track_lengths.sum()
    assert (pts.error > 0).all() and np.isfinite(pts.xyz).all()
    write_cameras(tmp_path / "cameras.bin", cams)
    write_points3d(tmp_path / "points3D.bin", pts)
    assert (tmp_path / "cameras.bin").read_bytes() == (FERN / "cameras.bin").read_bytes()
    assert (tmp_path / "points3D.bin").read_bytes() == (FERN / "points3D.bin").read_bytes()


def _one_line_error(fn, *words):
    with pytest.raises(DataError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg and all(w in msg for w in words), msg
    return msg


def test_truncated_and_malformed_binary(tmp_path):
    rng = np.random.default_rng(1)
    write_cameras(tmp_path / "cameras.bin", all_cameras())
    write_images(tmp_path / "images.bin", random_images(rng))
    write_points3d(tmp_path / "points3D.bin", random_points(rng))
    for name, reader in (("cameras.bin", read_cameras), ("images.bin", read_images), ("points3D.bin", read_points3d)):
        full = (tmp_path / name).read_bytes()
        for cut in (3, 20, len(full) // 2, len(full) - 1):
            (tmp_path / f"cut_{name}").write_bytes(full[:cut])
            _one_line_error(lambda: reader(tmp_path / f"cut_{name}"), f"cut_{name}", "truncated")
        (tmp_path / f"long_{name}").write_bytes(full + b"\0\0")
        _one_line_error(lambda: reader(tmp_path / f"long_{name}"), f"long_{name}", "2 unexpected bytes")
    _one_line_error(lambda: read_cameras(tmp_path / "missing.bin"), "missing.bin", "not found")


@pytest.mark.parametrize("model_id, name", [(6, "FULL_OPENCV"), (7, "FOV"), (42, "id 42")])
def test_unsupported_model_id(tmp_path, model_id, name):
    n = CAMERA_MODELS.get(model_id, (None, 3))[1]
    n = n if isinstance(n, int) else len(n)
    (tmp_path / "cameras.bin").write_bytes(struct.pack("<QiiQQ", 1, 1, model_id, 10, 10) + b"\0" * 8 * n)
    msg = _one_line_error(lambda: read_cameras(tmp_path / "cameras.bin"), "cameras.bin", name, "unsupported")
    assert all(m in msg for m in SUPPORTED_MODELS)


def _drop_last_lines(n):
    return lambda text: "\n".join(text.splitlines()[:-n])


def _extra_value_on_line_6(text):
    lines = text.splitlines()
    return "\n".join(lines[:5] + [lines[5] + " 7.5"] + lines[6:])


MALFORMED_TEXT = {  # case: (file, how to break it, words the message must hold)
    "model": ("cameras.txt", lambda t: t.replace(" SIMPLE_RADIAL ", " THIN_PRISM_FISHEYE "),
              ["THIN_PRISM_FISHEYE", "line 6", "unsupported"]),
    "count": ("cameras.txt", _drop_last_lines(2), ["declares 6 cameras", "holds 4"]),  # truncated
    "params": ("cameras.txt", lambda t: t.replace("OPENCV 4032 3024 3260.5", "OPENCV 4032 3024"),
               ["OPENCV takes 8", "got 7"]),
    "number": ("cameras.txt", lambda t: t.replace("3260.5", "32x0.5", 1), ["malformed number"]),
    "points_line": ("images.txt", _drop_last_lines(1), ["no POINTS2D line"]),  # cut after an image's header
    "triples": ("images.txt", _extra_value_on_line_6, ["line 6", "triples"]),
    "declared_points": ("points3D.txt", _drop_last_lines(1), ["declares 5 points", "holds 4"]),
}


@pytest.mark.parametrize("case", list(MALFORMED_TEXT))
def test_malformed_text(tmp_path, case):
    write_cameras(tmp_path / "cameras.txt", all_cameras())
    write_images(tmp_path / "images.txt", random_images(np.random.default_rng(2)))
    write_points3d(tmp_path / "points3D.txt", random_points(np.random.default_rng(3)))
    name, breaker, words = MALFORMED_TEXT[case]
    path = tmp_path / name
    path.write_text(breaker(path.read_text()))
    reader = {"cameras.txt": read_cameras, "images.txt": read_images, "points3D.txt": read_points3d}[name]
    _one_line_error(lambda: reader(path), name, *words)


# ----------------------------------------------------------------------------------------------- transforms


def colmap_project(cam: ColmapCamera, im: ColmapImage, X: np.ndarray):
    """COLMAP's own projection (world-to-camera, OpenCV axes, its lens models) of world points X [N, 3]."""
    p = X @ qvec_to_rotmat(im.qvec).T + im.tvec
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    q = cam.params
    if cam.model == "PINHOLE":
        return q[0] * x + q[2], q[1] * y + q[3]
    if cam.model == "OPENCV":
        k1, k2, p1, p2 = q[4:]
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        xd, yd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * rad + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
        return q[0] * xd + q[2], q[1] * yd + q[3]
    r = np.hypot(x, y)
    th = np.arctan(r)
    thd = th * (1 + q[4] * th**2 + q[5] * th**4 + q[6] * th**6 + q[7] * th**8)
    return q[0] * x * thd / r + q[2], q[1] * y * thd / r + q[3]


def write_capture(root: Path, cams: dict, images: dict, ext: str = ".bin") -> Path:
    (root / "sparse/0").mkdir(parents=True)
    write_cameras(root / f"sparse/0/cameras{ext}", cams)
    write_images(root / f"sparse/0/images{ext}", images)
    for im in images.values():
        (root / "images" / im.name).parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(root / "images" / im.name, np.full((6, 8, 3), 100, np.uint8))
    return root


@pytest.mark.parametrize("ext", [".bin", ".txt"])
def test_transforms_poses_match_colmap_projection(tmp_path, ext):
    rng = np.random.default_rng(4)
    cams = {3: ColmapCamera(3, "PINHOLE", 8, 6, np.array([7.5, 7.0, 4.25, 2.75]))}
    images = {}
    for i in range(3):
        q = rng.normal(size=4)
        images[i + 1] = ColmapImage(i + 1, q / np.linalg.norm(q), rng.normal(size=3), 3, f"v{2 - i}.png")
    meta = colmap_to_transforms(write_capture(tmp_path, cams, images, ext) / "sparse/0", tmp_path / "images")
    assert [f["file_path"] for f in meta["frames"]] == ["images/v0.png", "images/v1.png", "images/v2.png"]
    assert {k: meta[k] for k in ("w", "h", "fl_x", "fl_y", "cx", "cy", "camera_model")} == dict(
        w=8, h=6, fl_x=7.5, fl_y=7.0, cx=4.25, cy=2.75, camera_model="PINHOLE")
    for f in meta["frames"]:
        im = images[f["colmap_im_id"]]
        c2w = torch.tensor(f["transform_matrix"], dtype=torch.float64)
        R = qvec_to_rotmat(im.qvec)
        centre = -R.T @ im.tvec
        np.testing.assert_allclose(c2w[:3, 3].numpy(), centre, atol=1e-12)
        X = centre + (R.T @ np.array([0.3, -0.2, 1.0]))[None] * rng.uniform(1, 5, (10, 1))  # in front
        depth, u, v, _ = project(torch.from_numpy(X), c2w, torch.tensor([7.5, 7.0, 4.25, 2.75], dtype=torch.float64))
        uc, vc = colmap_project(cams[3], im, X)
        np.testing.assert_allclose(u.numpy(), uc, atol=1e-9)
        np.testing.assert_allclose(v.numpy(), vc, atol=1e-9)
        assert (depth > 0).all()
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    scene = load_nerfstudio(tmp_path, test_every=3)
    assert scene.test.names == ["images/v0.png"] and scene.train.images.shape == (2, 6, 8, 3)
    np.testing.assert_allclose(scene.test.cameras.c2w[0].numpy(), meta["frames"][0]["transform_matrix"], atol=1e-6)


def test_transforms_per_frame_distortion_keys(tmp_path):
    """Several cameras -> per-frame intrinsics with nerfstudio's keys; the distorted projection of a frame's
    camera agrees with COLMAP's."""
    rng = np.random.default_rng(5)
    cams = {cid: c for cid, c in all_cameras().items() if c.model in ("SIMPLE_RADIAL", "OPENCV", "OPENCV_FISHEYE")}
    images = {}
    for i, cid in enumerate(cams):
        q = rng.normal(size=4)
        images[i + 1] = ColmapImage(i + 1, q / np.linalg.norm(q), rng.normal(size=3), cid, f"im{i}.png")
    meta = colmap_to_transforms(write_capture(tmp_path, cams, images) / "sparse/0", tmp_path / "images")
    assert "fl_x" not in meta and "camera_model" not in meta
    keys = [sorted(set(f) - {"file_path", "transform_matrix", "colmap_im_id", "w", "h", "fl_x", "fl_y", "cx", "cy"})
            for f in meta["frames"]]
    assert keys == [["camera_model", "k1", "k2", "p1", "p2"]] * 2 + [["camera_model", "k1", "k2", "k3", "k4"]]
    assert [f["camera_model"] for f in meta["frames"]] == ["OPENCV", "OPENCV", "OPENCV_FISHEYE"]
    assert meta["frames"][0]["k1"] == 0.0197 and meta["frames"][0]["fl_y"] == 3260.5  # SIMPLE_RADIAL: k, one f
    for f in meta["frames"][1:]:
        im, cam = images[f["colmap_im_id"]], cams[images[f["colmap_im_id"]].camera_id]
        R = qvec_to_rotmat(im.qvec)
        X = -R.T @ im.tvec + rng.uniform(-0.6, 0.6, (50, 3)) @ R + (R.T @ [0, 0, 1.0]) * 2.0
        model, coeffs = coeffs_from_transforms(f)
        c2w = torch.tensor(f["transform_matrix"], dtype=torch.float64)
        _, u, v = project_distorted(torch.from_numpy(X), c2w, f["fl_x"], f["fl_y"], f["cx"], f["cy"], model,
                                    torch.tensor(coeffs, dtype=torch.float64))
        uc, vc = colmap_project(cam, im, X)
        np.testing.assert_allclose(u.numpy(), uc, rtol=0, atol=1e-8)
        np.testing.assert_allclose(v.numpy(), vc, rtol=0, atol=1e-8)


def test_transforms_missing_images_and_cameras(tmp_path):
    cams = {1: ColmapCamera(1, "SIMPLE_PINHOLE", 8, 6, np.array([7.0, 4.0, 3.0]))}
    images = {i: ColmapImage(i, np.array([1.0, 0, 0, 0]), np.zeros(3), 1, f"f{i}.png") for i in range(1, 9)}
    write_capture(tmp_path, cams, images)
    for i in (2, 3, 4, 5, 6, 7):
        (tmp_path / f"images/f{i}.png").unlink()
    msg = _one_line_error(lambda: colmap_to_transforms(tmp_path / "sparse/0", tmp_path / "images"),
                          "6 image(s)", "f2.png", "f6.png", "and 1 more")
    assert "f1.png" not in msg
    images[1].camera_id = 9
    write_images(tmp_path / "sparse/0/images.bin", {1: images[1]})
    _one_line_error(lambda: colmap_to_transforms(tmp_path / "sparse/0", tmp_path / "images"), "camera 9")
    _one_line_error(lambda: colmap_to_transforms(tmp_path / "images", tmp_path / "images"),
                    "no cameras.bin or cameras.txt")
