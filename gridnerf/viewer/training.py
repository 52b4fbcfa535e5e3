"""`gridnerf train --viewer`: the viewer of a run that is training. Frames come from snapshots of the field
(and estimator, and visibility head) copied in a device turn, which the training thread lends at step
boundaries within the render budget (gate.TrainGate); the stats (step, loss, PSNR, samples/s) are the ones
the progress bar already read, taken at its log steps (no host sync of the viewer's own)."""
from __future__ import annotations

import math
import time

from .frames import FieldView
from .gate import TrainGate
from .server import Viewer

REFRESH = 2.0  # seconds: a still view is re-rendered (from a fresh snapshot) this often


class TrainingSource:
    """Snapshots of a training run's field, renewed when REFRESH seconds old (always inside a turn)."""

    def __init__(self, trainer):
        self.trainer = trainer
        self.has_head = getattr(trainer, "visibility", None) is not None
        self.view = None
        self.taken = -math.inf
        self.snapshots = 0
        self.live = {"step": int(trainer.global_step)}
        self.occupied = None

    def frame_view(self) -> FieldView:
        if self.view is None or time.monotonic() - self.taken >= REFRESH:
            tr = self.trainer
            head = tr.visibility.head if self.has_head else None
            self.view = FieldView.of(tr, head=head, snapshot=True)
            self.taken = time.monotonic()
            self.snapshots += 1
            est = self.view.estimator
            self.occupied = float(est.occupied_fraction()) if est is not None else None  # the copy's: in a turn
        return self.view

    def stats(self) -> str:
        s = self.live
        parts = [f"training step {s['step']}"]
        if "loss" in s:
            parts.append(f"loss {s['loss']:.3g}, PSNR {s['psnr']:.2f} dB, {s['samples_per_s'] / 1e6:.2f} M samples/s")
        if self.occupied is not None:
            parts.append(f"occupied {100 * self.occupied:.1f}% of cells")
        if self.view is not None:
            parts.append(f"(view of step {self.view.step_index})")
        return "  \n".join(parts)


class TrainingViewer:
    """The viewer of a training run: on_step(trainer, progress) at every step boundary, close() at the end."""

    def __init__(self, trainer, run=None, host: str = "127.0.0.1", port: int = 7007, fraction: float = 0.1):
        self.gate = TrainGate(fraction)
        self.source = TrainingSource(trainer)
        self.viewer = Viewer(trainer, self.source, self.gate, host, port, run=run, refresh=REFRESH,
                             title="gridnerf (training)")
        self.url, self.port = self.viewer.url, self.viewer.port
        self.t0 = time.perf_counter()

    def on_step(self, trainer, progress=None) -> None:
        live = self.source.live
        live["step"] = int(trainer.global_step)
        if progress is not None and math.isfinite(progress.last_loss) and \
                (trainer.global_step % progress.log_every == 0 or trainer.global_step >= progress.total):
            loss = progress.last_loss  # read by progress.report at this very step
            live.update(loss=loss, psnr=-10.0 * math.log10(max(loss, 1e-12)),
                        samples_per_s=progress.stats()["samples_per_s"])
        self.gate.boundary()

    def close(self) -> str:
        """Stop serving; a summary line for the run's log."""
        self.viewer.close()
        wall = max(time.perf_counter() - self.t0, 1e-9)
        return (f"viewer: {self.viewer.frames_rendered} frames, {self.gate.turns} turns, "
                f"{self.gate.render_seconds:.2f} s lent to rendering ({100 * self.gate.render_seconds / wall:.1f}% "
                f"of {wall:.1f} s)")
