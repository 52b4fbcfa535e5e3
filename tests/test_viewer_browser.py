"""The live viewer end to end in headless Chromium (Debian's `chromium`, driven by Playwright through its
executable_path; skipped only where it is not installed): `gridnerf view` on a tiny run shows its first frame,
the frame for a camera set through viser's API is `gridnerf render`'s image of that pose, tabs come and go,
the saved camera path renders back with `gridnerf render --path`; `gridnerf train --viewer` with a browser
attached trains exactly what it trains without one, and Ctrl-C stops both."""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import gridnerf, train_tiny

from gridnerf.viewer.camera import c2w_from_viser

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_cli_thread")


def psnr_u8(a, b) -> float:
    mse = float(((np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) ** 2).mean())
    return 10 * math.log10(255.0 ** 2 / max(mse, 1e-12))


def wait_until(fn, timeout: float, what: str):
    """fn()'s first truthy value, polled every 50 ms; fails naming `what` after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = fn()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def chromium():
    """A headless Chromium browser (the system's, driven by Playwright); skipped without one."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install 'gridnerf[test]')")
    pytest.importorskip("viser", reason="the viewer extra is not installed (pip install 'gridnerf[viewer]')")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield browser
        browser.close()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny trained run with `gridnerf render`'s images of its first two test views (rendered before any
    viewer runs in this process)."""
    run = train_tiny(tmp_path_factory.mktemp("viewer") / "tiny", 120)
    rc, _, err = gridnerf("render", run, "--split", "test", "--max-views", "2", "--no-progress")
    assert rc == 0, err
    return run


def start_view(run, port, monkeypatch, seconds=55):
    """`gridnerf view RUN --port port` in a thread (in-process, so the test holds its Viewer):
    -> (viewer, thread, result dict that gets 'r': (rc, out, err))."""
    import gridnerf.viewer as gv

    made, real = [], gv.open_viewer
    monkeypatch.setattr(gv, "open_viewer", lambda *a, **k: made.append(real(*a, **k)) or made[-1])
    result = {}
    th = threading.Thread(target=lambda: result.update(r=gridnerf("view", run, "--port", port, "--max-seconds",
                                                                   seconds)), daemon=True)
    th.start()
    wait_until(lambda: made or "r" in result, 30, "the viewer to start")
    assert made, result.get("r")
    return made[0], th, result


def tab_with_frame(viewer, canvas_width: int):
    """The ClientView of the tab whose canvas is canvas_width pixels wide, once it has a full frame."""
    for cv in list(viewer.clients.values()):
        if cv.camera is not None and cv.camera[3] == canvas_width and cv.frame is not None:
            return cv
    return None


@pytest.mark.slow
def test_view_in_headless_chromium_shows_the_run_as_gridnerf_render_does(tiny, chromium, monkeypatch, tmp_path):
    import imageio.v3 as iio

    from gridnerf.occupancy_rule import occupied
    from gridnerf.viewer.camera import fov_from_focal

    ref = [iio.imread(tiny / "renders" / f"test_{i:03d}.png")[..., :3] for i in range(2)]
    with socket.socket() as blocker:  # the requested port is taken: the viewer moves on and says so
        blocker.bind(("127.0.0.1", free_tcp_port()))
        blocker.listen(1)
        port = blocker.getsockname()[1]
        viewer, th, result = start_view(tiny, port, monkeypatch)
        try:
            assert viewer.port != port and viewer.url == f"http://127.0.0.1:{viewer.port}"
            page = chromium.new_page(viewport={"width": 512, "height": 512})
            page.goto(viewer.url)
            page2 = chromium.new_page(viewport={"width": 800, "height": 600})  # a second tab, at once
            page2.goto(viewer.url)
            cv = wait_until(lambda: tab_with_frame(viewer, 512), 40, "the first full-resolution frame")
            assert cv.frame.shape == (256, 256, 3)  # the 512 px canvas at the CPU's 256 px cap
            page.screenshot(path=str(tmp_path / "viewer.png"))  # (docs/viewer.png: benchmarks/viewer_screenshot.py)
            # the browser shows the frame: with the frusta and box hidden, the canvas left of the panel
            # (below the notice, right of the axes) is the frame, 2x upscaled
            viewer.show_cameras(False)
            viewer.box.visible = False
            region = (slice(180, 440), slice(60, 240))
            up = np.repeat(np.repeat(cv.frame, 2, 0), 2, 1)
            wait_until(lambda: psnr_u8(iio.imread(page.screenshot())[..., :3][region], up[region]) >= 30, 15,
                       "the browser to show the frame")
            assert len(viewer.frusta) == 12 == len(viewer.trainer.scene.train)  # one per training camera

            # a camera set through viser's API: the browser takes it, reports it back, and the frame
            # rendered for it is `gridnerf render`'s image of the same pose
            test = viewer.trainer.scene.test.cameras
            cv.max_side.value = 32
            for i in range(2):
                c2w = test.c2w[i].double().numpy()
                fov = fov_from_focal(float(test.intrinsics[i, 1]), test.height)
                cv.move_to(c2w, fov, viewer.centre)

                def arrived():
                    wxyz, pos, f, *_ = cv.camera
                    return (np.allclose(c2w_from_viser(wxyz, pos), c2w, atol=1e-5) and abs(f - fov) < 1e-5
                            and cv.shown == (cv.version, True) and cv.frame.shape == (32, 32, 3))
                wait_until(arrived, 20, f"the frame of test view {i}")
                assert psnr_u8(cv.frame, ref[i]) >= 30.0
                cv.add_keyframe()
            path = viewer.save_camera_path(cv)
            saved = viewer.save_png(cv)
            assert np.array_equal(iio.imread(saved)[..., :3], cv.frame)

            # occupied cells: those of the run's rule on the estimator's cell density
            cv.show_occupancy.value = True
            est = viewer.trainer.estimator
            n_rule = int(occupied(est.density, est.step, est.tau).sum())
            assert cv.occupancy is not None and cv.occupancy.points.shape[0] == n_rule > 0

            # the second tab got frames of its own; closed mid-render, its frame is dropped within a slice
            cv2 = wait_until(lambda: tab_with_frame(viewer, 800), 40, "the second tab's frame")
            assert cv2.frame.shape == (192, 256, 3)
            cv2.max_side.value = 4096  # the whole canvas: ~0.5M rays, seconds on this CPU
            wait_until(lambda: viewer.rendering is cv2, 10, "the second tab's big frame to start")
            dropped = viewer.frames_dropped
            page2.close()
            wait_until(lambda: cv2.gone and viewer.rendering is not cv2, 10, "the closed tab's frame to be dropped")
            assert viewer.frames_dropped == dropped + 1 and len(viewer.clients) == 1
            cv.output.value = "depth"  # the first tab is still served
            wait_until(lambda: cv.shown == (cv.version, True), 20, "the first tab's depth frame")
            assert psnr_u8(cv.frame, ref[1]) < 20
            page.close()
        finally:
            viewer.close()
            th.join(15)
    rc, out, err = result["r"]
    assert rc == 0, err
    assert f"http://127.0.0.1:{viewer.port} (port {port} was in use)" in out

    # the saved camera path renders back with `gridnerf render --path`: its ends are the two test views
    data = json.loads(path.read_text())
    assert (data["render_width"], data["render_height"]) == (32, 32) and len(data["keyframes"]) == 2
    rc, out, err = gridnerf("render", tiny, "--path", path, "--video", tmp_path / "path.mp4", "--no-progress")
    assert rc == 0, err
    frames = sorted((tiny / "renders" / "path").glob("path_*.png"))
    assert len(frames) == len(data["camera_path"]) == 48 and (tmp_path / "path.mp4").stat().st_size > 0
    assert psnr_u8(iio.imread(frames[0])[..., :3], ref[0]) >= 30.0
    assert psnr_u8(iio.imread(frames[-1])[..., :3], ref[1]) >= 30.0


def flat_state(obj, prefix=""):
    """A checkpoint's leaves as {path: value}, wall-clock entries left out."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if "seconds" not in str(k) and "time" not in str(k):
                out.update(flat_state(v, f"{prefix}/{k}"))
        return out
    if isinstance(obj, (list, tuple)):
        out = {}
        for i, v in enumerate(obj):
            out.update(flat_state(v, f"{prefix}/{i}"))
        return out
    return {prefix: obj}


def port_open(port: int) -> bool:
    """Whether a server answers HTTP on 127.0.0.1:port (a GET: a bare connect would be logged as a failed
    websocket handshake)."""
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2.0) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError):
        return False


@pytest.mark.slow
def test_train_with_the_viewer_and_a_browser_trains_exactly_the_same_run(chromium, tmp_path):
    """--viewer with a tab watching (frames rendered while it trains) for ~12 s of a long schedule, then the
    same seed and schedule without the viewer, paused at the step the first one reached: equal checkpoints;
    the viewer lent the device at step boundaries (train.log counts its turns)."""
    from gridnerf.checkpoint import load_checkpoint

    base = ["--config", "tiny", "--steps", "100000", "--no-progress", "--no-eval", "--device", "cpu"]
    page = chromium.new_page(viewport={"width": 320, "height": 240})
    port = free_tcp_port()
    result = {}
    th = threading.Thread(target=lambda: result.update(r=gridnerf("train", *base, "--max-seconds", "12", "--out",
                                                                   tmp_path / "viewed", "--viewer", "--port", port)),
                          daemon=True)
    th.start()
    wait_until(lambda: port_open(port) or "r" in result, 30, "the training viewer to listen")
    page.goto(f"http://127.0.0.1:{port}")
    th.join(60)
    page.close()
    rc, out, err = result["r"]
    assert rc == 0, err
    assert f"viewer (while training): http://127.0.0.1:{port}" in out
    log = (tmp_path / "viewed" / "train.log").read_text()
    turns = [ln for ln in log.splitlines() if "viewer:" in ln]
    assert turns and int(turns[0].split(" turns")[0].split()[-1]) >= 1, log[-600:]
    assert not port_open(port)  # the server is gone with the training loop
    b = flat_state(load_checkpoint(tmp_path / "viewed" / "checkpoint.pt"))
    step = int(b["/global_step"])
    rc, _, err = gridnerf("train", *base, "--stop-at", step, "--out", tmp_path / "plain")
    assert rc == 0, err
    a = flat_state(load_checkpoint(tmp_path / "plain" / "checkpoint.pt"))
    assert a.keys() == b.keys() and len(a) > 10 and step > 50
    for k in a:
        if k == "/config":  # its text holds train.max_seconds, which stopped the first run
            continue
        if torch.is_tensor(a[k]):
            assert torch.equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


@pytest.mark.slow
def test_ctrl_c_stops_training_and_its_viewer(tmp_path):
    """`gridnerf train --viewer` in its own process: SIGINT stops the training at a step boundary, writes the
    checkpoint, closes the server (the port is free again) and exits 130."""
    pytest.importorskip("viser")
    port = free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "gridnerf", "train", "--config", "tiny", "--steps", "100000",
                             "--no-progress", "--device", "cpu", "--out", str(tmp_path / "run"), "--viewer",
                             "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO, env={**os.environ, "GRIDNERF_THREADS": "1"})
    try:
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        wait_until(lambda: port_open(port), 20, "the viewer to listen")
        time.sleep(1.0)  # some steps
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted at step" in err and (tmp_path / "run" / "checkpoint.pt").is_file()
    assert not port_open(port)
