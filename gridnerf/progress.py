"""Training progress: a tqdm bar (step, loss, PSNR, rays/s, samples/s, ETA) and RUN/train.log lines.

The loss lives on the device; it is read (one host sync) only every `log_every` steps, outside
Trainer.step(). The bar itself advances every step (tqdm throttles redraws).
"""
from __future__ import annotations

import math
import shutil
import sys
import time

import torch


class SampleCounter:
    """Counts the samples the field is queried with during training, for samples/s, without host sync:

    - `trainer.last_n_samples` (int or device tensor) when the Trainer provides it;
    - else the occupancy estimator's `demand` (device tensor, capped at its sample buffer) when there is one;
    - else it wraps `field.query` on the instance (x.shape[0] is a host number) until `close()`.
    """

    def __init__(self, trainer):
        self.trainer = trainer
        self.total = 0
        self._field = None
        est = getattr(trainer, "estimator", None)
        if hasattr(trainer, "last_n_samples"):
            self.mode = "trainer"
        elif est is not None and torch.is_tensor(getattr(est, "demand", None)):
            self.mode = "estimator"
        else:
            self.mode = "query"
            field = trainer.field
            inner = field.query

            def query(x, d, *args, **kwargs):
                if field.training:
                    self.total += int(x.shape[0])
                return inner(x, d, *args, **kwargs)

            field.query = query
            self._field = field

    def step(self):
        if self.mode == "trainer":
            self.total = self.total + self.trainer.last_n_samples
        elif self.mode == "estimator":
            est = self.trainer.estimator
            cap = getattr(est, "max_samples", None)
            d = est.demand if cap is None else torch.clamp(est.demand, max=cap)
            self.total = self.total + d  # a device tensor: summed there, read in read()

    def read(self) -> int:
        return int(self.total)

    def close(self):
        if self._field is not None:
            self._field.__dict__.pop("query", None)
            self._field = None

def _si(x: float) -> str:
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= div:
            return f"{x / div:.2f}{unit}"
    return f"{x:.0f}"


class Progress:
    """Callback for Trainer.train(callback=...): bar + log lines. `check()` hooks (e.g. an interrupt
    flag) run after each step, at a consistent state."""

    def __init__(self, trainer, total_steps: int, log_every: int, log=None, enable: bool = True,
                 check=None, on_step=None):
        from tqdm import tqdm

        self.trainer = trainer
        self.total = total_steps
        self.log_every = max(1, log_every)
        self.reported_non_finite = 0
        self.log = log
        self.check = check
        self.on_step = on_step
        self.start_step = trainer.global_step
        self.t0 = time.perf_counter()
        self.samples = SampleCounter(trainer)
        self.last_loss = math.nan
        self.rays = 0
        tty = sys.stderr.isatty()
        cols = shutil.get_terminal_size((0, 0)).columns if tty else 0  # 0: a pty without a size
        self.bar = tqdm(total=total_steps, initial=trainer.global_step, unit="step", disable=not enable,
                        dynamic_ncols=cols > 0, ncols=None if cols > 0 else 120,
                        mininterval=0.1 if tty else 2.0, file=sys.stderr, leave=tty,
                        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]")

    def __call__(self, trainer, loss: torch.Tensor):
        step = trainer.global_step
        self.samples.step()
        budget = getattr(trainer, "budget", None)
        self.rays += budget.last_rays if budget is not None else trainer.cfg.train.batch_rays
        self.bar.update(step - self.bar.n)
        if step % self.log_every == 0 or step >= self.total:
            self.report(loss)
        if self.on_step is not None:
            self.on_step(trainer)
        if self.check is not None:
            self.check()

    def stats(self) -> dict:
        dt = max(time.perf_counter() - self.t0, 1e-9)
        return {"rays_per_s": self.rays / dt, "samples_per_s": self.samples.read() / dt}

    def report(self, loss: torch.Tensor):
        value = float(loss)  # the one host sync per log_every steps
        self.last_loss = value
        skipped, first = self.trainer.check_health()  # raises once the run has diverged
        if skipped > self.reported_non_finite:
            if self.log is not None and self.reported_non_finite == 0:
                self.log(f"step {first}: non-finite loss or gradient, update skipped "
                         "(further skips are counted, not logged)")
            self.reported_non_finite = skipped
        psnr = -10.0 * math.log10(max(value, 1e-12))
        s = self.stats()
        self.bar.set_postfix_str(f"loss {value:.2e}, psnr {psnr:.2f}, rays/s {_si(s['rays_per_s'])}, "
                                 f"samples/s {_si(s['samples_per_s'])}", refresh=False)
        if self.log is not None:
            self.log(f"step {self.trainer.global_step}/{self.total} loss {value:.6g} psnr {psnr:.3f} "
                     f"rays/s {s['rays_per_s']:.0f} samples/s {s['samples_per_s']:.0f} "
                     f"grid {'x'.join(map(str, self.trainer.field.resolution))}")

    def close(self):
        self.samples.close()
        self.bar.close()
