"""`gridnerf train --nproc N`: spawn N ranks (gridnerf.distributed.launch.run_ranks) that each run the
train command; rank 0 trains for real, the others follow it (gridnerf.distributed.session)."""
from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from ..errors import ConfigError
from .report import PROG, run_command
from .runs import set_threads


def wants_launch(args) -> bool:
    """`train --nproc N` with N > 1 in a process that is not already a rank: spawn the ranks."""
    from ..distributed.group import env_ranked

    return (getattr(args, "nproc", None) or 1) > 1 and not env_ranked()


def launch_train(args) -> int:
    """Run the train command on args.nproc ranks; returns rank 0's exit status, else the first failing
    rank's. Once a rank has failed, the others get FAIL_GRACE seconds to finish (rank 0 tells them to)
    before they are ended."""
    import torch

    from ..distributed.launch import run_ranks

    nproc = int(args.nproc)
    device = _launch_device(args)
    if device.type == "cuda" and nproc > torch.cuda.device_count():
        raise ConfigError(f"--nproc {nproc}: this host has {torch.cuda.device_count()} CUDA device(s)")
    codes = run_ranks(rank_main, nproc, args, device.type)
    if codes[0]:
        return codes[0] if codes[0] > 0 else 1
    bad = [c for c in codes if c]
    if bad:
        print(f"{PROG}: error: a rank exited with status {bad[0]}", file=sys.stderr)
        return bad[0] if bad[0] > 0 else 1
    return 0


def rank_main(r: int, nproc: int, args, device: str) -> int:
    """One spawned rank (its environment set): the train command again, reported as `main` reports it."""
    import torch

    from ..distributed.launch import threads_default
    from ..distributed.session import current_session

    os.environ["GRIDNERF_DEVICE"] = device
    with contextlib.suppress(Exception):  # the parent validated it
        set_threads(getattr(args, "threads", None))
    if getattr(args, "threads", None) is None:
        threads_default(torch.device(device), nproc)
    rc = run_command(args, rank=r)
    session = current_session()
    if session is not None:
        session.finish()  # rank 0 (atexit does not run in spawned workers)
    return rc


def _launch_device(args):
    """The device type the ranks will train on: --device, else the resolved config's train.device. A
    config that does not resolve is reported here, before any rank starts (as rank 0 would report it)."""
    from ..configfile import read_config, resolve_config
    from ..scenes.source import source_config
    from ..train import resolve_device

    name = getattr(args, "device", None)
    if name is None:
        run_config = Path(args.out) / "config.toml" if args.out else None
        if getattr(args, "resume", False) and run_config is not None and run_config.is_file():
            try:
                name = read_config(run_config).train.device
            except Exception:  # noqa: BLE001 - rank 0 reports a damaged run directory itself
                name = "auto"
        else:
            name = resolve_config(args.config, list(args.set), source_config(args.data, args.scene)).train.device
    return resolve_device(name)
