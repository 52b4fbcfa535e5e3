"""One process's part in a driven data-parallel training (`gridnerf train --nproc N`, or under torchrun):
rank 0 runs the ordinary train command with a DistributedTrainer; ranks > 0 follow it (`Session.follow`):
they receive its config and loop bounds, and train in lockstep."""
from __future__ import annotations

import atexit
import contextlib
import os
import signal

import torch
import torch.distributed as dist

from ..config import Config
from ..train import resolve_device
from .group import DONE, LeaderDone, broadcast_object, control_group, env_ranked, init_distributed, rank, \
    shutdown, world_size
from .trainer import DistributedTrainer

_SESSION = None  # this process's Session, if it is a rank of a driven training


class Session:
    """This process's part in a distributed `gridnerf train` (torchrun, or the `--nproc` launcher)."""

    def __init__(self):
        self.rank = rank()
        self.world_size = world_size()
        self.done = False
        if self.rank == 0:
            atexit.register(self.finish)

    def trainer(self, cfg: Config, scene=None) -> DistributedTrainer:
        """The Trainer factory for rank 0's ordinary train command."""
        self._trainer = DistributedTrainer(cfg, scene, driven=True)
        return self._trainer

    def finish(self) -> None:
        """Rank 0: tell the followers to stop (unless a rank died mid-step: then the launcher ends them)."""
        if self.done or self.rank != 0 or not dist.is_initialized():
            return
        self.done = True
        tr = getattr(self, "_trainer", None)
        if tr is None or tr.at_rest:
            with contextlib.suppress(Exception):
                broadcast_object(DONE)
                # Every rank leaves through this barrier before the group is torn down: destroying it
                # while a follower still reads the broadcast killed that worker ("terminate called").
                dist.barrier(group=control_group())
            shutdown()

    def follow(self) -> int:
        """Ranks > 0: build the trainer from rank 0's config and train whenever rank 0 does; 0 when done."""
        with contextlib.suppress(ValueError):  # not the main thread: keep the handler
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # rank 0 handles Ctrl-C and stops everyone
        try:
            trainer = DistributedTrainer(None, driven=True)
            while True:
                msg = broadcast_object()
                if msg == ("train",):
                    trainer.train()
        except LeaderDone:
            with contextlib.suppress(Exception):
                dist.barrier(group=control_group())
            shutdown()
            return 0


def _env_device() -> torch.device:
    """Before the config is read: the device whose GPU a rank selects (cuda:LOCAL_RANK when CUDA is there;
    GRIDNERF_DEVICE=cpu, set by the --nproc launcher for CPU runs, keeps CUDA untouched)."""
    return resolve_device(os.environ.get("GRIDNERF_DEVICE", "auto"))


def join_session() -> Session | None:
    """None unless this process is a rank (torchrun env, or spawned by `--nproc`); then joins the job."""
    global _SESSION
    if not env_ranked():
        return None
    if not dist.is_initialized():
        init_distributed(_env_device())
    _SESSION = Session()
    return _SESSION


def current_session() -> Session | None:
    """The Session `join_session` made in this process, if any."""
    return _SESSION
