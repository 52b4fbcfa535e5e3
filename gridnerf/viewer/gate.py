"""Who may use the device when: the viewer's render thread takes short turns, never alongside a training step.

Kernel launches are not thread-safe (ops.launch re-points one cached launch command per kernel), so every
piece of the viewer's device work runs inside a turn. ViewGate (a loaded run, nothing trains): a lock.
TrainGate (`gridnerf train --viewer`): the training thread hands out turns at step boundaries only, while
its render budget allows (a leaky bucket: `fraction` of the training time, at most `burst` seconds saved
up), and waits for the turn to end; the step itself is never interrupted and the training state is only
read (frames are rendered from a snapshot taken in a turn), so training computes exactly what it would
without the viewer.
"""
from __future__ import annotations

import contextlib
import threading
import time


class Closed(Exception):
    """The gate was closed (training over, or the viewer stopping): no more turns."""


class ViewGate:
    """Turns for a loaded run: a plain lock (the render thread and GUI callbacks take turns)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.render_seconds = 0.0

    @contextlib.contextmanager
    def turn(self, timeout: float = 5.0):
        deadline = time.monotonic() + timeout
        while not self._lock.acquire(timeout=0.05):
            if self._closed.is_set() or time.monotonic() > deadline:
                raise Closed
        t0 = time.perf_counter()
        try:
            if self._closed.is_set():
                raise Closed
            yield
        finally:
            self.render_seconds += time.perf_counter() - t0
            self._lock.release()

    def close(self) -> None:
        self._closed.set()


class TrainGate:
    """Turns handed out by the training thread at step boundaries (call boundary() there), at most
    `fraction` of the training time on average, `burst` seconds at most in a row of saved-up budget."""

    def __init__(self, fraction: float = 0.1, burst: float = 0.5, max_turn: float = 30.0):
        self.fraction, self.burst, self.max_turn = fraction, burst, max_turn
        self._cond = threading.Condition()
        self._one = threading.Lock()  # one requester at a time (the render loop, a GUI callback)
        self._state = "idle"  # idle -> wanted (render thread) -> granted (training thread) -> idle
        self._closed = False
        self._credit = 0.0
        self._last = time.perf_counter()
        self.render_seconds = 0.0  # time the training thread spent lending the device
        self.turns = 0

    def boundary(self) -> None:
        """Training thread, between two steps: lend the device for one turn if one is wanted and the
        budget allows, and wait (bounded by max_turn) until it ends."""
        now = time.perf_counter()
        self._credit = min(self.burst, self._credit + self.fraction * (now - self._last))
        self._last = now
        if self._credit <= 0.0 or self._state != "wanted":  # a racy read: the lock is taken below
            return
        with self._cond:
            if self._state != "wanted" or self._closed:
                return
            self._state = "granted"
            self._cond.notify_all()
            self._cond.wait_for(lambda: self._state != "granted", self.max_turn)
        end = time.perf_counter()
        self._credit -= end - now  # a turn earns no budget: rendering <= fraction of the training time
        self._last = end
        self.render_seconds += end - now
        self.turns += 1

    @contextlib.contextmanager
    def turn(self, timeout: float = 60.0):
        """Render thread: wait (bounded) for the training thread to lend the device, use it, hand it back.
        Closed when the gate closes or no turn came within `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while not self._one.acquire(timeout=0.05):
            if self._closed or time.monotonic() > deadline:
                raise Closed
        try:
            with self._cond:
                if self._closed:
                    raise Closed
                self._state = "wanted"
                left = max(0.0, deadline - time.monotonic())
                if not self._cond.wait_for(lambda: self._state == "granted" or self._closed, left) \
                        or self._state != "granted":
                    self._state = "idle"
                    raise Closed
            try:
                yield
            finally:
                with self._cond:
                    self._state = "idle"
                    self._cond.notify_all()
        finally:
            self._one.release()

    def close(self) -> None:
        """No more turns (training is over: the trainer goes on to save and evaluate without the viewer)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
