"""The live viewer (gridnerf.viewer), without a browser: camera conventions and camera paths, frame sizes,
the device gate's budget, ports and the command's options. In headless Chromium: test_viewer_browser.py."""
from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np
import pytest
import torch

from helpers import assert_error, gridnerf

from gridnerf.viewer.camera import (Keyframe, c2w_from_viser, camera_path_dict, interpolate, make_cameras,
                                    matrix_to_quat, quat_to_matrix, read_camera_path, viser_from_c2w)
from gridnerf.viewer.frames import frame_size, preview_size
from gridnerf.viewer.gate import Closed, TrainGate
from gridnerf.viewer.scene import box_edges

pytestmark = pytest.mark.usefixtures("one_cli_thread")


def random_rotations(n, seed=0):
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).numpy()
    return [quat_to_matrix(x) for x in q]


# --------------------------------------------------------------------------- cameras and paths

def test_quaternions_round_trip_and_match_their_matrices():
    for r in random_rotations(50):
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(r), 1.0)
        q = matrix_to_quat(r)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(quat_to_matrix(q), r, atol=1e-12)
    # a half turn about x (trace -1: the branch without a dominant w)
    assert np.allclose(matrix_to_quat(np.diag([1.0, -1.0, -1.0])), [0, 1, 0, 0])


def test_viser_pose_is_the_opengl_c2w_with_y_and_z_flipped():
    """viser's camera looks down its +Z with +Y down; gridnerf's c2w down -Z with +Y up: same centre,
    same right axis, the other two negated; and the conversion inverts."""
    for k, r in enumerate(random_rotations(20, seed=1)):
        pos = np.array([k, -2.0 * k, 0.5])
        c2w = c2w_from_viser(matrix_to_quat(r), pos)
        assert np.allclose(c2w[:3, 0], r[:, 0]) and np.allclose(c2w[:3, 1], -r[:, 1])
        assert np.allclose(c2w[:3, 2], -r[:, 2]) and np.allclose(c2w[:3, 3], pos)
        wxyz, p = viser_from_c2w(c2w)
        assert np.allclose(quat_to_matrix(wxyz), r, atol=1e-12) and np.allclose(p, pos)


def test_make_cameras_uses_the_vertical_fov_and_a_centred_principal_point():
    cams = make_cameras(np.eye(4), math.radians(60.0), 40, 30)
    fx, fy, cx, cy = cams.intrinsics[0].tolist()
    assert (cams.width, cams.height) == (40, 30)
    assert fx == pytest.approx(15.0 / math.tan(math.radians(30.0)), rel=1e-6) and fy == pytest.approx(fx)
    assert (cx, cy) == (20.0, 15.0)


def test_camera_path_json_round_trips_through_nerfstudio_layout(tmp_path):
    r0, r1 = random_rotations(2, seed=2)
    a, b = np.eye(4), np.eye(4)
    a[:3, :3], a[:3, 3] = r0, [1.0, 2.0, 3.0]
    b[:3, :3], b[:3, 3] = r1, [-1.0, 0.0, 2.0]
    keys = [Keyframe(a, math.radians(50.0), 1.5), Keyframe(b, math.radians(30.0), 1.5)]
    d = camera_path_dict(keys, 48, 32, fps=10, seconds_per_transition=1.5)
    assert d["render_width"] == 48 and d["render_height"] == 32 and len(d["camera_path"]) == 15
    assert len(d["keyframes"]) == 2 and len(d["keyframes"][0]["matrix"]) == 16
    # keyframes hold the viewer's (OpenCV) pose, camera_path the OpenGL c2w, both row-major
    assert np.allclose(np.reshape(d["keyframes"][0]["matrix"], (4, 4))[:3, 1], -a[:3, 1])
    path = tmp_path / "camera_path.json"
    path.write_text(json.dumps(d))
    cams, fps = read_camera_path(path)
    assert fps == 10 and len(cams) == 15 and (cams.width, cams.height) == (48, 32)
    assert np.allclose(cams.c2w[0].numpy(), a, atol=1e-6) and np.allclose(cams.c2w[-1].numpy(), b, atol=1e-6)
    assert cams.intrinsics[0, 1].item() == pytest.approx(16.0 / math.tan(math.radians(25.0)), rel=1e-5)
    assert cams.intrinsics[-1, 1].item() == pytest.approx(16.0 / math.tan(math.radians(15.0)), rel=1e-5)
    mid = interpolate(keys, 3)[1]  # half way: rotation on the geodesic, position and fov linear
    assert np.allclose(mid.c2w[:3, 3], [0.0, 1.0, 2.5]) and mid.fov == pytest.approx(math.radians(40.0))
    angle = lambda x, y: math.acos(np.clip((np.trace(x.T @ y) - 1) / 2, -1, 1))
    assert angle(r0, mid.c2w[:3, :3]) == pytest.approx(angle(mid.c2w[:3, :3], r1), abs=1e-9)


@pytest.mark.parametrize("text, needle", [("{", "not a readable"), ('{"render_width": 4}', "camera_path.json"),
                                          ('{"render_width": 4, "render_height": 4, "camera_path": []}', "empty")])
def test_bad_camera_path_is_one_config_error(tmp_path, text, needle):
    from gridnerf.errors import ConfigError

    path = tmp_path / "p.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        read_camera_path(path)
    with pytest.raises(ConfigError, match="no such"):
        read_camera_path(tmp_path / "missing.json")


def test_frame_sizes_follow_the_canvas_aspect_and_previews_are_smaller():
    assert frame_size(1024, 512, 256, 1.0) == (256, 128)
    assert frame_size(200, 100, 256, 0.5) == (100, 50)
    assert frame_size(100, 100, 256, 1.0) == (100, 100)  # never above the canvas
    assert preview_size(256, 128) == (64, 32) and preview_size(40, 20) == (32, 16)  # >= 16 px a side
    assert preview_size(12, 12) == (12, 12)


def test_box_edges_are_the_twelve_unit_edges():
    e = box_edges([[0, 0, 0], [1, 2, 3]])
    assert e.shape == (12, 2, 3)
    lengths = sorted(np.linalg.norm(e[:, 1] - e[:, 0], axis=1).round(6).tolist())
    assert lengths == [1.0] * 4 + [2.0] * 4 + [3.0] * 4


# --------------------------------------------------------------------------- the gate and ports

def test_train_gate_lends_turns_only_at_boundaries_and_within_the_budget():
    """A render thread that always wants a turn of ~20 ms: over ~0.6 s of 'training' (boundaries every 2 ms)
    the turns take <= the budget (10% of the training time, plus one turn and the burst)."""
    gate = TrainGate(fraction=0.1, burst=0.05)
    inside = {"n": 0, "overlap": False, "stepping": False}
    stop = threading.Event()

    def render():
        while not stop.is_set():
            try:
                with gate.turn(timeout=5.0):
                    inside["overlap"] |= inside["stepping"]
                    inside["n"] += 1
                    time.sleep(0.02)
            except Closed:
                return

    t = threading.Thread(target=render, daemon=True)
    t.start()
    start = time.perf_counter()
    while time.perf_counter() - start < 0.6:
        inside["stepping"] = True
        time.sleep(0.002)  # a "step"
        inside["stepping"] = False
        gate.boundary()
    wall = time.perf_counter() - start
    gate.close()
    stop.set()
    t.join(5.0)
    assert not t.is_alive() and not inside["overlap"]
    assert 2 <= gate.turns == inside["n"]
    assert gate.render_seconds <= 0.1 * (wall - gate.render_seconds) + 0.05 + 0.03


def test_closed_gate_gives_no_turn():
    gate = TrainGate()
    gate.close()
    with pytest.raises(Closed):
        with gate.turn(timeout=0.1):
            pass


def test_free_port_moves_past_a_port_in_use():
    from gridnerf.viewer.server import free_port

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        taken = s.getsockname()[1]
        p = free_port("127.0.0.1", taken)
        assert p != taken and taken < p < taken + 20


def test_view_rejects_bad_server_options(tmp_path):
    assert_error(gridnerf("view", tmp_path, "--port", "70000"), "--port")
    assert_error(gridnerf("view", tmp_path, "--host", "my laptop"), "--host")
    assert_error(gridnerf("view", tmp_path / "nothing"), "nothing")


def test_host_help_warns_that_there_is_no_authentication():
    rc, out, _ = gridnerf("view", "--help")
    assert rc == 0 and "127.0.0.1" in out and "NO authentication" in " ".join(out.split())


# --------------------------------------------------------------------------- frames of a run with a head

@pytest.mark.slow
def test_frames_equal_render_and_relight_of_the_same_camera(tmp_path):
    """FrameJob's rgb of a test camera is `gridnerf render`'s PNG of it, whatever the slicing; with a
    distilled visibility head, relit is `gridnerf relight`'s PNG for the same light and visibility a shadow
    term in [0, 1] that differs between two light directions."""
    import imageio.v3 as iio

    from helpers import train_tiny

    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir
    from gridnerf.viewer.frames import FieldView, FrameJob, LightSettings
    from gridnerf.visibility import load_head

    run = train_tiny(tmp_path / "tiny", 120)
    for args in (("distill", run, "--steps", "30", "--eval-pairs", "2000"),
                 ("render", run, "--max-views", "1", "--no-progress"),
                 ("relight", run, "--light", "dir:60,30", "--max-views", "1")):
        rc, _, err = gridnerf(*args)
        assert rc == 0, (args[0], err)
    trainer = load_run(RunDir(run), "cpu", training_views=False)
    view = FieldView.of(trainer, head=load_head(run / "visibility.pt", trainer.aabb).eval())
    assert view.outputs() == ("rgb", "depth", "opacity", "visibility", "relit")
    cams = trainer.scene.test.cameras
    one = type(cams)(cams.c2w[:1], cams.intrinsics[:1], cams.width, cams.height)

    def frame(output, slice_rays, light=LightSettings(60.0, 30.0)):
        job = FrameJob(view, one, output, light=light)
        while not job.done:
            job.step(slice_rays)
        return job.image()

    rgb = iio.imread(run / "renders" / "test_000.png")[..., :3]
    assert np.array_equal(frame("rgb", 1 << 20), rgb)
    assert np.abs(frame("rgb", 100).astype(int) - rgb).max() <= 1  # slices of 100 rays: the same picture
    relit = iio.imread(run / "renders" / "relight" / "test_000.png")[..., :3]
    assert np.abs(frame("relit", 1 << 20).astype(int) - relit).max() <= 1
    v1, v2 = frame("visibility", 300), frame("visibility", 300, LightSettings(150.0, -120.0))
    assert np.abs(v1.astype(int) - v2).max() > 10
    d = frame("depth", 1 << 20)
    assert d.shape == rgb.shape and not np.array_equal(d, rgb)
