"""Data-parallel training: `DistributedTrainer` (trainer), `launch` (launch), the process group (group),
the driven ranks of `gridnerf train --nproc N` / torchrun (session) and the scaling measurement (scaling).

Semantics (DistributedDataParallel's, written out for this trainer):

- Every rank holds the whole model (grid, MLP, occupancy grid, optimiser) and draws its own rays: the
  ray generator of rank r starts from `train.seed + r`; everything else (field init, occupancy jitter) uses
  the same seed on every rank, and rank 0's state is broadcast before training to be safe.
- Batch: each rank keeps `train.batch_rays` rays per step, so N ranks train on N x batch_rays rays a step.
  Gradients are all-reduced and averaged (`reduce_gradients`); with the per-rank mean-squared loss, the
  averaged gradient is exactly the gradient of one rank whose batch is the union of every rank's rays
  (up to float summation order). A 2-rank run is thus a 1-rank run with twice the batch (and the same
  learning rates), at about the cost of one batch a step. With the occupancy grid on, each rank's
  SampleBudget plans its own ray count from its own demand, so ranks can weigh slightly differently than
  a union batch would. For the same global batch as one process, set train.batch_rays to batch / N.
  A parameter without a gradient on some rank contributes zeros (and is stepped like the others).
- Occupancy: every rank updates the grid itself (the fields are identical, so the estimates are too), then
  `after_occupancy_update` max-all-reduces the density grid and rebuilds threshold and bitfield from it
  with OccupancyGrid.rebuild, as OccupancyGrid.update does, so the grids stay identical on all ranks by
  construction. (The one-off box tightening runs inside update(), before the hook: it relies on the ranks
  already agreeing, which they do, as their fields are identical.)
- Only rank 0 writes checkpoints, metrics and logs (the CLI's other ranks never touch the run directory).
- Checkpoints hold the single model state (identical on every rank) and rank 0's ray generator, so they
  load on any number of ranks (or in a plain Trainer). On resume, rank 0 continues from the saved
  generator; rank r > 0 reseeds from a hash of that state plus r (`follower_seed`): deterministic, and
  distinct per rank.
- Backend: gloo on CPU, nccl on CUDA (one GPU per rank, cuda:LOCAL_RANK; the process group is
  "cpu:gloo,cuda:nccl" wherever torch has CUDA, so a tensor's device picks its backend). NVLink multicast
  stays off: NCCL_NVLS_ENABLE=0 (and TORCH_SYMM_MEM_DISABLE_MULTICAST=1, NVSHMEM_DISABLE_NVLS=1) are set
  in every worker's environment unless the caller set them. Small control messages (the config, loop
  bounds, the stop flag) are CPU tensors, so they go over gloo and never sync the GPU.

Launch: `launch(cfg, nproc, fn, *args)` spawns nproc local workers (torch.multiprocessing, a free localhost
TCP port) that each call fn(cfg, *args) inside an initialised process group; or run under `torchrun`
(RANK / WORLD_SIZE / LOCAL_RANK / MASTER_ADDR / MASTER_PORT in the environment) and call
`init_distributed()`. The CLI (gridnerf.cli.ranks, above this package): `gridnerf train ... --nproc N` (or
`torchrun --nproc-per-node N -m gridnerf train ...`): rank 0 runs the ordinary train command with a
DistributedTrainer; ranks > 0 follow it (`Session.follow`): they receive its config and loop bounds, and
train in lockstep.
"""
from __future__ import annotations

from .group import (broadcast_object, control_group, env_ranked, follower_seed, free_port, init_distributed,
                    is_main_process, local_rank, rank, rank_device, shutdown, world_size)
from .launch import launch
from .scaling import scaling
from .trainer import DistributedTrainer

__all__ = ["DistributedTrainer", "launch", "scaling", "init_distributed", "shutdown", "rank", "world_size",
           "local_rank", "is_main_process", "rank_device", "env_ranked", "free_port", "control_group",
           "broadcast_object", "follower_seed"]
