"""Starting the ranks of a data-parallel job on this host: `launch(cfg, nproc, fn, *args)` for library
code (fn(cfg, *args) inside an initialised process group, results returned), and `run_ranks` for a
command line (each rank runs fn to an exit status; the processes are watched until they end)."""
from __future__ import annotations

import os
import pickle
import signal
import sys
import tempfile
import time
from multiprocessing import util as mp_util
from pathlib import Path

import torch

from ..config import Config
from ..train import resolve_device
from .group import NO_MULTICAST, free_port, init_distributed, shutdown

FAIL_GRACE = 10.0  # seconds the other ranks of `run_ranks` get to finish once one has failed


def threads_default(device: torch.device, nproc: int) -> None:
    """CPU ranks share the host's cores: one share each, unless the user chose a thread count."""
    if device.type == "cpu" and not any(k in os.environ for k in ("GRIDNERF_THREADS", "OMP_NUM_THREADS")):
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, nproc)))


def set_rank_env(r: int, nproc: int, port: int) -> None:
    """The environment torchrun gives rank r of nproc on this host (rendezvous at 127.0.0.1:port)."""
    os.environ.update(RANK=str(r), LOCAL_RANK=str(r), WORLD_SIZE=str(nproc), LOCAL_WORLD_SIZE=str(nproc),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    for k, v in NO_MULTICAST.items():
        os.environ.setdefault(k, v)


def _launch_worker(r: int, nproc: int, port: int, cfg: Config, fn, args, out_dir: str) -> None:
    set_rank_env(r, nproc, port)
    device = resolve_device(cfg.train.device)
    threads_default(device, nproc)
    init_distributed(device)
    try:
        result = fn(cfg, *args)
        with open(Path(out_dir) / f"rank{r}.pkl", "wb") as f:
            pickle.dump(result, f)
    finally:
        shutdown()


def launch(cfg: Config, nproc: int, fn, *args) -> list:
    """Run fn(cfg, *args) on nproc local ranks (spawned processes; gloo on CPU, nccl on GPUs, cuda:rank
    each) and return the per-rank results (picklable), rank 0 first. fn must be picklable (module level);
    inside it, the process group is up: build a DistributedTrainer(cfg), train, read rank() ..."""
    import torch.multiprocessing as mp

    if nproc < 1:
        raise ValueError(f"nproc must be >= 1, not {nproc}")
    with tempfile.TemporaryDirectory(prefix="gridnerf-launch-") as tmp:
        mp.spawn(_launch_worker, args=(nproc, free_port(), cfg, fn, args, tmp), nprocs=nproc, join=True)
        out = []
        for r in range(nproc):
            with open(Path(tmp) / f"rank{r}.pkl", "rb") as f:
                out.append(pickle.load(f))
        return out


def _ranked(r: int, nproc: int, port: int, fn, args) -> None:
    set_rank_env(r, nproc, port)
    rc = fn(r, nproc, *args)
    shutdown()
    # os._exit skips atexit, where multiprocessing unlinks the named semaphores this rank made (tqdm's
    # write lock): run those finalizers here, or the resource tracker reports them leaked at shutdown.
    mp_util._run_finalizers(0)
    sys.stdout.flush()
    sys.stderr.flush()
    # Leave without interpreter teardown: c10d's static destructors sometimes abort a finished worker
    # ("terminate called without an active exception"), turning a good run into a failed exit code.
    os._exit(rc)


def run_ranks(fn, nproc: int, *args) -> list[int]:
    """Spawn nproc local ranks, each with torchrun's environment (set_rank_env), that run
    fn(rank, nproc, *args) -> exit status (module level, picklable; it joins the group itself), and wait
    for them; Ctrl-C here is left to the ranks. Once a rank has failed, the others get FAIL_GRACE seconds
    to finish before they are ended. Returns the exit codes, rank 0 first (negative: killed by a signal)."""
    import torch.multiprocessing as mp

    ctx = mp.start_processes(_ranked, args=(nproc, free_port(), fn, args), nprocs=nproc, join=False,
                             start_method="spawn")
    procs = ctx.processes
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # after the start: the ranks keep their handlers
    try:
        failed_at = None
        while any(p.is_alive() for p in procs):
            for p in procs:
                p.join(timeout=0.1)
            if failed_at is None and any(p.exitcode not in (None, 0) for p in procs):
                failed_at = time.monotonic()
            if failed_at is not None and time.monotonic() - failed_at > FAIL_GRACE:
                for p in procs:
                    if p.is_alive():
                        p.terminate()
                for p in procs:
                    p.join(timeout=5)
                    if p.is_alive():
                        p.kill()
                break
    finally:
        signal.signal(signal.SIGINT, old)
    return [p.exitcode for p in procs]
