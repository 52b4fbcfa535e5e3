"""Issue 18, runs: one writer a run directory (items 1, 6), divergence (2), NaN never a success (3),
checkpoints that are refused (2, 6), exit codes that mean one thing (7).

The lock cases use real processes: a small holder process (gridnerf/files.py loaded on its own, so it
starts in milliseconds) or two real `gridnerf train` processes; the divergence case is a real CPU run at
a learning rate of 1e6.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from gridnerf.checkpoint import load_checkpoint
from gridnerf.files import LOCK_NAME, DirLock, LockHeld

from helpers import HostSyncGuard, assert_error, gridnerf, snapshot

pytestmark = pytest.mark.usefixtures("one_cli_thread")

REPO = Path(__file__).resolve().parents[1]
TINY = ["--config", "tiny", "--no-progress"]
FILES_PY = REPO / "gridnerf" / "files.py"
# A process that takes a folder's lock and keeps it (files.py alone: no torch to import).
HOLDER = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("gridnerf_files", sys.argv[1])
files = importlib.util.module_from_spec(spec)
spec.loader.exec_module(files)
files.DirLock(sys.argv[2]).acquire()
print("held", flush=True)
time.sleep(600)
"""


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "tiny"
    rc, out, err = gridnerf("train", *TINY, "--set", "scene.n_train=4", "--steps", "20", "--out", run)
    assert rc == 0, err
    return run


@pytest.fixture
def run(tiny_run, tmp_path):
    """A fresh copy of the tiny run."""
    return Path(shutil.copytree(tiny_run, tmp_path / "run"))


@contextlib.contextmanager
def holder(folder: Path):
    """A real process holding folder's lock until the block ends (then SIGKILLed: its lock file stays)."""
    folder.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(FILES_PY), str(folder)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        proc.kill()
        proc.wait()


# --------------------------------------------------------------------------- item 1: run locks

def _command(name: str, run: Path) -> tuple[list, Path]:
    """(argv, the folder it locks) of a command writing into run."""
    return {
        "train-new": (["train", *TINY, "--steps", "5", "--out", run], run),
        # a run that exists (without --resume): being written is the reason given, not what it holds so far
        "train-existing": (["train", *TINY, "--steps", "5", "--out", run], run),
        "train-resume": (["train", "--no-progress", "--out", run, "--resume", "--steps", "25"], run),
        "distill": (["distill", run, "--steps", "1", "--eval-pairs", "16"], run),
        "relight": (["relight", run, "--light", "dir:45,30", "--visibility", "march", "--max-views", "1"],
                    run / "renders"),
        "render": (["render", run, "--max-views", "1", "--no-progress"], run / "renders"),
    }[name]


@pytest.mark.parametrize("name", ["train-new", "train-existing", "train-resume", "distill", "relight", "render"])
def test_second_writer_is_refused_and_touches_nothing(run, tmp_path, name):
    if name == "train-new":
        run = tmp_path / "fresh"  # an empty folder whose lock another process holds
    argv, locked = _command(name, run)
    with holder(locked) as proc:
        before = snapshot(run)
        line = assert_error(gridnerf(*argv), f"{locked} is being written by pid {proc.pid} (started ")
        assert snapshot(run) == before
        assert LOCK_NAME not in line.replace(f"{locked} ", "")  # the folder is named, not its lock file


def test_stale_lock_of_a_dead_process_is_taken_over_with_a_warning(run):
    with holder(run) as proc:
        pid = proc.pid
    assert (run / LOCK_NAME).is_file()  # SIGKILL left the lock file behind
    rc, out, err = gridnerf("train", "--no-progress", "--out", run, "--resume", "--steps", "22")
    assert rc == 0, err
    assert f"gridnerf: warning: {run}: taking over the lock of pid {pid}" in err
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 22
    assert not (run / LOCK_NAME).exists()  # released at the end of the command


def test_render_may_run_while_the_run_is_trained(run):
    """The run's lock (a training) does not block writing RUN/renders (render holds that folder's own)."""
    with holder(run):
        rc, out, err = gridnerf("render", run, "--max-views", "1", "--no-progress")
    assert rc == 0, err
    assert (run / "renders" / "test_000.png").is_file()


def test_lock_in_process_and_release():
    """flock is per open file: a second DirLock in the same process is refused too; release removes the file."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        with DirLock(d) as lock:
            assert (Path(d) / LOCK_NAME).read_text().startswith(f"pid {os.getpid()}\n")
            with pytest.raises(LockHeld, match=f"being written by pid {os.getpid()}"):
                DirLock(d).acquire()
            assert lock.held
        assert not (Path(d) / LOCK_NAME).exists()
        DirLock(d).acquire().release()  # free again


def test_failed_lock_removes_the_folders_it_made(tmp_path, monkeypatch):
    from gridnerf.errors import GridNerfError
    from gridnerf.rundir import RunDir

    def refuse(self):
        raise LockHeld(self.folder, 12345, "2026-01-01 00:00:00")

    monkeypatch.setattr(DirLock, "acquire", refuse)
    (tmp_path / "a").mkdir()
    with pytest.raises(GridNerfError, match="being written by pid 12345"):
        RunDir(tmp_path / "a" / "b" / "c").lock()
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a"]  # b and c made, then removed; a was there


@pytest.mark.slow
def test_two_trainings_into_one_out_a_second_apart(tmp_path):
    """Two real `gridnerf train` processes into one --out, started a second apart: the one that gets the
    lock trains (here until its SIGINT: checkpoint, exit 130), the other exits 2 with one line naming the
    winner's pid, having touched nothing: the run is the winner's alone."""
    out = tmp_path / "run"
    env = dict(os.environ, GRIDNERF_THREADS="1")
    argv = [sys.executable, "-m", "gridnerf", "train", *TINY, "--steps", "100000", "--out", str(out)]
    spawn = lambda: subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
    procs = [spawn()]
    time.sleep(1.0)
    procs.append(spawn())
    try:
        deadline = time.time() + 240
        while all(p.poll() is None for p in procs) and time.time() < deadline:
            time.sleep(0.2)
        (loser,) = [p for p in procs if p.poll() is not None]
        (winner,) = [p for p in procs if p is not loser]
        lost = (loser.returncode, *loser.communicate())
        winner.send_signal(signal.SIGINT)
        won = (winner.wait(timeout=120), *winner.communicate())
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert_error(lost, f"{out} is being written by pid {winner.pid} (started ")
    assert won[0] == 130, won
    log = (out / "train.log").read_text()
    assert log.count(" start at step ") == 1, log
    assert load_checkpoint(out / "checkpoint.pt")["global_step"] > 0
    assert not (out / LOCK_NAME).exists()


# --------------------------------------------------------------------------- item 2: divergence

LR_1E6 = ["--set", "train.lr_grid=1e6", "--set", "train.lr_mlp=1e6"]


def test_divergence_stops_keeps_the_last_finite_checkpoint_and_marks_metrics(tmp_path):
    """A real CPU run at learning rate 1e6, a checkpoint every step: it stops with one line naming the step
    and the learning rate, exit 2; the checkpoint on disk is the last one of a finite step (it loads, with
    no NaN/inf), and metrics.json records the divergence. eval then never reports NaN as a success."""
    out = tmp_path / "run"
    line = assert_error(gridnerf("train", *TINY, *LR_1E6, "--steps", "60", "--set", "train.checkpoint_every=1",
                                 "--out", out), "training diverged at step", "learning rate", "train.lr_grid = 1e+06")
    marked = json.loads((out / "metrics.json").read_text())["diverged"]
    assert f"diverged at step {marked['step']}:" in line
    assert marked["checkpoint_step"] is not None and marked["checkpoint_step"] <= marked["step"] + 1
    assert f"checkpoint {out / 'checkpoint.pt'} (step {marked['checkpoint_step']}) is kept" in line
    state = load_checkpoint(out / "checkpoint.pt")  # refuses NaN/inf: the kept one is finite
    assert state["global_step"] == marked["checkpoint_step"]
    rc, o, err = gridnerf("eval", out)
    assert "nan" not in o.lower()
    if rc != 0:  # the kept (finite) checkpoint's renders may still be NaN: then an error, never exit 0
        assert_error((rc, o, err), "NaN/inf")
    assert "diverged" in (out / "train.log").read_text()


def test_divergence_without_checkpoints_writes_none(tmp_path):
    out = tmp_path / "run"
    assert_error(gridnerf("train", *TINY, *LR_1E6, "--steps", "30", "--out", out), "diverged", "no checkpoint was written")
    assert not (out / "checkpoint.pt").exists()
    assert json.loads((out / "metrics.json").read_text())["diverged"]["checkpoint_step"] is None


def test_health_check_reads_only_at_log_points(tiny_run):
    """check_health reads device counters: the step itself stays free of host syncs (its flags are
    device tensors updated in place), and a streak of non-finite steps is what it reports."""
    from gridnerf.cli.runs import load_run
    from gridnerf.errors import DivergedError
    from gridnerf.rundir import RunDir

    tr = load_run(RunDir(tiny_run))
    for name in ("non_finite_streak", "streak_start", "non_finite_steps"):
        assert torch.is_tensor(getattr(tr, name)) and getattr(tr, name).device == tr.device
    tr._step_index.fill_(7)
    nan = torch.tensor(float("nan"))
    with HostSyncGuard():  # the flags are updated on the device: no host read
        for _ in range(3):
            tr._guard_non_finite(nan)
    assert (int(tr.non_finite_streak), int(tr.streak_start)) == (3, 7)
    assert tr.check_health() == (3, 7) and not tr.finite_now  # 3 in a row: not diverged yet
    with pytest.raises(DivergedError, match="at step 7: .* 3 steps in a row"):
        tr.check_health(final=True)  # at the end, 2 in a row are enough
    tr._guard_non_finite(torch.tensor(1.0))
    assert int(tr.non_finite_streak) == 0 and tr.check_health()[0] == 3 and tr.finite_now
    with torch.no_grad():
        tr.field.grid[0, 0, 0, 0] = float("inf")
    with pytest.raises(DivergedError, match="grid holds NaN/inf"):
        tr.check_health()


# --------------------------------------------------------------------------- item 2/6: checkpoints refused

def _edit_checkpoint(run: Path, edit) -> None:
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    edit(state)
    torch.save(state, run / "checkpoint.pt")


def _nan_grid(state):
    state["field"]["grid"][0, 0, 0, 0] = float("nan")


COMMANDS = {"eval": lambda r: ["eval", r], "render": lambda r: ["render", r, "--no-progress"],
            "export": lambda r: ["export", r], "train": lambda r: ["train", "--no-progress", "--out", r, "--resume"],
            "distill": lambda r: ["distill", r, "--steps", "1"]}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_checkpoint_with_nan_is_refused_by_every_command(run, command):
    _edit_checkpoint(run, _nan_grid)
    before = snapshot(run)
    assert_error(gridnerf(*COMMANDS[command](run)), f"{run / 'checkpoint.pt'}: holds NaN/inf values (field.grid",
                 "--allow-non-finite")
    assert snapshot(run) == before


def test_allow_non_finite_loads_it_and_nan_results_are_errors(run):
    """--allow-non-finite loads the checkpoint; its NaN renders are then an error (exit 2) naming the view,
    and neither metrics.json nor a PNG is written."""
    _edit_checkpoint(run, lambda s: s["field"]["grid"].fill_(float("nan")))
    before = snapshot(run)
    assert_error(gridnerf("eval", run, "--allow-non-finite", "--no-progress"), "test view", "NaN/inf")
    assert_error(gridnerf("render", run, "--allow-non-finite", "--no-progress"), "test view 0", "NaN/inf")
    assert snapshot(run) == before
    assert not (run / "renders").exists()  # what the failed render made is gone again


@pytest.mark.parametrize("key,value,needle", [
    ("global_step", 1e30, "global_step 1e+30 is not a step count"),
    ("global_step", -1000, "global_step -1000 is not a step count"),
    ("train_seconds", "abc", "train_seconds 'abc' is not a duration"),
    ("train_seconds", float("inf"), "train_seconds inf is not a duration"),
])
@pytest.mark.parametrize("command", ["eval", "train"])
def test_checkpoint_counters_are_checked(run, key, value, needle, command):
    _edit_checkpoint(run, lambda s: s.__setitem__(key, value))
    before = snapshot(run)
    assert_error(gridnerf(*COMMANDS[command](run)), needle)
    assert snapshot(run) == before


def test_checkpoint_grid_of_another_resolution_is_refused(run):
    """An 8^3 grid (and its grid_resolution) in the checkpoint of a 16^3 run, config unchanged."""
    def shrink(state):
        state["field"]["grid"] = state["field"]["grid"][::2, ::2, ::2].contiguous()
        state["grid_resolution"] = [8, 8, 8]

    _edit_checkpoint(run, shrink)
    before = snapshot(run)
    for command in ("eval", "train"):
        assert_error(gridnerf(*COMMANDS[command](run)), "holds a 8x8x8 grid", "resolution at step 20 is 16")
    assert snapshot(run) == before


# --------------------------------------------------------------------------- item 7: exit codes

def _boom(*args, **kwargs):
    raise RuntimeError("boom")


FAULTS = {  # command -> (where a bug is planted, argv)
    "train": ("gridnerf.train.Trainer.train", lambda r: ["train", "--no-progress", "--out", r, "--resume", "--steps", "25"]),
    "eval": ("gridnerf.train.Trainer.evaluate", lambda r: ["eval", r, "--no-progress"]),
    "render": ("gridnerf.train.Trainer.render_view", lambda r: ["render", r, "--no-progress"]),
    "export": ("gridnerf.export.sample_density", lambda r: ["export", r]),
    "distill": ("gridnerf.visibility.Distiller", lambda r: ["distill", r, "--steps", "1"]),
    "relight": ("gridnerf.relight.relight_view", lambda r: ["relight", r, "--light", "dir:45,30", "--visibility", "march"]),
}


@pytest.mark.parametrize("command", sorted(FAULTS))
def test_internal_fault_exits_1_with_the_traceback_in_the_run_log(run, monkeypatch, command):
    target, argv = FAULTS[command]
    monkeypatch.setattr(target, _boom)
    rc, out, err = gridnerf(*argv(run))
    assert rc == 1, (rc, err)
    assert "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("gridnerf: internal error")]
    assert "RuntimeError: boom" in line and "re-run with --debug" in line
    assert f"the traceback is in {run / 'train.log'}" in line
    log = (run / "train.log").read_text()
    assert "internal error, traceback:" in log and "RuntimeError: boom" in log and "Traceback" in log
    assert not (run / LOCK_NAME).exists() and not (run / "renders" / LOCK_NAME).exists()


@pytest.mark.parametrize("command", ["eval", "render"])
def test_interrupt_exits_130(run, monkeypatch, command):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(FAULTS[command][0], interrupt)
    rc, out, err = gridnerf(*FAULTS[command][1](run))
    assert rc == 130 and "gridnerf: interrupted" in err, (rc, err)


def test_debug_prints_the_traceback(run, monkeypatch):
    monkeypatch.setattr("gridnerf.train.Trainer.evaluate", _boom)
    rc, out, err = gridnerf("eval", run, "--no-progress", "--debug")
    assert rc == 1 and "Traceback" in err and "RuntimeError: boom" in err


def test_exit_statuses_of_the_cli(tmp_path):
    """0: help, version; 2: usage errors and bad input, each one line."""
    assert gridnerf("--help")[0] == 0
    assert gridnerf("train", "--help")[0] == 0
    assert_error(gridnerf("train", "--steps", "x"), "--steps")
    assert_error(gridnerf("eval", tmp_path / "none"), "run directory not found")
    assert_error(gridnerf("nosuchcommand"), "invalid choice")
