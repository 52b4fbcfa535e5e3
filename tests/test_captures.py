"""Real captures end to end: load_dataset's detection of LLFF and COLMAP folders (and their bad inputs), rays
of distorted cameras (gridnerf.distortion.CameraRays / view_rays) in the Trainer, training over a capture's
own background, and two short CPU trainings: a procedural scene seen through a distorted lens (recovered only
when the rays follow the lens) and fern."""
from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from gridnerf.config import Config
from helpers import cuda_syncs_raise, tiny_config
from gridnerf.data import load_dataset, load_nerfstudio
from gridnerf.data.colmap import ColmapCamera, ColmapImage, ColmapPoints, write_cameras, write_points3d
from gridnerf.data.llff import LlffScene
from gridnerf.data.types import Cameras
from gridnerf.distortion import CameraRays, DirectionCache, distorted_pixel_rays, view_rays
from gridnerf.errors import DataError
from gridnerf.rays import camera_rays, pixel_rays, project, ray_aabb_intersect
from test_colmap import write_capture
from test_llff import write_llff

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
FERN = Path("/work/shared/data/fern")
LENS = [-0.4, 0.1, 2e-3, -2e-3, 0.0]  # OPENCV k1, k2, p1, p2, k3: a strong barrel, ~8 px at a 32 px corner


def one_line(fn, *needles) -> str:
    with pytest.raises(DataError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg and all(n in msg for n in needles), msg
    return msg


def orbit(n: int, radius: float, phase: float, aim: float = 0.0, seed: int = 0) -> torch.Tensor:
    """[n, 4, 4] OpenGL cameras on a sphere looking at the origin, or with aim > 0 at points uniform in
    [-aim, aim]^3 (so a point of the scene is seen at a different distance from each view's axis)."""
    from gridnerf.scenes.analytic import fibonacci_sphere, look_at

    pos = fibonacci_sphere(n, radius, phase)
    target = (torch.rand(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 - 1) * aim
    c2w = look_at(pos - target)
    c2w[:, :3, 3] = pos
    return c2w


def colmap_capture(root: Path, model: str = "OPENCV", params=(9.0, 8.5, 6.25, 4.5, -0.1, 0.02, 1e-3, -2e-3),
                   n: int = 9, points: bool = True) -> Path:
    """A COLMAP capture folder: sparse/0 (cameras, images, points3D) and images/ of 12x9 RGB frames."""
    cams = {1: ColmapCamera(1, model, 12, 9, np.array(params, np.float64))}
    images = {}
    for i, c2w in enumerate(orbit(n, 4.0, 0.2).numpy()):
        cv = c2w.copy()
        cv[:3, 1:3] *= -1  # OpenGL -> OpenCV camera axes
        w2c = np.linalg.inv(cv)
        R = w2c[:3, :3]
        w, x, y, z = _quat(R)
        images[i + 1] = ColmapImage(i + 1, np.array([w, x, y, z]), w2c[:3, 3], 1, f"img_{i:02d}.png")
    write_capture(root, cams, images)
    if points:
        rng = np.random.default_rng(0)
        xyz = rng.uniform(-1.0, 1.0, (200, 3)) * [1.0, 0.5, 0.25]
        write_points3d(root / "sparse/0/points3D.bin", ColmapPoints(
            np.arange(200, dtype=np.int64), xyz, np.zeros((200, 3), np.uint8), np.ones(200), np.zeros(200, np.int64),
            np.zeros((0, 2), np.int32)))
    for i, name in enumerate(sorted(im.name for im in images.values())):
        iio.imwrite(root / "images" / name, np.random.default_rng(i).integers(0, 255, (9, 12, 3), dtype=np.uint8))
    return root


def _quat(R: np.ndarray):
    """Rotation [3, 3] -> unit quaternion (w, x, y, z)."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return w, x, y, z


# ----------------------------------------------------------------------------------------------- detection


def test_llff_folder_is_detected(tmp_path):
    write_llff(tmp_path, folders=(("images_2", 2),))
    scene = load_dataset(tmp_path, downscale=2)
    assert isinstance(scene, LlffScene) and len(scene.test) == 2 and len(scene.train) == 8
    assert not scene.train.cameras.distorted and scene.train.images.shape[1:] == (8, 12, 3)


def test_colmap_folder_loads_like_its_transforms_json(tmp_path):
    """A COLMAP folder loads in memory exactly as its converted transforms.json would, with the lens."""
    root = colmap_capture(tmp_path / "cap")
    scene = load_dataset(root)
    cams = scene.train.cameras
    assert cams.distortion == "OPENCV" and len(scene.test) == 2 and len(scene.train) == 7
    torch.testing.assert_close(cams.distortion_coeffs, torch.tensor([[-0.1, 0.02, 1e-3, -2e-3, 0.0]] * 7))
    torch.testing.assert_close(cams.intrinsics[0], torch.tensor([9.0, 8.5, 6.25, 4.5]))
    # the box: the points' [1, 99] percentiles grown by 10 %
    pts = np.random.default_rng(0).uniform(-1.0, 1.0, (200, 3)) * [1.0, 0.5, 0.25]
    lo, hi = np.percentile(pts, 1, 0), np.percentile(pts, 99, 0)
    torch.testing.assert_close(scene.aabb, torch.tensor(np.stack([lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)])).float(),
                               atol=1e-5, rtol=0)
    from gridnerf.data.colmap import colmap_to_transforms

    (root / "transforms.json").write_text(json.dumps(colmap_to_transforms(root / "sparse/0", root / "images")))
    ref = load_nerfstudio(root, aabb=scene.aabb)
    for a, b in ((scene.train, ref.train), (scene.test, ref.test)):
        assert a.names == b.names and torch.equal(a.images, b.images)
        assert torch.equal(a.cameras.c2w, b.cameras.c2w) and torch.equal(a.cameras.intrinsics, b.cameras.intrinsics)
        assert torch.equal(a.cameras.distortion_coeffs, b.cameras.distortion_coeffs)
    # without points3D the box comes from the cameras (radius 4 orbit: it holds them all)
    (root / "sparse/0/points3D.bin").unlink()
    (root / "transforms.json").unlink()
    box = load_dataset(root).aabb
    assert (box[0] < -4.0).all() and (box[1] > 4.0).all()
    fish = load_dataset(colmap_capture(tmp_path / "fish", "OPENCV_FISHEYE", (6.0, 6.0, 6.0, 4.5, 0.05, -0.01, 0, 0)))
    assert fish.test.cameras.distortion == "OPENCV_FISHEYE"
    pin = load_dataset(colmap_capture(tmp_path / "pin", "PINHOLE", (9.0, 8.5, 6.25, 4.5)))
    assert not pin.train.cameras.distorted and pin.train.cameras.distortion_coeffs is None


def test_bad_capture_folders(tmp_path):
    """Each bad input is one DataError line naming the file."""
    root = colmap_capture(tmp_path / "missing")
    (root / "images/img_03.png").unlink()
    one_line(lambda: load_dataset(root), "images", "1 image(s)", "img_03.png")

    root = colmap_capture(tmp_path / "model")
    path = root / "sparse/0/cameras.bin"
    raw = bytearray(path.read_bytes())
    struct.pack_into("<i", raw, 12, 7)  # camera 1's model id -> FOV
    path.write_bytes(bytes(raw))
    one_line(lambda: load_dataset(root), "cameras.bin", "unsupported camera model FOV")
    write_cameras(path.with_suffix(".txt"), {1: ColmapCamera(1, "OPENCV", 12, 9, np.ones(8))})
    path.unlink()
    txt = path.with_suffix(".txt")
    txt.write_text(txt.read_text().replace("OPENCV", "THIN_PRISM_FISHEYE"))
    one_line(lambda: load_dataset(root), "cameras.txt", "THIN_PRISM_FISHEYE")

    root = colmap_capture(tmp_path / "trunc")
    path = root / "sparse/0/cameras.bin"
    path.write_bytes(path.read_bytes()[:-5])
    one_line(lambda: load_dataset(root), "cameras.bin", "truncated")

    root = colmap_capture(tmp_path / "noimages")
    (root / "sparse/0/images.bin").unlink()
    one_line(lambda: load_dataset(root), "no images.bin or images.txt")
    for p in (root / "images").iterdir():
        p.unlink()
    (root / "images").rmdir()
    one_line(lambda: load_dataset(root), "images folder not found")

    write_llff(tmp_path / "llff")
    pb = tmp_path / "llff/poses_bounds.npy"
    np.save(pb, np.load(pb)[:, :15])
    one_line(lambda: load_dataset(tmp_path / "llff", downscale=2), "poses_bounds.npy", "[N, 17]", "(10, 15)")
    (tmp_path / "empty").mkdir()
    one_line(lambda: load_dataset(tmp_path / "empty"), "no dataset found", "poses_bounds.npy", "COLMAP")


# ----------------------------------------------------------------------------------------------- rays


def lens_cameras(n: int = 5, w: int = 20, h: int = 14, model: str = "OPENCV", dtype=torch.float32) -> Cameras:
    """n cameras of two intrinsic sets (cameras 0, 2, 4 share one) through a strong lens."""
    c2w = orbit(n, 3.0, 0.4).to(dtype)
    intr = torch.tensor([[18.0, 17.5, 10.25, 6.75], [16.0, 16.5, 9.5, 7.25]], dtype=dtype)[torch.arange(n) % 2]
    coeffs = torch.tensor(LENS if model == "OPENCV" else [0.05, -0.01, 0.003, -0.0005], dtype=dtype)
    return Cameras(c2w, intr, w, h, model, coeffs.repeat(n, 1))


@pytest.mark.parametrize("device", DEVICES)
def test_pinhole_rays_are_bit_identical(device):
    cams = lens_cameras()
    cams = Cameras(cams.c2w, cams.intrinsics, cams.width, cams.height)
    rays = CameraRays(cams, device)
    gen = torch.Generator().manual_seed(1)
    img, row, col = (torch.randint(0, k, (300,), generator=gen).to(device) for k in (5, cams.height, cams.width))
    o, d = rays.pixel_rays(img, row, col)
    c2w, intr = cams.c2w.to(device), cams.intrinsics.to(device)
    o_ref, d_ref = pixel_rays(c2w[img], intr[img], col.float() + 0.5, row.float() + 0.5)
    assert torch.equal(o, o_ref) and torch.equal(d, d_ref)
    o, d = view_rays(cams, 3, device, DirectionCache())
    o_ref, d_ref = camera_rays(c2w[3], intr[3], cams.width, cams.height)
    assert torch.equal(o, o_ref) and torch.equal(d, d_ref)
    assert rays.covering_pinhole() == (rays.intrinsics, cams.width, cams.height)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("model", ["OPENCV", "OPENCV_FISHEYE"])
def test_distorted_rays_follow_the_lens(device, model):
    """Batches gather the cached directions: they match the float64 Newton solution per ray (1e-6), one table
    a distinct camera; whole views match the batches' rays of the same pixels."""
    cams = lens_cameras(model=model)
    rays = CameraRays(cams, device)
    assert rays.tables.shape == (2, cams.height, cams.width, 3) and rays.table_of.tolist() == [0, 1, 0, 1, 0]
    gen = torch.Generator().manual_seed(2)
    img, row, col = (torch.randint(0, k, (400,), generator=gen) for k in (5, cams.height, cams.width))
    o, d = rays.pixel_rays(img.to(device), row.to(device), col.to(device))
    c64 = cams.c2w.double()
    fx, fy, cx, cy = cams.intrinsics.double()[img].unbind(-1)
    o_ref, d_ref = distorted_pixel_rays(c64[img], fx, fy, cx, cy, model, cams.distortion_coeffs.double()[img],
                                        col.double() + 0.5, row.double() + 0.5)
    torch.testing.assert_close(o.cpu().double(), o_ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(d.cpu().double(), d_ref, atol=2e-6, rtol=0)
    _, d_pin = pixel_rays(c64[img], cams.intrinsics.double()[img], col.double() + 0.5, row.double() + 0.5)
    assert float((d_ref - d_pin).norm(dim=-1).max()) > 0.02  # the lens bends these rays by degrees
    for i in (1, 4):
        ov, dv = view_rays(cams, i, device, DirectionCache())
        r, c = torch.meshgrid(torch.arange(cams.height), torch.arange(cams.width), indexing="ij")
        ob, db = rays.pixel_rays(torch.full((r.numel(),), i, device=device), r.reshape(-1).to(device),
                                 c.reshape(-1).to(device))
        torch.testing.assert_close(dv, db, atol=1e-7, rtol=0)
        assert torch.equal(ov, ob)


def test_covering_pinhole_sees_every_pixel():
    """The covering pinhole cameras see every pixel's ray of the distorted ones (the occupancy grid's
    visibility test uses them); a fisheye looking past 90 degrees has none."""
    cams = lens_cameras()
    rays = CameraRays(cams, "cpu")
    intr, w, h = rays.covering_pinhole()
    assert w > cams.width and h > cams.height  # barrel: the lens sees more than its pinhole
    for i in range(len(cams)):
        o, d = view_rays(cams, i, "cpu")
        _, u, v, _ = project(o + 2.0 * d, cams.c2w[i], intr[i])
        assert float(u.min()) > 0 and float(u.max()) < w and float(v.min()) > 0 and float(v.max()) < h
    wide = Cameras(cams.c2w, cams.intrinsics * torch.tensor([0.2, 0.2, 1, 1]), cams.width, cams.height,
                   "OPENCV_FISHEYE", torch.zeros(len(cams), 4))  # edge pixels 2.8 rad off the axis
    assert CameraRays(wide, "cpu").covering_pinhole() is None


# ----------------------------------------------------------------------------------------------- trainer




def test_trainer_batches_and_views_use_the_lens(tmp_path):
    from gridnerf.train import Trainer

    scene = load_dataset(colmap_capture(tmp_path / "cap", n=16))
    trainer = Trainer(tiny_config(), scene)
    state = trainer.generator.get_state()
    o, d, target, _ = trainer.sample_batch(200)
    trainer.generator.set_state(state)
    n_img, h, w = scene.train.images.shape[:3]
    flat = torch.randint(0, n_img * h * w, (200,), generator=trainer.generator)
    img, row, col = flat // (h * w), (flat % (h * w)) // w, flat % w
    cams = scene.train.cameras
    fx, fy, cx, cy = cams.intrinsics.double()[img].unbind(-1)
    _, d_ref = distorted_pixel_rays(cams.c2w.double()[img], fx, fy, cx, cy, "OPENCV",
                                    cams.distortion_coeffs.double()[img], col.double() + 0.5, row.double() + 0.5)
    torch.testing.assert_close(d.double(), d_ref, atol=2e-6, rtol=0)
    assert torch.equal(target, scene.train.images[img, row, col])
    image, _ = trainer.render_view(scene.test, 1)  # through trainer.direction_cache
    assert image.shape == (h, w, 3) and torch.isfinite(image).all() and len(trainer.direction_cache) == 1


def test_own_background_of_captures_without_alpha(tmp_path):
    """scene.background auto: images without alpha train over a random colour a ray with the photograph as
    target (no white assumed), and render over grey, the colours' mean; white keeps the white background."""
    from gridnerf.scenes.procedural import make_procedural_scene
    from gridnerf.train import Trainer

    scene = load_dataset(colmap_capture(tmp_path / "cap", n=16))
    assert scene.train.alpha is None
    trainer = Trainer(tiny_config(), scene)
    assert trainer.own_background and trainer.background.tolist() == [0.5] * 3
    state = trainer.generator.get_state()
    _, _, target, background = trainer.sample_batch(512)
    assert background.shape == (512, 3) and float(background.std(0).min()) > 0.2
    trainer.generator.set_state(state)
    n_img, h, w = scene.train.images.shape[:3]
    flat = torch.randint(0, n_img * h * w, (512,), generator=trainer.generator)
    assert torch.equal(target, scene.train.images[flat // (h * w), (flat % (h * w)) // w, flat % w])
    white = Trainer(tiny_config(scene__background="white"), scene)
    assert not white.own_background and white.sample_batch(8)[3].tolist() == [1.0] * 3
    rgba = make_procedural_scene("sphere", resolution=8, n_train=2, n_test=1)  # alpha: composited over white
    assert not Trainer(tiny_config(), rgba).own_background


@pytest.mark.skipif(not torch.cuda.is_available(), reason="host syncs are only visible on CUDA")
def test_distorted_batches_do_not_sync():
    cams = lens_cameras()
    rays = CameraRays(cams, "cuda")
    gen = torch.Generator(device="cuda").manual_seed(0)
    img, row, col = (torch.randint(0, k, (4096,), device="cuda", generator=gen) for k in (5, cams.height, cams.width))
    with cuda_syncs_raise():
        o, d = rays.pixel_rays(img, row, col)
    assert torch.isfinite(d).all()


# ----------------------------------------------------------------------------------------------- training


def write_distorted_scene(root: Path, res: int = 32, n_train: int = 30, n_test: int = 4, fov_deg: float = 60.0):
    """The built-in `spheres` seen through LENS by the dense reference renderer, saved as RGBA PNGs with a
    nerfstudio transforms.json (camera_model OPENCV, box [-1, 1]^3 through aabb_scale 0.66)."""
    from gridnerf.reference import render_rays_dense
    from gridnerf.scenes.analytic import analytic_field

    field = analytic_field("spheres")
    focal = 0.5 * res / math.tan(0.5 * math.radians(fov_deg))
    # close enough for the scene to fill the frame, where the lens moves pixels most, and aimed off the centre:
    # views aimed at it could absorb a radial lens into a radially warped scene
    c2w = torch.cat([orbit(n_train, 2.0, 0.0, 0.5, 1), orbit(n_test, 2.0, 1.3, 0.5, 2)]).float()
    v, u = torch.meshgrid(torch.arange(res) + 0.5, torch.arange(res) + 0.5, indexing="ij")
    box = torch.tensor([[-1.2] * 3, [1.2] * 3])
    (root / "images").mkdir(parents=True)
    frames = []
    for k in range(len(c2w)):
        o, d = distorted_pixel_rays(c2w[k][None].expand(res * res, 4, 4), focal, focal, res / 2, res / 2, "OPENCV",
                                    torch.tensor(LENS), u.reshape(-1), v.reshape(-1))
        near, far = ray_aabb_intersect(o, d, box)
        rgb, alpha = torch.ones(res * res, 3), torch.zeros(res * res)
        hit = far > near
        with torch.no_grad():
            out = render_rays_dense(field, o[hit], d[hit], box, 2.0 * math.sqrt(3.0) / 256, torch.ones(3), chunk=4096)
        rgb[hit], alpha[hit] = out.rgb, out.opacity
        # straight alpha: the colour over white is c + (1 - a), so c / a is what the PNG stores
        straight = ((rgb - (1 - alpha[:, None])) / alpha[:, None].clamp(min=1e-6)).clamp(0, 1)
        rgba = torch.cat([straight, alpha[:, None]], -1).reshape(res, res, 4)
        name = f"images/{'train' if k < n_train else 'test'}_{k:03d}.png"
        iio.imwrite(root / name, (rgba.numpy() * 255 + 0.5).astype(np.uint8))
        frames.append({"file_path": name, "transform_matrix": c2w[k].tolist()})
    meta = {"camera_model": "OPENCV", "fl_x": focal, "fl_y": focal, "cx": res / 2, "cy": res / 2, "w": res, "h": res,
            **dict(zip(("k1", "k2", "p1", "p2", "k3"), LENS)), "aabb_scale": 0.66, "frames": frames,
            "test_filenames": [f["file_path"] for f in frames[n_train:]]}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def distortion_config() -> Config:
    cfg = Config()
    cfg.train.device = "cpu"
    cfg.field.resolution, cfg.field.initial_resolution, cfg.field.upsample_steps = 40, 0, []
    cfg.render.step_divisions = 128
    cfg.occupancy.resolution, cfg.occupancy.warmup_steps = 40, 64
    cfg.train.steps, cfg.train.batch_rays, cfg.train.lr_grid, cfg.train.lr_mlp = 300, 1024, 0.2, 5e-3
    return cfg


@pytest.mark.slow
def test_training_through_a_distorted_lens(tmp_path):
    """A scene rendered through an OPENCV lens is recovered (>= 28 dB on held-out views) when the rays follow
    the lens; the same images read as pinhole photographs train clearly worse."""
    from gridnerf.train import Trainer

    start = time.perf_counter()
    scene = load_dataset(write_distorted_scene(tmp_path / "lens"))
    assert scene.train.cameras.distortion == "OPENCV" and scene.train.alpha is not None
    torch.testing.assert_close(scene.aabb, torch.tensor([[-1.0] * 3, [1.0] * 3]))
    trainer = Trainer(distortion_config(), scene)
    trainer.train()
    lens = trainer.evaluate(with_ssim=False).psnr
    for split in (scene.train, scene.test):  # the same photographs, the lens ignored
        split.cameras = Cameras(split.cameras.c2w, split.cameras.intrinsics, split.cameras.width, split.cameras.height)
    pinhole = Trainer(distortion_config(), scene)
    pinhole.train()
    ignored = pinhole.evaluate(with_ssim=False).psnr
    print(f"through the lens {lens:.2f} dB, lens ignored {ignored:.2f} dB, {time.perf_counter() - start:.0f} s")
    assert lens >= 28.0 and ignored < lens - 5.0


@pytest.mark.slow
def test_fern_short_cpu_run():
    """configs/llff.toml on fern's images_16, cut to a CI-sized run (a 48^3 grid, 100 steps of 1024 rays, coarse
    steps, 2 threads; the preset's NDC): the 3 held-out views of the LLFF split reach 16.5 dB (17.85 measured)."""
    if not (FERN / "poses_bounds.npy").is_file() or not (FERN / "images_16").is_dir():
        pytest.skip(f"fern (images_16, poses_bounds.npy) not found at {FERN}")
    from gridnerf.configfile import resolve_config
    from gridnerf.train import Trainer, scene_from_config

    short = ["scene.downscale=16", "train.device=cpu", "train.steps=100", "train.batch_rays=1024", "field.resolution=48",
             "field.initial_resolution=0", "field.upsample_steps=[]", "occupancy.resolution=48",
             "render.step_divisions=96", "render.train_step_divisions=64"]
    cfg = resolve_config("llff", short, extra={"scene": {"source": str(FERN)}})
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        start = time.perf_counter()
        trainer = Trainer(cfg, scene_from_config(cfg, torch.device("cpu")))
        assert trainer.own_background and len(trainer.scene.test) == 3
        trainer.train()
        result = trainer.evaluate(with_ssim=False)
    finally:
        torch.set_num_threads(threads)
    print(f"fern images_16: {trainer.global_step} steps in {trainer.train_seconds:.0f} s, {result.psnr:.2f} dB "
          f"on the 3 held-out views, {time.perf_counter() - start:.0f} s in all")
    assert result.psnr > 16.5
