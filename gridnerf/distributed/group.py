"""The process group of a data-parallel job: joining it from the environment, this rank's place and
device, and the host-side control messages (CPU tensors, so they go over gloo and never sync a GPU)."""
from __future__ import annotations

import hashlib
import os
import socket

import torch
import torch.distributed as dist

from ..config import Config
from ..train import resolve_device

ENV_KEYS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
# NVLink multicast stays off (it can take a shared host's GPUs out of service): defaults for every worker.
NO_MULTICAST = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}
DONE = ("gridnerf-distributed", "done")  # rank 0's last broadcast to driven followers

_CONTROL = None  # the group of host-side control messages (CPU tensors: gloo)


def env_ranked() -> bool:
    """Whether this process was started as one rank of a job (torchrun or our launcher set the env)."""
    return all(k in os.environ for k in ENV_KEYS)


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def local_rank() -> int:
    return int(os.environ.get("LOCAL_RANK", "0"))


def is_main_process() -> bool:
    """Rank 0 (or not distributed): the one process that writes checkpoints, metrics and logs."""
    return rank() == 0


def rank_device(cfg: Config) -> torch.device:
    """This rank's device: the config's device type, one GPU per rank (cuda:LOCAL_RANK)."""
    dev = resolve_device(cfg.train.device)
    if dev.type != "cuda":
        return dev
    from ..errors import ConfigError

    lr = local_rank()
    n = torch.cuda.device_count()
    if lr >= n:
        raise ConfigError(f"local rank {lr} needs cuda:{lr} but this host has {n} CUDA device(s); "
                          f"use at most --nproc {n}")
    return torch.device("cuda", lr)


def free_port() -> int:
    """A TCP port free on localhost right now (the usual bind-to-0 trick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def init_distributed(device: torch.device | str = "cpu") -> None:
    """Join the job described by the environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT).
    Backend: gloo, plus nccl for CUDA tensors when this torch has CUDA ("cpu:gloo,cuda:nccl"; NCCL starts
    lazily on the first CUDA collective, after cuda:LOCAL_RANK is selected). Host-side control messages go
    over gloo. Idempotent."""
    global _CONTROL
    for k, v in NO_MULTICAST.items():  # read when NCCL starts: set before
        os.environ.setdefault(k, v)
    device = torch.device(device)
    if not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(local_rank() if device.index is None else device.index)
        os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
        backend = "cpu:gloo,cuda:nccl" if torch.cuda.is_available() and dist.is_nccl_available() else "gloo"
        dist.init_process_group(backend, init_method="env://")
    if _CONTROL is None:
        _CONTROL = dist.group.WORLD  # CPU tensors of the default group go to gloo


def control_group():
    if _CONTROL is None:
        raise RuntimeError("gridnerf.distributed: call init_distributed() first")
    return _CONTROL


def shutdown() -> None:
    global _CONTROL
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    _CONTROL = None


class LeaderDone(Exception):
    """Raised on a follower when rank 0 says it is done (or never got as far as training)."""


def broadcast_object(obj=None):
    """Rank 0's object on every rank (host-side, over the gloo control group)."""
    box = [obj if rank() == 0 else None]
    dist.broadcast_object_list(box, src=0, group=control_group())
    if rank() != 0 and box[0] == DONE:
        raise LeaderDone
    return box[0]


def any_rank(flag: int) -> bool:
    """Whether `flag` is true on any rank (a host-side max-all-reduce)."""
    t = torch.tensor([int(flag)], dtype=torch.int32)
    dist.all_reduce(t, op=dist.ReduceOp.MAX, group=control_group())
    return bool(t[0])


def follower_seed(generator_state: torch.Tensor, r: int) -> int:
    """Seed of rank r's ray generator when resuming from rank 0's saved generator state."""
    digest = hashlib.sha256(generator_state.detach().cpu().contiguous().numpy().tobytes()).digest()
    return (int.from_bytes(digest[:8], "little") + r) % (1 << 63)
