"""Per-view depth bounds of COLMAP captures: colmap_to_transforms' "depth_bounds" (LLFF's 0.1 / 99.9 percentile
depths of the points each image sees), the transforms.json loader's train_bounds / test_bounds (scaled like the
positions), scene.space = "ndc" on such a capture, and malformed bounds as one-line errors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from helpers import assert_error, gridnerf
from test_colmap import write_capture  # the COLMAP tests' model writer (cameras, images and their frames)
from gridnerf.config import Config
from gridnerf.data import load_dataset, load_nerfstudio
from gridnerf.data.colmap import (OUTLIER_POINTS, ColmapCamera, ColmapImage, ColmapPoints, colmap_to_transforms,
                                  view_depth_bounds, write_points3d)
from gridnerf.data.types import LlffScene
from gridnerf.errors import ConfigError
from gridnerf.spaces import NDC_NEAR_FACTOR, NdcSpace, space_from_config

pytestmark = pytest.mark.usefixtures("one_torch_thread", "one_cli_thread")
N_VIEWS = 6


def forward_model(seed: int = 0):
    """Forward-facing views (OpenCV forward axes near world -z, centres on z = 0) and 300 points 2 to 12 in
    front, each tracked by a random subset of views (a few twice, some entries naming an absent image 99), plus
    6 points behind view 1. Returns cams, images, points and the known depths {image_id: depths of what it
    sees}, f . (X - c) with f the view's forward axis and c its centre."""
    rng = np.random.default_rng(seed)
    cams = {1: ColmapCamera(1, "PINHOLE", 8, 6, np.array([7.5, 7.0, 4.0, 3.0]))}
    images, axes = {}, {}
    for i in range(1, N_VIEWS + 1):
        f = np.array([*rng.uniform(-0.15, 0.15, 2), -1.0])
        f /= np.linalg.norm(f)
        x = np.cross([0.0, -1.0, 0.0], f)  # OpenCV: x right, y down (world -y), z forward
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(f, x), f])  # world-to-camera rotation: rows are the camera axes
        c = np.array([*rng.uniform(-0.5, 0.5, 2), 0.0])
        qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
        images[i] = ColmapImage(i, np.array([qw, qx, qy, qz]), -R @ c, 1, f"v{i}.png")
        axes[i] = (f, c)
    xyz = np.c_[rng.uniform(-2, 2, 300), rng.uniform(-1.5, 1.5, 300), -rng.uniform(2, 12, 300)]
    xyz = np.concatenate([xyz, rng.uniform(-1, 1, (6, 3)) + [0, 0, 3]])  # behind every camera
    tracks = [[i for i in range(1, N_VIEWS + 1) if rng.random() < 0.7] for _ in range(300)] + [[1]] * 6
    tracks[0] += [99, tracks[0][0]]
    tracks[1] += [99]
    seen = {i: [] for i in images}
    for p, tr in enumerate(tracks):
        for i in set(tr) - {99}:
            seen[i].append(p)
    depths = {i: (xyz[seen[i]] - axes[i][1]) @ axes[i][0] for i in images}
    flat = np.array([[i, k] for tr in tracks for k, i in enumerate(tr)], np.int32)
    points = ColmapPoints(np.arange(len(xyz), dtype=np.int64) + 1, xyz, np.zeros((len(xyz), 3), np.uint8),
                          np.ones(len(xyz)), np.array([len(t) for t in tracks], np.int64), flat)
    return cams, images, points, depths


def expected(depths: np.ndarray) -> np.ndarray:
    """np.percentile's 0.1 / 99.9 percentiles, their ranks kept OUTLIER_POINTS from either end."""
    z = np.sort(depths[depths > 0])
    last = len(z) - 1
    ranks = [max(0.001 * last, OUTLIER_POINTS), min(0.999 * last, last - OUTLIER_POINTS)]
    return np.interp(ranks, np.arange(len(z)), z)


def capture(root: Path, ext: str = ".bin", seed: int = 0):
    """A COLMAP capture folder (sparse/0 with points3D, images/) of forward_model; returns (root, depths)."""
    cams, images, points, depths = forward_model(seed)
    write_capture(root, cams, images, ext)
    write_points3d(root / f"sparse/0/points3D{ext}", points)
    return root, depths


@pytest.mark.parametrize("ext", [".bin", ".txt"])
def test_depth_bounds_are_llff_percentiles_of_the_tracked_points(tmp_path, ext):
    root, depths = capture(tmp_path, ext)
    assert (depths[1] < 0).sum() == 6  # the points behind view 1 are in its track, and left out
    meta = colmap_to_transforms(root / "sparse/0", root / "images")
    assert [f["file_path"] for f in meta["frames"]] == [f"images/v{i}.png" for i in range(1, N_VIEWS + 1)]
    for f in meta["frames"]:
        near, far = f["depth_bounds"]
        np.testing.assert_allclose([near, far], expected(depths[f["colmap_im_id"]]), rtol=1e-12)
        assert 1.0 < near < far < 15.0  # the points lie 2 to 12 in front, not behind
    json.dumps(meta, allow_nan=False)  # plain JSON numbers


def test_stray_points_near_a_camera_do_not_set_its_near_bound():
    """Two stray points 0.3 in front of view 1 (COLMAP's outliers): its near bound stays with the scene's
    nearest points (2 in front), where the plain 0.1 percentile would take a stray point's depth."""
    _, images, points, depths = forward_model()
    f, c = np.array([0.0, 0.0, -1.0]), np.zeros(3)
    rot = np.stack([np.cross([0.0, -1.0, 0.0], f), np.cross(f, np.cross([0.0, -1.0, 0.0], f)), f])
    qx, qy, qz, qw = Rotation.from_matrix(rot).as_quat()
    images[1] = ColmapImage(1, np.array([qw, qx, qy, qz]), -rot @ c, 1, images[1].name)
    stray = np.array([[0.01, 0.02, -0.3], [-0.02, 0.01, -0.31]])
    k = len(points)
    points = ColmapPoints(np.arange(k + 2, dtype=np.int64) + 1, np.concatenate([points.xyz, stray]),
                          np.zeros((k + 2, 3), np.uint8), np.ones(k + 2),
                          np.append(points.track_lengths, [1, 1]), np.concatenate([points.tracks, [[1, 0], [1, 1]]]))
    near, far = view_depth_bounds(images, points)[1]
    seen = points.xyz[np.unique(np.repeat(np.arange(k + 2), points.track_lengths)[points.tracks[:, 0] == 1])]
    z = -seen[:, 2]
    assert 1.9 < near < 2.2 and near == pytest.approx(expected(z)[0], rel=1e-12)
    assert float(np.percentile(z[z > 0], 0.1)) < 0.32  # what the plain percentile would have said
    assert far == pytest.approx(expected(z)[1], rel=1e-12)


def test_more_stray_points_than_outlier_points_are_left_out_at_either_end():
    """Four stray points 0.3 in front of view 1 and three 500 away (more than OUTLIER_POINTS: fern images_16
    through COLMAP once gave a view three strays at 0.8-1.4, and NDC's near plane followed them): the bounds
    are the scene's own nearest and farthest points, the strays' log depths being far outside the quartiles."""
    _, images, points, _ = forward_model()
    f, c = np.array([0.0, 0.0, -1.0]), np.zeros(3)
    rot = np.stack([np.cross([0.0, -1.0, 0.0], f), np.cross(f, np.cross([0.0, -1.0, 0.0], f)), f])
    qx, qy, qz, qw = Rotation.from_matrix(rot).as_quat()
    images[1] = ColmapImage(1, np.array([qw, qx, qy, qz]), -rot @ c, 1, images[1].name)
    scene = points.xyz[np.repeat(np.arange(len(points)), points.track_lengths)[points.tracks[:, 0] == 1]]
    z_scene = -scene[:, 2]
    z_scene = z_scene[z_scene > 0]
    stray = np.array([[0.01, 0.02, -0.3], [-0.02, 0.01, -0.31], [0.0, 0.01, -0.29], [0.02, 0.0, -0.33],
                      [1.0, 2.0, -500.0], [-1.0, 0.5, -510.0], [0.5, -2.0, -490.0]])
    k, m = len(points), len(stray)
    points = ColmapPoints(np.arange(k + m, dtype=np.int64) + 1, np.concatenate([points.xyz, stray]),
                          np.zeros((k + m, 3), np.uint8), np.ones(k + m), np.append(points.track_lengths, [1] * m),
                          np.concatenate([points.tracks, [[1, i] for i in range(m)]]))
    near, far = view_depth_bounds(images, points)[1]
    assert near == pytest.approx(z_scene.min(), rel=1e-12) and far == pytest.approx(z_scene.max(), rel=1e-12)
    assert 1.9 < near < 2.2 and far < 15.0


def test_an_image_seeing_few_points_leaves_every_frame_without_bounds(tmp_path):
    cams, images, points, _ = forward_model()
    owner = np.repeat(np.arange(len(points)), points.track_lengths)
    mine = points.tracks[:, 0] == 2
    points.tracks[mine & ~np.isin(owner, np.unique(owner[mine])[:4]), 0] = 99  # image 2 keeps 4 points
    bounds = view_depth_bounds(images, points)
    assert sorted(bounds) == [1, 3, 4, 5, 6]
    # fewer than 2 x OUTLIER_POINTS + 1 points leave nothing between the stray ones, whatever min_points says
    assert sorted(view_depth_bounds(images, points, min_points=1)) == [1, 3, 4, 5, 6]
    write_capture(tmp_path, cams, images)
    write_points3d(tmp_path / "sparse/0/points3D.bin", points)
    meta = colmap_to_transforms(tmp_path / "sparse/0", tmp_path / "images")
    assert not any("depth_bounds" in f for f in meta["frames"])  # all or none: the dict always loads
    scene = load_dataset(tmp_path)
    assert not isinstance(scene, LlffScene) and not hasattr(scene, "train_bounds")


def test_loader_scales_bounds_like_the_positions(tmp_path):
    root, depths = capture(tmp_path)
    meta = colmap_to_transforms(root / "sparse/0", root / "images")
    direct = load_dataset(root, test_every=3)  # a COLMAP folder: the same conversion, in memory
    assert isinstance(direct, LlffScene)
    for split, bounds in ((direct.train, direct.train_bounds), (direct.test, direct.test_bounds)):
        assert bounds.dtype == torch.float32 and bounds.shape == (len(split), 2)
        want = [expected(depths[int(n[len("images/v"):-4])]) for n in split.names]
        torch.testing.assert_close(bounds, torch.tensor(np.array(want)).float())
    scale, offset = 0.25, [0.5, -1.0, 2.0]
    (root / "transforms.json").write_text(json.dumps({**meta, "scale": scale, "offset": offset}))
    scene = load_nerfstudio(root, test_every=3)
    torch.testing.assert_close(scene.train_bounds, direct.train_bounds * scale)
    torch.testing.assert_close(scene.test_bounds, direct.test_bounds * scale)
    M = scene.world_from_file.numpy()
    torch.testing.assert_close(scene.train.cameras.c2w[:, :3, 3],
                               direct.train.cameras.c2w[:, :3, 3] * scale + torch.tensor(offset))
    # the depths of the known points, moved as the loader moved the cameras, in the loaded cameras
    _, _, points, _ = forward_model()
    xyz = points.xyz @ M[:3, :3].T + M[:3, 3]
    owner = np.repeat(np.arange(len(points)), points.track_lengths)
    for j, name in enumerate(scene.train.names):
        seen = np.unique(owner[points.tracks[:, 0] == int(name[len("images/v"):-4])])
        c2w = scene.train.cameras.c2w[j].double().numpy()
        z = -((xyz[seen] - c2w[:3, 3]) @ c2w[:3, :3])[:, 2]  # OpenGL camera looks down -z
        np.testing.assert_allclose(expected(z), scene.train_bounds[j].numpy(), rtol=1e-5)


def test_ndc_space_builds_on_a_colmap_capture(tmp_path):
    root, _ = capture(tmp_path)
    cfg = Config()
    cfg.scene.space = "ndc"
    scene = load_dataset(root)
    space = space_from_config(cfg, scene, torch.device("cpu"))
    assert isinstance(space, NdcSpace)
    assert space.near == pytest.approx(NDC_NEAR_FACTOR * float(scene.train_bounds[:, 0].min()))
    meta = colmap_to_transforms(root / "sparse/0", root / "images")
    for f in meta["frames"]:
        del f["depth_bounds"]
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="near bounds"):
        space_from_config(cfg, load_dataset(root), torch.device("cpu"))


def test_train_ndc_through_the_cli(tmp_path):
    root, _ = capture(tmp_path / "cap")
    rc, _, err = gridnerf("train", "--config", "tiny", "--data", root, "--set", "scene.space=ndc", "--steps", "3",
                          "--no-progress", "--device", "cpu", "--out", tmp_path / "run")
    assert rc == 0, err
    assert 'space = "ndc"' in (tmp_path / "run/config.toml").read_text()
    assert np.isfinite(json.loads((tmp_path / "run/metrics.json").read_text())["psnr"])


BAD = {  # case: (what the frame's depth_bounds becomes, words the error must hold)
    "reversed": ([3.0, 1.0], ["frame 2", "v3.png", "0 < near < far", "[3.0, 1.0]"]),
    "zero_near": ([0, 5.0], ["0 < near < far"]),
    "one_number": ([1.0], ["[near, far]"]),
    "text": (["1", 2.0], ["two finite"]),
    "overflow": ([1.0, 1e300], ["float32"]),
    "missing": (None, ["frame 2", "has no 'depth_bounds'", "5 of 6 frames"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_malformed_depth_bounds_is_one_line_exit_2(tmp_path, case):
    root, _ = capture(tmp_path / "cap")
    assert gridnerf("import", "colmap", root, "--out", root / "transforms.json")[0] == 0
    meta = json.loads((root / "transforms.json").read_text())
    value, words = BAD[case]
    if value is None:
        del meta["frames"][2]["depth_bounds"]
    else:
        meta["frames"][2]["depth_bounds"] = value
    (root / "transforms.json").write_text(json.dumps(meta))
    result = gridnerf("train", "--data", root, "--no-progress", "--device", "cpu", "--out", tmp_path / "run")
    assert_error(result, "transforms.json", *words, code=2)
    assert not (tmp_path / "run").exists()
