"""Data loading (Blender, nerfstudio, procedural), bad-input errors, ray generation and ray/box tests."""
from __future__ import annotations

import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from gridnerf.data import load_blender, load_nerfstudio
from gridnerf.scenes import SCENES, analytic_field, load_scene, make_procedural_scene
from gridnerf.rays import camera_rays, pixel_rays, ray_aabb_intersect
from gridnerf.errors import DataError

REPO = Path(__file__).resolve().parents[1]
LEGO = next((p for p in (Path("/work/shared/data/lego_400"), REPO.parent / "shared/data/lego_400") if p.is_dir()), None)

W, H = 8, 4
ANGLE = 2.0 * math.atan(0.5)  # focal = 0.5 * W / 0.5 = W


def pose(tx: float) -> list:
    """A camera-to-world 4x4 with a 90 degree rotation about y and a translation."""
    return [[0.0, 0.0, 1.0, tx], [0.0, 1.0, 0.0, 2.0], [-1.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 1.0]]


def rgba_image(seed: int, w: int = W, h: int = H) -> np.ndarray:
    """[h, w, 4] uint8: pixel (0,0) red at alpha 128, pixel (0,1) transparent, the rest opaque noise."""
    img = np.random.default_rng(seed).integers(0, 256, (h, w, 4), dtype=np.uint8)
    img[..., 3] = 255
    img[0, 0] = (255, 0, 0, 128)
    img[0, 1] = (10, 20, 30, 0)
    return img


def write_blender(root: Path, n: int = 3, sizes=None) -> Path:
    """A tiny NeRF-Synthetic folder: train with n frames, val and test with one frame each."""
    sizes = sizes or [(W, H)] * n
    for split, count in (("train", n), ("val", 1), ("test", 1)):
        (root / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for i in range(count):
            w, h = sizes[i] if split == "train" else (W, H)
            iio.imwrite(root / split / f"r_{i}.png", rgba_image(i, w, h))
            frames.append({"file_path": f"./{split}/r_{i}", "rotation": 0.0, "transform_matrix": pose(float(i))})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": ANGLE, "frames": frames}))
    return root


def write_nerfstudio(root: Path, n: int = 10, per_frame: bool = False, **top) -> Path:
    """A tiny nerfstudio capture with RGB JPEG-free PNG images named with extensions."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    intr = {"fl_x": 7.0, "fl_y": 6.0, "cx": 4.5, "cy": 1.5, "w": W, "h": H}
    frames = []
    for i in range(n):
        iio.imwrite(root / "images" / f"frame_{i:05d}.png", rgba_image(i)[..., :3])
        f = {"file_path": f"images/frame_{i:05d}.png", "transform_matrix": pose(float(i))}
        if per_frame:
            f.update({k: v + i if k.startswith("fl") else v for k, v in intr.items()})
        frames.append(f)
    meta = {**({} if per_frame else intr), **top, "frames": frames[::-1]}  # unsorted on purpose
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def edit_json(path: Path, fn):
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


# ----------------------------------------------------------------------------------------------- Blender


def test_blender_cameras(tmp_path):
    scene = load_blender(write_blender(tmp_path))
    assert scene.train.images.shape == (3, H, W, 3) and scene.train.images.dtype == torch.float32
    assert scene.val is not None and len(scene.val) == 1 and len(scene.test) == 1
    cams = scene.train.cameras
    assert (cams.width, cams.height) == (W, H)
    torch.testing.assert_close(cams.intrinsics, torch.tensor([[8.0, 8.0, 4.0, 2.0]] * 3))
    torch.testing.assert_close(cams.c2w[2], torch.tensor(pose(2.0)))
    assert scene.train.names == ["./train/r_0", "./train/r_1", "./train/r_2"]
    torch.testing.assert_close(scene.aabb, torch.tensor([[-1.5] * 3, [1.5] * 3]))
    assert load_blender(tmp_path, aabb=[[-1, -2, -3], [1, 2, 3]]).aabb[0].tolist() == [-1, -2, -3]


@pytest.mark.parametrize("background, expected", [("white", (1.0, 127 / 255, 127 / 255)),
                                                  ("black", (128 / 255, 0.0, 0.0))])
def test_blender_compositing(tmp_path, background, expected):
    scene = load_blender(write_blender(tmp_path), background=background)
    img = scene.train.images[0]
    bg = 1.0 if background == "white" else 0.0
    torch.testing.assert_close(img[0, 0], torch.tensor(expected), atol=1e-6, rtol=0)
    torch.testing.assert_close(img[0, 1], torch.full((3,), bg))  # fully transparent -> background
    raw = torch.from_numpy(rgba_image(0)[2:, :, :3].astype(np.float32) / 255)
    torch.testing.assert_close(img[2:], raw)  # opaque pixels untouched
    assert scene.background.tolist() == [bg] * 3
    alpha = scene.train.alpha  # kept for training over random backgrounds
    assert alpha.shape == (3, H, W) and alpha.dtype == torch.float32
    assert abs(float(alpha[0, 0, 0]) - 128 / 255) < 1e-6 and float(alpha[0, 0, 1]) == 0.0 and bool((alpha[:, 2:] == 1).all())


def test_blender_downscale_area_filter(tmp_path):
    write_blender(tmp_path)
    full = load_blender(tmp_path).train
    half = load_blender(tmp_path, downscale=2, max_images=2).train
    assert half.images.shape == (2, H // 2, W // 2, 3)
    blocks = full.images[[0, 2]].reshape(2, H // 2, 2, W // 2, 2, 3).mean((2, 4))
    torch.testing.assert_close(half.images, blocks)
    torch.testing.assert_close(half.alpha, full.alpha[[0, 2]].reshape(2, H // 2, 2, W // 2, 2).mean((2, 4)))
    # pixel block (0,0) over white: mean of red@128, transparent, and two opaque noise pixels
    expect = (full.images[0, 0, 0] + full.images[0, 0, 1] + full.images[0, 1, 0] + full.images[0, 1, 1]) / 4
    torch.testing.assert_close(half.images[0, 0, 0], expect)
    torch.testing.assert_close(half.cameras.intrinsics[0], torch.tensor([4.0, 4.0, 2.0, 1.0]))
    assert (half.cameras.width, half.cameras.height) == (W // 2, H // 2)
    assert half.names == ["./train/r_0", "./train/r_2"]  # evenly spaced, ends included


@pytest.mark.skipif(LEGO is None, reason="lego_400 not found under ../shared/data")
def test_lego_real():
    scene = load_scene(str(LEGO), downscale=4, max_images=3)
    for split in (scene.train, scene.test, scene.val):
        assert split.images.shape == (3, 100, 100, 3)
        cams = split.cameras
        assert (cams.width, cams.height) == (100, 100)
        o, d = pixel_rays(cams.c2w, cams.intrinsics, cams.intrinsics[:, 2], cams.intrinsics[:, 3])
        assert torch.allclose(o.norm(dim=-1), torch.full((3,), 4.0), atol=0.1)
        t = -(o * d).sum(-1)  # closest approach of the centre ray to the origin
        assert (t > 3.5).all() and ((o + t[:, None] * d).norm(dim=-1) < 0.05).all()
    focal = 0.5 * 800 / math.tan(0.5 * 0.6911112070083618) / 8  # 800 px originals, half res, then /4
    assert scene.train.cameras.intrinsics[0, 0].item() == pytest.approx(focal, rel=1e-5)
    assert 0.0 <= scene.train.images.min() and scene.train.images.max() <= 1.0


# ----------------------------------------------------------------------------------------------- nerfstudio


def test_nerfstudio_global_intrinsics(tmp_path):
    scene = load_scene(str(write_nerfstudio(tmp_path)))
    assert scene.test.names == ["images/frame_00000.png", "images/frame_00008.png"]  # every 8th, sorted
    assert len(scene.train) == 8 and scene.val is None
    torch.testing.assert_close(scene.train.cameras.intrinsics[0], torch.tensor([7.0, 6.0, 4.5, 1.5]))
    torch.testing.assert_close(scene.test.cameras.c2w[1], torch.tensor(pose(8.0)))
    torch.testing.assert_close(scene.test.images[0], torch.from_numpy(rgba_image(0)[..., :3] / 255).float())
    half = 0.5 / 0.33
    torch.testing.assert_close(scene.aabb, torch.tensor([[-half] * 3, [half] * 3]))
    small = load_nerfstudio(tmp_path / "transforms.json", downscale=2, max_images=3)
    assert small.train.images.shape == (3, H // 2, W // 2, 3)
    torch.testing.assert_close(small.train.cameras.intrinsics[0], torch.tensor([3.5, 3.0, 2.25, 0.75]))


def test_nerfstudio_per_frame_intrinsics_and_angles(tmp_path):
    scene = load_nerfstudio(write_nerfstudio(tmp_path, per_frame=True))
    fx = scene.train.cameras.intrinsics[:, 0]
    assert fx.tolist() == [7.0 + i for i in range(1, 10) if i != 8]
    edit_json(tmp_path / "transforms.json", lambda m: [f.pop(k) for f in m["frames"] for k in ("fl_x", "fl_y", "cx")])
    edit_json(tmp_path / "transforms.json", lambda m: m.update(camera_angle_x=ANGLE))
    intr = load_nerfstudio(tmp_path).train.cameras.intrinsics[0]
    torch.testing.assert_close(intr, torch.tensor([8.0, 8.0, 4.0, 1.5]))  # fl_y = fl_x, cx = w / 2
    edit_json(tmp_path / "transforms.json", lambda m: m.update(camera_angle_y=ANGLE))
    assert load_nerfstudio(tmp_path).train.cameras.intrinsics[0, 1].item() == pytest.approx(4.0)  # 0.5 * H / 0.5


def test_nerfstudio_scale_offset_aabb_and_lists(tmp_path):
    write_nerfstudio(tmp_path, n=4, scale=0.5, offset=[1.0, 0.0, -1.0], aabb_scale=4,
                     train_filenames=["images/frame_00001.png", "./images/frame_00003.png"],
                     test_filenames=["images/frame_00002.png"])
    scene = load_nerfstudio(tmp_path)
    assert scene.train.names == ["images/frame_00001.png", "images/frame_00003.png"]
    assert scene.test.names == ["images/frame_00002.png"]
    torch.testing.assert_close(scene.train.cameras.c2w[0, :3, 3], torch.tensor([1.5, 1.0, 0.5]))
    torch.testing.assert_close(scene.aabb, torch.tensor([[-1.5] * 3, [2.5] * 3]))


@pytest.mark.parametrize("key", ["k1", "p2"])
def test_nerfstudio_opencv_distortion(tmp_path, key):
    """OPENCV keys (camera_model implied) become the cameras' distortion, kept as they are by downscaling;
    zero coefficients stay a pinhole."""
    write_nerfstudio(tmp_path, **{key: 0.01, "k2": -0.002})
    cams = load_scene(str(tmp_path)).train.cameras
    assert cams.distortion == "OPENCV" and cams.distorted
    want = {"k1": [0.01, -0.002, 0, 0, 0], "p2": [0, -0.002, 0, 0.01, 0]}[key]
    torch.testing.assert_close(cams.distortion_coeffs, torch.tensor([want] * 8))
    small = load_nerfstudio(tmp_path, downscale=2).train.cameras
    torch.testing.assert_close(small.distortion_coeffs, cams.distortion_coeffs)
    torch.testing.assert_close(small.intrinsics, cams.intrinsics / 2)
    edit_json(tmp_path / "transforms.json", lambda m: m.update({key: 0.0, "k2": 0.0, "camera_model": "OPENCV"}))
    plain = load_scene(str(tmp_path)).train.cameras
    assert plain.distortion is None and plain.distortion_coeffs is None and not plain.distorted


def test_nerfstudio_fisheye_and_mixed_models(tmp_path):
    write_nerfstudio(tmp_path, camera_model="OPENCV_FISHEYE", k1=0.05, k2=-0.01, k3=0.003, k4=-0.0005)
    cams = load_nerfstudio(tmp_path).test.cameras
    assert cams.distortion == "OPENCV_FISHEYE"
    torch.testing.assert_close(cams.distortion_coeffs, torch.tensor([[0.05, -0.01, 0.003, -0.0005]] * 2))
    edit_json(tmp_path / "transforms.json", lambda m: m["frames"][2].update(camera_model="OPENCV", k4=0.0))
    with pytest.raises(DataError, match="mixes camera models") as e:
        load_nerfstudio(tmp_path)
    assert "transforms.json" in str(e.value) and "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------------- bad input


def _blender_case(tmp_path, case):
    """Break a tiny Blender dataset one way; returns (folder, text the message must contain)."""
    root = write_blender(tmp_path / "scene")
    tj = root / "transforms_train.json"
    if case == "missing_folder":
        return tmp_path / "nowhere", "nowhere"
    if case == "no_transforms":
        for p in root.glob("*.json"):
            p.unlink()
        return root, "scene"
    if case == "truncated_json":
        tj.write_text(tj.read_text()[:50])
        return root, "transforms_train.json"
    if case == "not_json":
        tj.write_bytes(b"\x89PNG\x00\xff")
        return root, "transforms_train.json"
    if case == "missing_angle":
        edit_json(tj, lambda m: m.pop("camera_angle_x"))
        return root, "camera_angle_x"
    if case == "missing_matrix":
        edit_json(tj, lambda m: m["frames"][1].pop("transform_matrix"))
        return root, "transforms_train.json"
    if case == "missing_image":
        (root / "train" / "r_1.png").unlink()
        return root, "r_1"
    if case == "unreadable_image":
        (root / "train" / "r_1.png").write_bytes(b"not a png at all")
        return root, "r_1.png"
    if case == "truncated_image":
        img = root / "train" / "r_2.png"
        img.write_bytes(img.read_bytes()[:60])
        return root, "r_2.png"
    if case == "mixed_sizes":
        return write_blender(tmp_path / "mixed", sizes=[(W, H), (W, H), (4, 4)]), "r_2.png"
    if case == "nan_matrix":
        edit_json(tj, lambda m: m["frames"][0]["transform_matrix"][0].__setitem__(3, float("nan")))
        return root, "transforms_train.json"
    if case == "singular_matrix":
        edit_json(tj, lambda m: m["frames"][0].__setitem__("transform_matrix", [[1, 0, 0, 0], [1, 0, 0, 0],
                                                                                 [0, 0, 1, 0], [0, 0, 0, 1]]))
        return root, "singular"
    if case == "empty_split":
        edit_json(root / "transforms_test.json", lambda m: m.__setitem__("frames", []))
        return root, "transforms_test.json"
    if case == "path_escape":
        edit_json(tj, lambda m: m["frames"][0].__setitem__("file_path", "../../../../../../etc/passwd"))
        return root, "escapes"
    if case == "absolute_path":
        edit_json(tj, lambda m: m["frames"][0].__setitem__("file_path", str(tmp_path / "elsewhere.png")))
        return root, "escapes"
    raise AssertionError(case)


BLENDER_CASES = ["missing_folder", "no_transforms", "truncated_json", "not_json", "missing_angle", "missing_matrix",
                 "missing_image", "unreadable_image", "truncated_image", "mixed_sizes", "nan_matrix",
                 "singular_matrix", "empty_split", "path_escape", "absolute_path"]


@pytest.mark.parametrize("case", BLENDER_CASES)
def test_bad_blender_input(tmp_path, case):
    root, needle = _blender_case(tmp_path, case)
    with pytest.raises(DataError) as e:
        load_scene(str(root))
    msg = str(e.value)
    assert needle in msg and "\n" not in msg
    if case == "truncated_json":
        assert "line 1 column" in msg


@pytest.mark.parametrize("case", ["missing_focal", "escape", "empty_test", "bad_list", "size_mismatch",
                                  "equirectangular", "opencv_k4", "is_fisheye", "string_k1"])
def test_bad_nerfstudio_input(tmp_path, case):
    root = write_nerfstudio(tmp_path, n=3)
    tj = root / "transforms.json"
    edit = {
        "missing_focal": lambda m: m.pop("fl_x"),
        "escape": lambda m: m["frames"][0].__setitem__("file_path", "images/../../x.png"),
        "empty_test": lambda m: m.update(train_filenames=[f["file_path"] for f in m["frames"]]),
        "bad_list": lambda m: m.update(test_filenames=["images/none.png"]),
        "size_mismatch": lambda m: m.update(w=W + 2),
        "equirectangular": lambda m: m.update(camera_model="EQUIRECTANGULAR"),
        "opencv_k4": lambda m: m.update(k1=0.1, k4=0.01),
        "is_fisheye": lambda m: m.update(is_fisheye=True),
        "string_k1": lambda m: m.update(k1="0.1"),
    }[case]
    edit_json(tj, edit)
    with pytest.raises(DataError) as e:
        load_nerfstudio(root)
    msg = str(e.value)
    assert ("transforms.json" in msg or "frame_" in msg) and "\n" not in msg


# ----------------------------------------------------------------------------------------------- procedural


@pytest.fixture(scope="module")
def small_scene():
    return make_procedural_scene("spheres", resolution=16, n_train=6, n_test=2, seed=3)


def test_procedural_scene(small_scene):
    s = small_scene
    assert s.name == "spheres" and set(SCENES) >= {"spheres", "sphere"}
    assert s.train.images.shape == (6, 16, 16, 3) and s.test.images.shape == (2, 16, 16, 3)
    assert s.train.images.dtype == torch.float32
    assert 0.0 <= s.train.images.min() and s.train.images.max() <= 1.0
    assert (s.train.images.flatten(1).std(1) > 0.05).all()  # no blank or flat view
    assert (s.train.images[:, 0, 0] > 0.999).all()  # corners see the white background
    alpha = s.train.alpha  # the reference renderer's opacity
    assert alpha.shape == (6, 16, 16) and (alpha[:, 0, 0] < 1e-3).all() and float(alpha.max()) > 0.99
    # over white, (1 - alpha) of every channel is background: what is left is the premultiplied colour >= 0
    assert float((s.train.images - (1.0 - alpha)[..., None]).min()) > -1e-5
    torch.testing.assert_close(s.aabb, torch.tensor([[-1.0] * 3, [1.0] * 3]))
    cams = s.train.cameras
    o, d = pixel_rays(cams.c2w, cams.intrinsics, cams.intrinsics[:, 2], cams.intrinsics[:, 3])
    torch.testing.assert_close(o.norm(dim=-1), torch.full((6,), 3.2))
    torch.testing.assert_close(d, -o / 3.2)  # looking at the origin
    assert (o[:, 2] > 0).any() and (o[:, 2] < 0).any()  # both hemispheres
    test_o = s.test.cameras.c2w[:, :3, 3]
    assert torch.cdist(test_o, o).min() > 0.1  # test views sit elsewhere


def test_procedural_deterministic(small_scene):
    again = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=2, seed=3)
    assert torch.equal(again.train.images, small_scene.train.images)
    assert torch.equal(again.test.cameras.c2w, small_scene.test.cameras.c2w)
    other = make_procedural_scene("sphere", resolution=8, n_train=6, n_test=1, seed=4, background="black")
    assert not torch.allclose(other.train.cameras.c2w, small_scene.train.cameras.c2w)
    assert other.background.tolist() == [0.0] * 3 and other.train.images[:, 0, 0].max() < 1e-3


@pytest.mark.parametrize("name", SCENES)
def test_analytic_field(name):
    field = analytic_field(name)
    x = (torch.rand(256, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2 - 1)
    x.requires_grad_(True)
    d = torch.nn.functional.normalize(torch.randn(256, 3, dtype=torch.float64), dim=-1)
    sigma, rgb = field.query(x, d)
    assert sigma.dtype == rgb.dtype == torch.float64 and sigma.shape == (256,) and rgb.shape == (256, 3)
    assert torch.isfinite(sigma).all() and (sigma >= 0).all() and 0 <= rgb.min() and rgb.max() <= 1
    (g,) = torch.autograd.grad(field.density(x).sum(), x)
    assert torch.isfinite(g).all() and g.abs().max() > 0
    centre = torch.zeros(1, 3, requires_grad=True)  # sqrt(0) inside the sdfs must not give NaN
    (g0,) = torch.autograd.grad(field.density(centre).sum(), centre)
    assert torch.isfinite(g0).all()
    torch.testing.assert_close(field.density(x.detach().float()), sigma.detach().float(), rtol=1e-4, atol=1e-4)
    faces = torch.cat([torch.rand(512, 3) * 2 - 1, torch.rand(512, 3) * 2 - 1], 0)
    faces[:512, 0], faces[512:, 2] = 1.0, -1.0  # points on two faces of the box [-1, 1]^3
    assert field.density(faces).max() < 0.1  # everything lies inside the scene box


def test_view_dependence_and_opacity():
    field = analytic_field("spheres")
    x = torch.tensor([[0.35, 0.3, 0.1]] * 2)  # centre of the red sphere
    d = torch.tensor([[0.48, 0.6, 0.64], [-0.48, -0.6, -0.64]])
    _, rgb = field.query(x, d)
    assert 0.01 < (rgb[0] - rgb[1]).abs().max() < 0.3  # mildly view dependent
    sphere = analytic_field("sphere")
    assert sphere.density(torch.zeros(1, 3)).item() == pytest.approx(50.0, rel=1e-3)
    with pytest.raises(DataError, match="teapot"):
        analytic_field("teapot")


def test_load_scene_builtin():
    """A built-in name renders that scene with the loader's kwargs: the sphere opaque at the centre of
    every view, white background at the corners, the very views of make_procedural_scene."""
    s = load_scene("sphere", resolution=8, n_train=2, n_test=1)
    assert s.name == "sphere" and s.train.images.shape == (2, 8, 8, 3) and len(s.test) == 1
    ref = make_procedural_scene("sphere", resolution=8, n_train=2, n_test=1)
    for got, want in ((s.train, ref.train), (s.test, ref.test)):
        assert torch.equal(got.images, want.images) and torch.equal(got.cameras.c2w, want.cameras.c2w)
        assert (got.alpha[:, 3:5, 3:5] > 0.99).all() and (got.alpha[:, [0, -1]][:, :, [0, -1]] == 0).all()
        assert (got.images[:, 0, 0] == 1).all() and (got.images[:, 3:5, 3:5] < 0.99).any()


# ----------------------------------------------------------------------------------------------- rays


def test_camera_rays_directions():
    c2w = torch.eye(4)
    intr = torch.tensor([4.0, 4.0, 2.5, 1.5])
    o, d = camera_rays(c2w, intr, 5, 3)
    assert o.shape == d.shape == (15, 3) and (o == 0).all()
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(15))
    torch.testing.assert_close(d[1 * 5 + 2], torch.tensor([0.0, 0.0, -1.0]))  # centre pixel: down -Z
    assert d[1 * 5 + 4, 0] > 0 and d[2 * 5 + 2, 1] < 0  # +u -> +x, +v (down the image) -> -y
    _, dc = pixel_rays(c2w[None], intr[None], torch.tensor([2.5]), torch.tensor([1.5]))
    torch.testing.assert_close(dc[0], torch.tensor([0.0, 0.0, -1.0]))
    rot = torch.tensor(pose(1.0))  # rotated camera: the centre ray follows -Z of the camera
    o2, d2 = pixel_rays(rot[None], intr[None], torch.tensor([2.5]), torch.tensor([1.5]))
    torch.testing.assert_close(d2[0], -rot[:3, 2])
    torch.testing.assert_close(o2[0], rot[:3, 3])


def test_ray_aabb_intersect():
    box = torch.tensor([[-1.0] * 3, [1.0] * 3], dtype=torch.float64)
    s3 = math.sqrt(3.0)
    o = torch.tensor([[-3.0, 0, 0], [-3, 5, 0], [0.5, 0.5, -3], [0.5, 0.5, 3], [0, 2, -3], [-3, -3, -3],
                      [0, 0, 0], [0.2, -0.3, 0.9]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0, 0], [1, 0, 0], [0, 0, 1], [-0.0, 0, -1], [0, 0, 1], [1 / s3] * 3,
                      [0, 1, 0], [0.6, 0, 0.8]], dtype=torch.float64)
    near, far = ray_aabb_intersect(o, d, box)
    torch.testing.assert_close(near[[0, 2, 3, 5]], torch.tensor([2.0, 2.0, 2.0, 2 * s3], dtype=torch.float64))
    torch.testing.assert_close(far[[0, 2, 3, 5]], torch.tensor([4.0, 4.0, 4.0, 4 * s3], dtype=torch.float64))
    assert near[1] == far[1] and near[4] == far[4]  # misses, including an axis-parallel one off the slab
    assert near[6] == 0 and far[6] == 1.0  # origin inside
    assert near[7] == 0 and far[7] == pytest.approx(0.125)
    assert torch.isfinite(near).all() and torch.isfinite(far).all()
    n32, f32 = ray_aabb_intersect(o.float(), d.float(), box.float())
    assert n32.dtype == torch.float32 and torch.allclose(n32.double(), near, atol=1e-5)
