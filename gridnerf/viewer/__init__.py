"""A live web viewer (viser) of a run's radiance field: `gridnerf view RUN` and `gridnerf train --viewer`.

camera.py: browser (viser, OpenCV) <-> gridnerf (OpenGL) cameras and nerfstudio's camera_path.json;
frames.py: FieldView (what frames render from) and FrameJob (a frame in slices, by render_rays);
gate.py: the device turns (ViewGate, TrainGate: at step boundaries, within a render budget);
scene.py: scene box, training frusta, occupied cells; controls.py: a tab's camera and panel (ClientView);
server.py: Viewer (the server and its render loop); training.py: TrainingViewer.
Only camera.py is imported without the `viewer` extra (viser): `gridnerf render --path` needs it.
"""
from __future__ import annotations


def open_viewer(trainer, run=None, host: str = "127.0.0.1", port: int = 7007, head=None):
    """A Viewer of a loaded run (trainer from cli.runs.load_run), serving until close()."""
    from .frames import FieldView
    from .server import FixedSource, Viewer

    return Viewer(trainer, FixedSource(FieldView.of(trainer, head=head)), None, host, port, run=run)


__all__ = ["open_viewer"]
