"""Reliability of runs (issue 6, items 3 and 4): SIGKILL at random moments, full disk, read-only run
directory, a checkpoint that would run code, and CPU determinism.

Covered elsewhere, not repeated here: SIGINT -> checkpoint + exit 130 (tests/test_cli.py), code in a
pickle refused by load_checkpoint (tests/test_checkpoint.py; here it is the CLI commands end to end),
dataset paths escaping the dataset folder (tests/test_data.py, path_escape / escape cases), exact resume
after --stop-at (tests/test_cli.py, tests/test_checkpoint.py).
"""
from __future__ import annotations

import contextlib
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch

from gridnerf.checkpoint import load_checkpoint
from gridnerf.configfile import read_config

from helpers import assert_error, gridnerf, snapshot

TINY = ["--config", "tiny", "--no-progress"]
# The run of the kill and determinism tests: 4 training views (faster start), 300 steps.
RUN_SETS = ["--set", "scene.n_train=4", "--steps", "300"]


pytestmark = pytest.mark.usefixtures("one_cli_thread")


def spawn(*args, cwd):
    env = dict(os.environ, PYTHONUNBUFFERED="1", GRIDNERF_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "gridnerf", *map(str, args)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def field_of(path: Path) -> dict:
    return load_checkpoint(path)["field"]


def assert_same_field(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """An uninterrupted run of RUN_SETS, trained in-process."""
    run = tmp_path_factory.mktemp("ref") / "run"
    rc, out, err = gridnerf("train", *TINY, *RUN_SETS, "--out", run)
    assert rc == 0, err
    return run


# --------------------------------------------------------------------------- determinism (item 4)

@pytest.mark.slow
def test_same_seed_same_cpu_results_are_bit_identical(reference_run, tmp_path):
    """A second run of the same config and seed, in a fresh process, gives bit-identical parameters,
    Adam state, occupancy grid and metrics."""
    run = tmp_path / "run"
    proc = spawn("train", *TINY, *RUN_SETS, "--out", run, cwd=tmp_path)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    a, b = load_checkpoint(reference_run / "checkpoint.pt"), load_checkpoint(run / "checkpoint.pt")
    assert_same_field(a["field"], b["field"])
    assert_same_field(a["estimator"], b["estimator"])
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert_same_field(sa, sb)
    import json

    ma, mb = (json.loads((r / "metrics.json").read_text()) for r in (reference_run, run))
    for key in ("psnr", "ssim", "per_view", "samples_per_ray", "occupied_fraction", "steps"):
        assert ma[key] == mb[key], key


# --------------------------------------------------------------------------- SIGKILL (item 3)

KILL_SEED = 6
KILL_DELAYS = 8  # kills per test run


def _check_after_kill(run: Path) -> int:
    """What a SIGKILL may leave: nothing, an empty folder, or a run whose config and checkpoint load
    (tmp files of an interrupted atomic write aside). Returns the checkpoint's step (-1: none)."""
    if not run.exists():
        return -1
    names = {p.name for p in run.iterdir()}
    visible = {n for n in names if not n.startswith(".")}
    assert visible <= {"config.toml", "checkpoint.pt", "train.log", "metrics.json"}, names
    if "config.toml" in visible:
        read_config(run / "config.toml")
    if "checkpoint.pt" in visible:
        return int(load_checkpoint(run / "checkpoint.pt")["global_step"])
    return -1


def starts(run: Path) -> int:
    """How many launches got as far as training (their first train.log line)."""
    log = run / "train.log"
    if not log.exists():
        return 0
    text = log.read_text()
    return text.count(" start at step ") + text.count(" resume at step ")


@pytest.mark.slow
def test_sigkill_at_random_moments_never_breaks_the_run(reference_run, tmp_path):
    """`gridnerf train` with a checkpoint after every step, SIGKILLed at seeded random moments (during
    start-up, training and checkpoint writes), each time resumed with --resume: every kill leaves a
    loadable checkpoint (or none yet), and the final run completes and equals the uninterrupted one."""
    rng = random.Random(KILL_SEED)
    run = tmp_path / "run"
    args = ["train", *TINY, *RUN_SETS, "--set", "train.checkpoint_every=1", "--out", run]
    steps_seen, in_write, killed, stale = [], 0, 0, set()
    for i in range(KILL_DELAYS):
        n_starts = starts(run)
        proc = spawn(*args, *(["--resume"] if i else []), cwd=tmp_path)
        try:
            # wait for training to start (its log line), then a random moment into training;
            # one kill in four lands during start-up instead
            early = rng.random() < 0.25
            deadline = time.time() + 120
            if not early:
                while time.time() < deadline and proc.poll() is None:
                    if starts(run) > n_starts:
                        break
                    time.sleep(0.02)
            time.sleep(rng.uniform(0.0, 1.5) if not early else rng.uniform(0.3, 4.0))
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                killed += 1
            out, err = proc.communicate(timeout=60)
            if proc.returncode != -signal.SIGKILL:
                assert proc.returncode == 0, f"launch {i} failed on its own: {err.strip()[-500:]}"
        finally:
            if proc.poll() is None:
                proc.kill()
        tmps = {p.name for p in run.iterdir() if p.name.startswith(".checkpoint.pt.")} if run.exists() else set()
        in_write += bool(tmps - stale)  # a new tmp file: this kill landed inside a checkpoint write
        stale |= tmps
        step = _check_after_kill(run)
        if steps_seen:
            assert step >= steps_seen[-1], (step, steps_seen)  # a kill never loses a saved step
        steps_seen.append(step)
    assert killed >= KILL_DELAYS - 1, "the runs ended before they could be killed"
    proc = spawn(*args, "--resume", cwd=tmp_path)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "step 300/300" in out
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 300
    print(f"kills {killed}, checkpoint steps after each {steps_seen}, kills inside a checkpoint write {in_write}")
    # every resume restores the RNG states: the result is the uninterrupted run's, bit for bit
    assert_same_field(field_of(reference_run / "checkpoint.pt"), field_of(run / "checkpoint.pt"))


# --------------------------------------------------------------------------- full disk, read-only (item 3)

@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "tiny"
    rc, out, err = gridnerf("train", *TINY, "--set", "scene.n_train=4", "--steps", "40", "--out", run)
    assert rc == 0, err
    return run


@contextlib.contextmanager
def tmpfs(size: str):
    """A small tmpfs mounted in a fresh temporary folder (needs CAP_SYS_ADMIN; skips without it)."""
    where = Path(tempfile.mkdtemp(prefix="gridnerf-tmpfs-"))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                       capture_output=True, text=True) if shutil.which("mount") else None
    if r is None or r.returncode:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs to simulate a full or read-only disk "
                    f"({r.stderr.strip() if r else 'no mount command'})")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)
        with contextlib.suppress(OSError):
            where.rmdir()


def _fill(folder: Path, leave: int) -> None:
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    with open(folder / "filler", "wb") as f:
        f.write(b"\0" * max(0, free - leave))


def _train_on_full_disk(tiny_run, disk):
    run = shutil.copytree(tiny_run, disk / "run")
    _fill(disk, leave=64 * 1024)  # room for log lines, not for a ~0.5 MB checkpoint
    before = snapshot(run)
    result = gridnerf("train", "--no-progress", "--out", run, "--resume", "--steps", "60")
    return run, before, result


def test_full_disk_loses_nothing_and_resume_continues(tiny_run):
    with tmpfs("4m") as disk:
        run, before, (rc, out, err) = _train_on_full_disk(tiny_run, disk)
        assert rc != 0, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        after = snapshot(run)
        # the checkpoint is untouched and no tmp file is left (config.toml is rewritten with the new
        # train.steps, a run-control key, and train.log grew)
        keep = lambda snap: {k: v for k, v in snap.items() if k not in ("train.log", "config.toml")}
        assert keep(after) == keep(before)
        read_config(run / "config.toml")
        assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 40
        # once there is room again, the run continues
        (disk / "filler").unlink()
        rc, out, err = gridnerf("train", "--no-progress", "--out", run, "--resume", "--steps", "60")
        assert rc == 0, err
        assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 60


def test_full_disk_error_is_one_clear_line(tiny_run):
    with tmpfs("4m") as disk:
        run, before, (rc, out, err) = _train_on_full_disk(tiny_run, disk)
        assert_error((rc, out, err), "No space left on device")


def _read_only(folder: Path):
    """Make folder read-only in a way that binds root too: a remount of its tmpfs read-only."""
    r = subprocess.run(["mount", "-o", "remount,ro", str(folder)], capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot remount the tmpfs read-only: {r.stderr.strip()}")


@pytest.mark.parametrize("command", ["train", "eval"])
def test_read_only_run_directory_gives_one_line(tiny_run, tmp_path, command):
    """As root chmod 0o555 blocks nothing, so the run lives on a tmpfs remounted read-only (EROFS);
    not root: chmod 0o555 on the folder (EACCES)."""
    if os.geteuid() != 0:
        run = shutil.copytree(tiny_run, tmp_path / "run")
        os.chmod(run, 0o555)
        ctx, needle = contextlib.nullcontext(), "Permission denied"
    else:
        ctx, needle = tmpfs("8m"), "Read-only file system"
    with ctx as disk:
        if disk is not None:
            run = shutil.copytree(tiny_run, disk / "run")
            _read_only(disk)
        before = snapshot(run)
        if command == "train":
            rc, out, err = gridnerf("train", "--no-progress", "--out", run, "--resume", "--steps", "60")
        else:
            rc, out, err = gridnerf("eval", run, "--max-views", "1")
        assert_error((rc, out, err), needle, str(run))
        assert snapshot(run) == before
        if disk is None:
            os.chmod(run, 0o755)


# --------------------------------------------------------------------------- code in a checkpoint (item 3)

class _Evil:
    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("command", ["eval", "render", "export", "train"])
@pytest.mark.parametrize("kind", ["torch_zip", "plain_pickle"])
def test_malicious_checkpoint_is_refused_by_every_command(tiny_run, tmp_path, command, kind):
    import pickle

    run = shutil.copytree(tiny_run, tmp_path / "run")
    marker = tmp_path / "PWNED"
    payload = {"format": "gridnerf-checkpoint", "version": 1, "x": _Evil(marker)}
    if kind == "torch_zip":
        torch.save(payload, run / "checkpoint.pt")
    else:
        with open(run / "checkpoint.pt", "wb") as f:
            pickle.dump(payload, f)
    before = snapshot(run)
    argv = {"eval": ["eval", run], "render": ["render", run],
            "export": ["export", run, "--mesh", tmp_path / "mesh.ply"],
            "train": ["train", "--no-progress", "--out", run, "--resume"]}[command]
    rc, out, err = gridnerf(*argv)
    assert_error((rc, out, err), "checkpoint.pt")
    assert not marker.exists(), "unpickling ran code from the checkpoint"
    assert snapshot(run) == before
