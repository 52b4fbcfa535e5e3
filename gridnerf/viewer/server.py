"""The viewer: a viser server on one port, a ClientView per browser tab, and one render thread that serves
the tabs in turn, progressively: a preview (a quarter of the size a side) while the camera moves, the full
frame once it has been still for SETTLE seconds. A frame renders in slices, each a device turn of the gate
(gate.py); between slices a stale frame (camera moved, tab closed) is dropped, so a tab that leaves
mid-render costs at most one slice."""
from __future__ import annotations

import contextlib
import io
import math
import socket
import threading
import time
from pathlib import Path


from ..errors import ConfigError
from .camera import camera_path_dict
from .controls import ClientView
from .frames import HEAD_OUTPUTS, OUTPUTS, FieldView, FrameJob
from .gate import Closed, ViewGate
from .scene import add_frusta, add_scene_box, occupied_cells, up_direction

SETTLE = 0.25  # seconds without camera motion before the full-resolution frame
PORT_TRIES = 20


def free_port(host: str, port: int, tries: int = PORT_TRIES) -> int:
    """`port` if nothing listens there on `host`, else the next free one (up to `tries` ports on);
    ConfigError if none is free or the host cannot be listened on."""
    last = None
    for p in range(port, port + tries):
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
            try:
                s.bind((host, p))
                return p
            except socket.gaierror as e:
                raise ConfigError(f"--host {host}: not an address to listen on ({e.strerror})") from None
            except OSError as e:
                last = e
                if e.errno not in (98, 48, 10048):  # EADDRINUSE (Linux, macOS, Windows)
                    raise ConfigError(f"--host {host} --port {p}: cannot listen there ({e.strerror})") from None
    raise ConfigError(f"ports {port}-{port + tries - 1} on {host} are all in use ({last.strerror if last else ''}); "
                      f"choose another --port")


class FixedSource:
    """Frames of a loaded run: its own field, never changing."""

    def __init__(self, view: FieldView):
        self.view = view
        self.has_head = view.head is not None

    def frame_view(self) -> FieldView:
        return self.view

    def stats(self) -> str:
        return f"step {self.view.step_index}"


class Viewer:
    """Serve `trainer`'s field at http://host:port. source.frame_view() gives the FieldView of a new frame
    (called inside a turn of `gate`); run (a RunDir or None) is where saved PNGs and camera paths go."""

    def __init__(self, trainer, source, gate=None, host: str = "127.0.0.1", port: int = 7007, run=None,
                 refresh: float | None = None, title: str = "gridnerf"):
        import viser

        self.trainer, self.source, self.run = trainer, source, run
        self.gate = gate or ViewGate()
        self.refresh = refresh  # training: re-render a still view every `refresh` seconds
        self.requested_port = port
        self.port = free_port(host, port)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's own banner: the caller prints the URL
            self.server = viser.ViserServer(host=host, port=self.port, label=title, verbose=False)
        self.port = self.server.get_port()  # viser moves on itself if the port was taken meanwhile
        self.host = host
        shown = "localhost" if host in ("0.0.0.0", "::") else (f"[{host}]" if ":" in host else host)
        self.url = f"http://{shown}:{self.port}"
        self.has_head = bool(source.has_head)
        self.outputs = list(OUTPUTS + (HEAD_OUTPUTS if self.has_head else ()))
        self.background = [float(c) for c in trainer.background.cpu()]
        self.max_side = 512 if trainer.device.type == "cuda" else 256
        self.clients: dict[int, ClientView] = {}
        self._clients_lock = threading.Lock()
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self._rate = None  # rays per second of recent slices
        self.frames_rendered = 0
        self.frames_dropped = 0  # stale frames abandoned between slices (camera moved, tab closed)
        self.rendering = None  # the ClientView whose frame is being rendered
        self._closed = False
        self._saved = 0
        self._setup_scene(trainer)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._thread = threading.Thread(target=self._loop, name="gridnerf-viewer", daemon=True)
        self._thread.start()

    # -- scene ---------------------------------------------------------------------------------------------
    def _setup_scene(self, trainer):
        split = trainer.scene.train
        cams = split.cameras
        up = up_direction(cams)
        self.server.scene.set_up_direction(tuple(float(u) for u in up))
        box = trainer.space.world_aabb  # the world region the field stands for (scene.space)
        self.box = add_scene_box(self.server, box.cpu().numpy())
        self.centre = (0.5 * (box[0] + box[1])).double().cpu().numpy()
        self.frusta = add_frusta(self.server, split, box, on_click=self._frustum_clicked)
        fy, h = float(cams.intrinsics[0, 1]), cams.height
        self.initial_fov = 2.0 * math.atan(0.5 * h / fy)
        ic = self.server.initial_camera
        ic.position = tuple(float(x) for x in cams.c2w[0, :3, 3])
        ic.look_at = tuple(float(x) for x in self.centre)
        ic.up = tuple(float(u) for u in up)
        ic.fov = self.initial_fov

    def _frustum_clicked(self, event, i: int) -> None:
        cams = self.trainer.scene.train.cameras
        cv = self.clients.get(event.client_id)
        if cv is not None:
            fov = 2.0 * math.atan(0.5 * cams.height / float(cams.intrinsics[i, 1]))
            cv.move_to(cams.c2w[i].double().cpu().numpy(), fov, self.centre)

    def show_cameras(self, visible: bool) -> None:
        for h in self.frusta:
            h.visible = visible

    def toggle_occupancy(self, cv: ClientView) -> None:
        """Show or hide the occupied cells for one tab (computed from the frame's field, in a turn)."""
        if cv.occupancy is not None:
            cv.occupancy.remove()
            cv.occupancy = None
        if not cv.show_occupancy.value:
            return
        try:
            with self.gate.turn():
                pts, size = occupied_cells(self.source.frame_view(), self.trainer.cfg.occupancy.resolution,
                                           self.trainer.cfg.occupancy.threshold)
        except Closed:
            return
        cv.occupancy = cv.client.scene.add_point_cloud("/occupancy", pts, (230, 80, 60),
                                                       point_size=float(size.min()) * 0.7, point_shape="square")

    # -- clients -------------------------------------------------------------------------------------------
    def _connect(self, client) -> None:
        cv = ClientView(client, self)
        with self._clients_lock:
            self.clients[client.client_id] = cv
        self.wake()

    def _disconnect(self, client) -> None:
        with self._clients_lock:
            cv = self.clients.pop(client.client_id, None)
        if cv is not None:
            cv.gone = True

    def wake(self) -> None:
        with self._wake:
            self._wake.notify_all()

    # -- the render loop -----------------------------------------------------------------------------------
    def _pick(self):
        """(ClientView, full?, version, camera) of the next frame to render, or None."""
        now = time.monotonic()
        with self._clients_lock:
            views = list(self.clients.values())
        views.sort(key=lambda cv: cv.shown_at)  # the tab served longest ago first
        for cv in views:
            with cv.lock:
                if cv.camera is None or cv.gone:
                    continue
                version, camera, moving = cv.version, cv.camera, now - cv.moved_at < SETTLE
            shown_version, shown_full = cv.shown
            if shown_version != version:
                return cv, not moving, version, camera
            if not shown_full and not moving:
                return cv, True, version, camera
            if self.refresh is not None and shown_full and now - cv.shown_at >= self.refresh:
                return cv, True, version, camera
        return None

    def _loop(self) -> None:
        while not self._stop.is_set():
            job = self._pick()
            if job is None:
                with self._wake:
                    self._wake.wait(0.05)
                continue
            self.rendering = job[0]
            try:
                self._render(*job)
            except Closed:
                continue
            except Exception as e:  # noqa: BLE001 - a frame that fails must not end the viewer
                cv = job[0]
                cv.shown = (job[2], True)
                cv.shown_at = time.monotonic()
                cv.stats.content = f"**render failed**: {type(e).__name__}: {' '.join(str(e).split())[:200]}"
            finally:
                self.rendering = None

    def _stale(self, cv: ClientView, version: int) -> bool:
        return self._stop.is_set() or cv.gone or cv.version != version

    def _slice_rays(self) -> int:
        target = 0.05 if self.refresh is not None else 0.1  # seconds a slice (training: shorter turns)
        if self._rate is None:
            return 4096
        return int(min(1 << 18, max(256, self._rate * target)))

    def _render(self, cv: ClientView, full: bool, version: int, camera) -> None:
        s = cv.settings()
        cams = cv.cameras(full, camera)
        t_start = time.perf_counter()
        busy = 0.0
        job = None
        while job is None or not job.done:
            if self._stale(cv, version):
                self.frames_dropped += 1
                return
            with self.gate.turn():
                t0 = time.perf_counter()
                if job is None:
                    job = FrameJob(self.source.frame_view(), cams, s["output"], s["background"], s["light"])
                n = self._slice_rays()
                job.step(n)
                dt = time.perf_counter() - t0
            busy += dt
            rate = n / max(dt, 1e-6)
            self._rate = rate if self._rate is None else 0.7 * self._rate + 0.3 * rate
        img = job.image()
        if cv.gone or self._stop.is_set():
            return
        try:
            cv.client.scene.set_background_image(img, format="png" if full else "jpeg", jpeg_quality=85)
        except Exception:  # noqa: BLE001 - the tab left just now: nothing to show it
            if cv.gone:
                return
            raise
        cv.shown = (version, full)
        cv.shown_at = time.monotonic()
        self.frames_rendered += 1
        if full:
            cv.frame, cv.frame_cameras, cv.frame_seconds = img, cams, busy
            cv.frames += 1
        wall = time.perf_counter() - t_start
        cv.stats.content = (f"{'frame' if full else 'preview'} {cams.width}x{cams.height}: render {1e3 * busy:.0f} ms"
                            f" (wall {1e3 * wall:.0f} ms)  \n{self.source.stats()}")

    # -- saving --------------------------------------------------------------------------------------------
    def _out_dir(self) -> Path | None:
        if self.run is None:
            return None
        d = Path(self.run.path) / "viewer"
        d.mkdir(parents=True, exist_ok=True)
        return d

    def save_png(self, cv: ClientView) -> Path | None:
        """The tab's last full frame -> a download in the browser and RUN/viewer/view_NNN.png."""
        import imageio.v3 as iio

        from ..files import atomic_write_bytes

        if cv.frame is None:
            cv.client.add_notification("No frame yet", "wait for the full-resolution frame", auto_close_seconds=3.0)
            return None
        data = iio.imwrite("<bytes>", cv.frame, extension=".png")
        self._saved += 1
        name = f"view_{self._saved:03d}.png"
        cv.client.send_file_download(name, data)
        out = self._out_dir()
        if out is not None:
            atomic_write_bytes(out / name, data)
            return out / name
        return None

    def save_camera_path(self, cv: ClientView) -> Path | None:
        """The tab's keyframes (its current view if none) as nerfstudio's camera_path.json, at the tab's full
        frame size -> a download and RUN/viewer/camera_path.json."""
        import json

        from ..files import atomic_write_bytes

        if not cv.keyframes:
            cv.add_keyframe()
        if not cv.keyframes:
            return None
        w, h = cv.cameras(True).width, cv.cameras(True).height
        data = json.dumps(camera_path_dict(cv.keyframes, w, h, 24, float(cv.transition.value)), indent=1).encode()
        cv.client.send_file_download("camera_path.json", data)
        out = self._out_dir()
        if out is None:
            return None
        atomic_write_bytes(out / "camera_path.json", data)
        cv.client.add_notification("Camera path saved", f"{out / 'camera_path.json'}: render it with gridnerf "
                                   f"render {self.run.path} --path {out / 'camera_path.json'} --video out.mp4",
                                   auto_close_seconds=10.0)
        return out / "camera_path.json"

    # -- lifetime ------------------------------------------------------------------------------------------
    def wait(self, max_seconds: float | None = None) -> None:
        """Serve until max_seconds have passed (None: until stopped or Ctrl-C)."""
        end = None if max_seconds is None else time.monotonic() + max_seconds
        while not self._stop.is_set() and (end is None or time.monotonic() < end):
            time.sleep(0.1)

    def close(self) -> None:
        """Stop rendering (an unfinished turn ends first) and the server (again: nothing)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self.gate.close()
        self.wake()
        self._thread.join(timeout=10.0)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped" line
            self.server.stop()
