"""LLFF captures: pose conversion, downscale folders and focal, splits, recentring / rescaling, bad files, and
the real fern capture (its poses checked against its own COLMAP points)."""
from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from gridnerf.data.llff import LlffScene, load_llff, read_poses_bounds
from gridnerf.data.types import SceneData
from gridnerf.errors import DataError

FERN = Path("/work/shared/data/fern")
HF, WF, FOCAL = 16.0, 24.0, 20.0  # full-size H, W, focal written in the file


def gl_poses(n: int, seed: int = 0) -> np.ndarray:
    """[n, 4, 4] OpenGL c2w: cameras on a small arc looking roughly down -z."""
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a, b = rng.uniform(-0.3, 0.3, 2)
        ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
        out[i, :3, :3] = ry @ rx
        out[i, :3, 3] = rng.uniform(-1, 1, 3) + [0, 0, 4]
    return out


def write_llff(root: Path, n: int = 10, folders=(("images_2", 2),), seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A tiny LLFF folder: poses_bounds.npy from OpenGL poses (converted to [down, right, back]) and images."""
    c2w = gl_poses(n, seed)
    bounds = np.stack([np.linspace(2.0, 3.0, n), np.linspace(8.0, 9.0, n)], 1)
    llff = np.concatenate([-c2w[:, :3, 1:2], c2w[:, :3, 0:1], c2w[:, :3, 2:4],
                           np.tile([[HF], [WF], [FOCAL]], (n, 1, 1))], 2)  # [down, right, back, centre, hwf]
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "poses_bounds.npy", np.concatenate([llff.reshape(n, 15), bounds], 1))
    for name, d in folders:
        (root / name).mkdir()
        for i in range(n):
            iio.imwrite(root / name / f"img_{i:03d}.png", np.full((int(HF) // d, int(WF) // d, 3), 10 * i, np.uint8))
    return c2w, bounds


def test_poses_intrinsics_and_split(tmp_path):
    c2w, bounds = write_llff(tmp_path, n=17)
    scene = load_llff(tmp_path, downscale=2, recenter=False, bd_factor=None)
    assert isinstance(scene, LlffScene) and isinstance(scene, SceneData)
    assert scene.test.names == ["images_2/img_000.png", "images_2/img_008.png", "images_2/img_016.png"]
    assert len(scene.train) == 14 and "images_2/img_001.png" in scene.train.names
    test = [0, 8, 16]
    train = [i for i in range(17) if i not in test]
    torch.testing.assert_close(scene.test.cameras.c2w, torch.from_numpy(c2w[test]).float())
    torch.testing.assert_close(scene.train.cameras.c2w, torch.from_numpy(c2w[train]).float())
    torch.testing.assert_close(scene.test_bounds, torch.from_numpy(bounds[test]).float())
    assert scene.test.images.shape == (3, 8, 12, 3) and scene.test.images[1, 0, 0, 0].item() == pytest.approx(80 / 255)
    cams = scene.train.cameras
    assert (cams.width, cams.height) == (12, 8)
    torch.testing.assert_close(cams.intrinsics[0], torch.tensor([FOCAL / 2, FOCAL / 2, 6.0, 4.0]))
    torch.testing.assert_close(scene.world_from_file, torch.eye(4, dtype=torch.float64))
    # the box holds every frustum between near and far: the far corners of camera 0 among them
    corner = c2w[0, :3, :3] @ (np.array([-0.3 * 2 * WF / 2 / FOCAL, 0, -1]) * bounds[0, 1]) + c2w[0, :3, 3]
    assert (scene.aabb[0].numpy() <= corner + 1e-5).all() and (scene.aabb[1].numpy() >= corner - 1e-5).all()


def test_downscale_folders_and_focal(tmp_path):
    write_llff(tmp_path, folders=(("images", 1), ("images_4", 4)))
    full, quarter = load_llff(tmp_path, downscale=1), load_llff(tmp_path, downscale=4, max_images=2)
    assert full.train.images.shape[1:3] == (16, 24) and quarter.train.images.shape == (2, 4, 6, 3)
    assert full.train.cameras.intrinsics[0].tolist() == [FOCAL, FOCAL, 12.0, 8.0]
    assert quarter.train.cameras.intrinsics[0].tolist() == [FOCAL / 4, FOCAL / 4, 3.0, 2.0]
    torch.testing.assert_close(quarter.train.cameras.c2w, full.train.cameras.c2w[[0, -1]])
    with pytest.raises(DataError, match=r"images_8.*found: images, images_4"):
        load_llff(tmp_path, downscale=8)


def test_recenter_and_rescale(tmp_path):
    c2w, bounds = write_llff(tmp_path, n=9)
    scene = load_llff(tmp_path, downscale=2)  # NeRF's defaults: bd_factor 0.75, recentred
    sc = 1 / (bounds.min() * 0.75)
    got = torch.cat([scene.test.cameras.c2w, scene.train.cameras.c2w]).double().numpy()
    order = [0, 8] + list(range(1, 8))
    M = scene.world_from_file.numpy()
    np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3) * sc**2, atol=1e-9)  # a similarity
    for j, i in enumerate(order):
        np.testing.assert_allclose(got[j, :3, 3], M[:3, :3] @ c2w[i, :3, 3] + M[:3, 3], atol=1e-5)
        np.testing.assert_allclose(got[j, :3, :3], M[:3, :3] @ c2w[i, :3, :3] / sc, atol=1e-5)
    np.testing.assert_allclose(got[:, :3, 3].mean(0), 0, atol=1e-5)  # the mean pose is the identity
    back = got[:, :3, 2].sum(0)
    np.testing.assert_allclose(back / np.linalg.norm(back), [0, 0, 1], atol=1e-5)
    torch.testing.assert_close(scene.train_bounds, torch.from_numpy(bounds[1:8] * sc).float())


@pytest.mark.parametrize("case", ["shape", "vector", "count", "rotation", "bounds", "aspect", "no_file", "size"])
def test_bad_captures(tmp_path, case):
    write_llff(tmp_path)
    pb = tmp_path / "poses_bounds.npy"
    arr = np.load(pb)
    words = ["poses_bounds.npy"]
    if case == "shape":
        np.save(pb, arr[:, :16])
        words += ["[N, 17]", "(10, 16)"]
    elif case == "vector":
        np.save(pb, arr[0])
        words += ["[N, 17]"]
    elif case == "count":
        (tmp_path / "images_2/img_003.png").unlink()
        words = ["images_2", "holds 9 images", "10 poses"]
    elif case == "rotation":
        arr[4, 0] *= 2
        np.save(pb, arr)
        words += ["view 4", "not a rotation"]
    elif case == "bounds":
        arr[2, 15:] = [5.0, 4.0]
        np.save(pb, arr)
        words += ["view 2", "near < far"]
    elif case == "aspect":
        arr[:, 9] = 30.0  # W in the file: 24 -> 30
        np.save(pb, arr)
        words = ["img_000.png", "aspect"]
    elif case == "no_file":
        pb.unlink()
        words += ["not found"]
    else:
        iio.imwrite(tmp_path / "images_2/img_005.png", np.zeros((4, 4, 3), np.uint8))
        words = ["img_005.png", "4x4"]
    with pytest.raises(DataError) as e:
        load_llff(tmp_path, downscale=2)
    assert "\n" not in str(e.value) and all(w in str(e.value) for w in words), str(e.value)


@pytest.fixture(scope="module")
def fern():
    if not (FERN / "poses_bounds.npy").is_file() or not (FERN / "images_16").is_dir():
        pytest.skip(f"fern not found at {FERN}")
    return FERN


def test_fern(fern):
    scene = load_llff(fern, downscale=16)
    assert scene.test.names == ["images_16/IMG_4026.png", "images_16/IMG_4034.png", "images_16/IMG_4042.png"]
    assert len(scene.train) == 17 and scene.train.images.shape == (17, 189, 252, 3)
    c2w = torch.cat([scene.train.cameras.c2w, scene.test.cameras.c2w]).double()
    rot = c2w[:, :3, :3]
    torch.testing.assert_close(rot @ rot.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(20, 3, 3),
                               atol=1e-6, rtol=0)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(20, dtype=torch.float64), atol=1e-6)
    _, hwf, _ = read_poses_bounds(fern / "poses_bounds.npy")
    torch.testing.assert_close(scene.train.cameras.intrinsics[0],
                               torch.tensor([hwf[0, 2] / 16, hwf[0, 2] / 16, 126.0, 94.5], dtype=torch.float32))
    bounds = torch.cat([scene.train_bounds, scene.test_bounds]).double()
    # forward facing: every camera looks at the box centre, which lies between its near and far bounds
    centre = scene.aabb.double().mean(0)
    depth = ((centre - c2w[:, :3, 3]) * -c2w[:, :3, 2]).sum(-1)
    assert ((depth > bounds[:, 0]) & (depth < bounds[:, 1])).all()
    if (fern / "images_8").is_dir():
        eight = load_llff(fern, downscale=8, max_images=2)
        assert eight.test.names == ["images_8/image000.png", "images_8/image016.png"]
        assert eight.train.images.shape == (2, 378, 504, 3)
        torch.testing.assert_close(eight.train.cameras.intrinsics[0], scene.train.cameras.intrinsics[0] * 2)


def test_fern_poses_agree_with_its_colmap_points(fern):
    """LLFF's bounds are the 0.1 / 99.9 percentile depths of the points each view sees: recompute them from
    points3D.bin through our poses and world_from_file, and check that those points fall inside the image."""
    from gridnerf.data.colmap import read_points3d

    if not (fern / "sparse/0/points3D.bin").is_file():
        pytest.skip("fern's points3D.bin not found")
    scene = load_llff(fern, downscale=16, max_images=None)
    pts = read_points3d(fern / "sparse/0/points3D.bin")
    M = scene.world_from_file.numpy()
    xyz = pts.xyz @ M[:3, :3].T + M[:3, 3]
    owner = np.repeat(np.arange(len(pts)), pts.track_lengths)
    views = [(scene.train, scene.train_bounds, [i for i in range(20) if i % 8]),
             (scene.test, scene.test_bounds, [0, 8, 16])]
    for split, bounds, ids in views:
        for j, view in enumerate(ids):
            seen = np.unique(owner[pts.tracks[:, 0] == view + 1])  # COLMAP image ids follow the sorted names
            c2w = split.cameras.c2w[j].double().numpy()
            p = (xyz[seen] - c2w[:3, 3]) @ c2w[:3, :3]  # OpenGL camera frame
            np.testing.assert_allclose(np.percentile(-p[:, 2], [0.1, 99.9]), bounds[j].numpy(), rtol=1e-5)
            fx, fy, cx, cy = split.cameras.intrinsics[j].tolist()
            u, v = fx * p[:, 0] / -p[:, 2] + cx, -fy * p[:, 1] / -p[:, 2] + cy
            inside = (u > -2) & (u < split.cameras.width + 2) & (v > -2) & (v < split.cameras.height + 2)
            assert inside.mean() > 0.99
