"""One browser tab's state: its camera as last reported, its controls (each tab has its own panel) and the
frames shown to it. Callbacks run on viser's threads: they only record, then wake the render loop."""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import torch

from .camera import Keyframe, c2w_from_viser, make_cameras, quat_to_matrix
from .frames import LightSettings, frame_size, preview_size


class ClientView:
    """A connected tab. `version` counts what changed the picture it needs (camera, controls); `shown` is
    (version, full) of the frame it shows; `frame` / `frame_cameras` the last full-resolution one."""

    def __init__(self, client, viewer):
        self.client = client
        self.viewer = viewer
        self.lock = threading.Lock()
        self.version = 0
        self.moved_at = 0.0
        self.camera = None  # (wxyz, position, fov, canvas width, canvas height) as last reported
        self.shown = (-1, False)
        self.shown_at = 0.0
        self.frame = None
        self.frame_cameras = None
        self.frame_seconds = 0.0
        self.frames = 0
        self.gone = False
        self.keyframes: list[Keyframe] = []
        self.occupancy = None  # the point cloud handle while shown
        self._build_controls(viewer)
        client.camera.on_update(self._on_camera)

    # -- controls ------------------------------------------------------------------------------------------
    def _build_controls(self, viewer):
        gui, v = self.client.gui, viewer
        with gui.add_folder("Render"):
            self.output = gui.add_dropdown("Output", v.outputs, initial_value="rgb")
            self.scale = gui.add_slider("Resolution scale", 0.1, 1.0, 0.05, 1.0)
            self.max_side = gui.add_number("Max pixels", v.max_side, min=16, max=4096, step=16,
                                           hint="the longer side of a full-resolution frame")
            self.run_background = tuple(int(round(255 * c)) for c in v.background)
            self.background = gui.add_rgb("Background", self.run_background)
            self.fov = gui.add_slider("FOV (deg)", 10.0, 120.0, 0.5, round(math.degrees(v.initial_fov), 1))
        self.light = LightSettings()
        if v.has_head:
            with gui.add_folder("Relight (visibility head)"):
                self.theta = gui.add_slider("Light theta", 0.0, 180.0, 1.0, self.light.theta)
                self.phi = gui.add_slider("Light phi", -180.0, 180.0, 1.0, self.light.phi)
                self.intensity = gui.add_slider("Intensity", 0.0, 4.0, 0.05, self.light.intensity)
            for h in (self.theta, self.phi, self.intensity):
                h.on_update(self._on_light)
        with gui.add_folder("Scene"):
            self.show_occupancy = gui.add_checkbox("Occupied cells", False)
            self.show_cameras = gui.add_checkbox("Training cameras", True)
        with gui.add_folder("Save"):
            self.save_png = gui.add_button("Save PNG")
            self.add_key = gui.add_button("Add keyframe")
            self.clear_keys = gui.add_button("Clear keyframes")
            self.transition = gui.add_number("Seconds per transition", 2.0, min=0.1, max=60.0, step=0.1)
            self.save_path = gui.add_button("Save camera path")
        self.stats = gui.add_markdown("waiting for the first frame")
        for h in (self.output, self.scale, self.max_side, self.background):
            h.on_update(lambda _e: self.changed(settle=True))
        self.fov.on_update(self._on_fov)
        self.show_occupancy.on_update(lambda _e: v.toggle_occupancy(self))
        self.show_cameras.on_update(lambda _e: v.show_cameras(self.show_cameras.value))
        self.save_png.on_click(lambda _e: v.save_png(self))
        self.add_key.on_click(lambda _e: self.add_keyframe())
        self.clear_keys.on_click(lambda _e: self.keyframes.clear())
        self.save_path.on_click(lambda _e: v.save_camera_path(self))

    def _on_light(self, _event):
        self.light = LightSettings(float(self.theta.value), float(self.phi.value), float(self.intensity.value))
        self.changed(settle=True)

    def _on_fov(self, _event):
        self.client.camera.fov = math.radians(float(self.fov.value))  # the browser echoes a camera update

    def _on_camera(self, camera):
        with self.lock:
            self.camera = (np.array(camera.wxyz), np.array(camera.position), float(camera.fov),
                           int(camera.image_width), int(camera.image_height))
        self.changed(settle=False)

    def changed(self, settle: bool) -> None:
        """Something the picture depends on changed: a new version; settle=True (a control, not a drag)
        skips the low-resolution preview."""
        with self.lock:
            self.version += 1
            self.moved_at = 0.0 if settle else time.monotonic()
        self.viewer.wake()

    # -- what to render ------------------------------------------------------------------------------------
    def settings(self) -> dict:
        rgb = tuple(self.background.value)  # the run's own (exact, not 8-bit) background until changed
        bg = None if rgb == self.run_background else torch.tensor([c / 255.0 for c in rgb], dtype=torch.float32)
        return {"output": self.output.value, "scale": float(self.scale.value), "max_side": int(self.max_side.value),
                "background": bg, "light": self.light}

    def cameras(self, full: bool, camera=None):
        """gridnerf Cameras (one) of the tab's camera at its full or preview frame size."""
        wxyz, pos, fov, cw, ch = camera or self.camera
        s = self.settings()
        w, h = frame_size(cw, ch, s["max_side"], s["scale"])
        if not full:
            w, h = preview_size(w, h)
        return make_cameras(c2w_from_viser(wxyz, pos), fov, w, h)

    def add_keyframe(self) -> None:
        if self.camera is None:
            return
        wxyz, pos, fov, cw, ch = self.camera
        self.keyframes.append(Keyframe(c2w_from_viser(wxyz, pos), fov, cw / max(ch, 1)))
        self.client.add_notification("Keyframe added", f"{len(self.keyframes)} keyframes", auto_close_seconds=2.0)

    def move_to(self, c2w: np.ndarray, fov: float, target) -> None:
        """Put the tab's camera at an OpenGL c2w [4, 4] with vertical fov (radians), orbiting about the point
        where its view axis passes closest to `target` [3]."""
        from .camera import viser_from_c2w

        wxyz, pos = viser_from_c2w(c2w)
        r = quat_to_matrix(wxyz)
        dist = max(float(np.dot(np.asarray(target, dtype=np.float64) - pos, r[:, 2])), 1e-2)
        cam = self.client.camera
        with self.client.atomic():
            cam.position = pos
            cam.look_at = pos + dist * r[:, 2]
            cam.up_direction = -r[:, 1]
            cam.fov = fov
        self.fov.value = round(math.degrees(fov), 1)
