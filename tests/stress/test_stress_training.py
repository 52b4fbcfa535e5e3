"""Stress tests (issue 6, reliability half, item 2): long training under hostile settings, and the
non-finite guards of the Trainer.

- Long run: the procedural scene, lr_grid 5 (25x the tiny preset) and a grid warm-started with huge
  densities (field.density_shift = 1e6: softplus gives ~1e6 everywhere at step 0). Every step's loss, the
  parameters and Adam's moments stay finite, no step is skipped, and the occupancy grid never empties
  (occupied fraction > 0 after every update). CI: 1000 steps (~15 s on one CPU thread);
  `--stress-long`: 10000 steps.
- Guard: a NaN put into a parameter makes that step's loss non-finite; the update is skipped on device
  (parameters and Adam state unchanged), Progress logs the first skipped step once with its number, and a
  persistent non-finite loss (10 steps in a row) stops `gridnerf train` with exit 2, the 'training diverged'
  one-liner and the last periodic checkpoint of a finite step intact, finite and loadable by `gridnerf eval`.
"""
from __future__ import annotations

import io
import os
from contextlib import redirect_stderr, redirect_stdout

import pytest
import torch

from gridnerf import cli
from gridnerf.checkpoint import load_checkpoint
from gridnerf.configfile import resolve_config
from gridnerf.train import Trainer

HOT = ["train.lr_grid=5", "field.density_shift=1e6", "scene.n_train=4"]
SMALL = ["scene.n_train=4"]


@pytest.fixture(autouse=True)
def one_thread(monkeypatch):
    """Small tensors: one intra-op thread is as fast, and far faster on a busy 2-core machine."""
    old = torch.get_num_threads()
    monkeypatch.setenv("GRIDNERF_THREADS", "1")
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def gridnerf(*args):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = cli.main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


def all_finite(tensors) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors if torch.is_tensor(t) and t.is_floating_point())


def optimizer_tensors(tr):
    return [v for st in tr.optimizer.state.values() for v in st.values() if torch.is_tensor(v)]


# --------------------------------------------------------------------------- long run

def _hot_run(steps: int, record):
    cfg = resolve_config("tiny", HOT + [f"train.steps={steps}"])
    tr = Trainer(cfg)
    assert tr.estimator is not None
    # the warm start really is huge: ~1e6 at every point of the box
    with torch.no_grad():
        lo, hi = tr.aabb[0], tr.aabb[1]
        x = lo + (hi - lo) * torch.rand(4096, 3, generator=torch.Generator().manual_seed(0))
        assert float(tr.field.density(x).min()) > 5e5
    every = cfg.occupancy.update_every
    losses, occupied = [], []
    for _ in range(steps):
        updating = tr.global_step % every == 0
        losses.append(tr.step())
        if updating:
            occupied.append(tr.estimator.occupied_fraction())
            assert occupied[-1] > 0, f"occupancy grid emptied at step {tr.global_step - 1}"
        if tr.global_step % 100 == 0:
            assert all_finite(tr.field.parameters()), f"non-finite parameter by step {tr.global_step}"
    losses = torch.stack(losses)
    record.tensors(losses, *tr.field.parameters(), *optimizer_tensors(tr), tr.estimator.density)
    record.example(steps)
    bad = (~torch.isfinite(losses)).nonzero().flatten().tolist()
    assert not bad, f"non-finite loss at steps {bad[:10]}"
    assert all_finite(tr.field.parameters()) and all_finite(optimizer_tensors(tr))
    assert all_finite([tr.estimator.density, tr.estimator.threshold])
    assert tr.check_health() == (0, -1)  # nothing was skipped
    assert len(occupied) == -(-steps // every) and min(occupied) > 0
    # it still learns despite the start: the loss falls well below its first value
    assert float(losses[-50:].mean()) < 0.5 * float(losses[:5].mean())
    return losses, occupied


def test_high_lr_huge_density_stays_finite(record):
    _hot_run(1000, record)


@pytest.mark.stress_long
def test_high_lr_huge_density_stays_finite_long(record):
    _hot_run(10000, record)


# --------------------------------------------------------------------------- guards

def _state(tr):
    params = {f"p{i}": p.detach().clone() for i, p in enumerate(tr.field.parameters())}
    moments = {f"o{i}": v.detach().clone() for i, v in enumerate(optimizer_tensors(tr))}
    return {**params, **moments}


def _assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, equal_nan=True, msg=f"{k} changed")


def test_nan_parameter_skips_the_step_and_is_logged_once():
    from gridnerf.progress import Progress

    cfg = resolve_config("tiny", SMALL + ["train.steps=40"])
    tr = Trainer(cfg)
    lines = []
    progress = Progress(tr, 40, log_every=4, log=lines.append, enable=False)
    bias = tr.field.density_net[0].bias
    poisoned = (6, 13, 14)
    try:
        while tr.global_step < 40:
            step = tr.global_step
            if step in poisoned:
                keep = float(bias.detach()[0])
                with torch.no_grad():
                    bias[0] = float("nan")
                before = _state(tr)
            loss = tr.step()
            if step in poisoned:
                assert not torch.isfinite(loss)
                _assert_same(before, _state(tr))  # the update was skipped: params and Adam state untouched
                with torch.no_grad():
                    bias[0] = keep
            else:
                assert torch.isfinite(loss), step
            progress(tr, loss)
    finally:
        progress.close()
    assert tr.check_health() == (len(poisoned), poisoned[0])
    skipped = [ln for ln in lines if "non-finite" in ln]
    assert len(skipped) == 1, lines
    assert skipped[0].startswith(f"step {poisoned[0]}: ") and "update skipped" in skipped[0]
    assert all_finite(tr.field.parameters())


def test_persistent_non_finite_loss_stops_the_run(tmp_path, monkeypatch):
    """From step 50 every target colour is NaN (a data-side fault: parameters stay finite). The run must
    stop at the first health check (log or checkpoint point) after 10 skipped steps in a row (step 60, a
    checkpoint point: checkpoint_every 30), exit 2 with one line naming step 50, write no checkpoint over
    the last finite one (step 30), mark metrics.json diverged, and the kept checkpoint must load."""
    start = 50
    orig = Trainer.sample_batch

    def sample_batch(self, n_rays):
        o, d, target, background = orig(self, n_rays)
        if self.global_step >= start:
            target = torch.full_like(target, float("nan"))
        return o, d, target, background

    monkeypatch.setattr(Trainer, "sample_batch", sample_batch)
    run = tmp_path / "run"
    rc, out, err = gridnerf("train", "--config", "tiny", "--no-progress", "--steps", 400, "--set",
                            "train.checkpoint_every=30", "--set", "scene.n_train=4", "--out", run)
    assert rc == 2, (out, err)
    assert "Traceback" not in err
    errors = [ln for ln in err.splitlines() if ln.startswith("gridnerf: error:")]
    assert len(errors) == 1, err
    assert f"training diverged at step {start}:" in errors[0] and "10 steps in a row" in errors[0]
    assert f"the last finite checkpoint {run / 'checkpoint.pt'} (step 30) is kept" in errors[0]
    import json

    assert json.loads((run / "metrics.json").read_text())["diverged"]["checkpoint_step"] == 30
    log = (run / "train.log").read_text()
    assert f"diverged: training diverged at step {start}" in log, log
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["global_step"] == 30
    assert all_finite(state["field"].values())
    monkeypatch.undo()
    rc, out, err = gridnerf("eval", run, "--max-views", 1)
    assert rc == 0, err
    assert "(step 30)" in out
