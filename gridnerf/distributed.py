"""Data-parallel training: `DistributedTrainer`, `launch`, and the `gridnerf train --nproc N` / torchrun path.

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
`init_distributed()`. The CLI: `gridnerf train ... --nproc N` (or `torchrun --nproc-per-node N -m gridnerf
train ...`): rank 0 runs the ordinary train command with a DistributedTrainer; ranks > 0 follow it
(`CliSession.follow`): they receive its config and loop bounds, and train in lockstep.
"""
from __future__ import annotations

import atexit
import contextlib
import dataclasses
import hashlib
import os
import pickle
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist

from .config import Config
from .train import Trainer, resolve_device

ENV_KEYS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
# NVLink multicast stays off (it can take a shared host's GPUs out of service): defaults for every worker.
NO_MULTICAST = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}
FAIL_GRACE = 10.0  # seconds the other ranks of `--nproc` get to finish once one has failed
BIG_TENSOR = 1 << 20  # gradients with at least this many elements are all-reduced in place, unflattened

_SESSION = None  # this process's CliSession, if it is a rank of `gridnerf train`
_CONTROL = None  # the group of host-side control messages (CPU tensors: gloo)
_DONE = ("gridnerf-distributed", "done")


# --------------------------------------------------------------------------- process groups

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
    from .errors import ConfigError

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


class _LeaderDone(Exception):
    """Raised on a follower when rank 0 says it is done (or never got as far as training)."""


def broadcast_object(obj=None):
    """Rank 0's object on every rank (host-side, over the gloo control group)."""
    box = [obj if rank() == 0 else None]
    dist.broadcast_object_list(box, src=0, group=control_group())
    if rank() != 0 and box[0] == _DONE:
        raise _LeaderDone
    return box[0]


def _any_rank(flag: int) -> bool:
    t = torch.tensor([int(flag)], dtype=torch.int32)
    dist.all_reduce(t, op=dist.ReduceOp.MAX, group=control_group())
    return bool(t[0])


def follower_seed(generator_state: torch.Tensor, r: int) -> int:
    """Seed of rank r's ray generator when resuming from rank 0's saved generator state."""
    digest = hashlib.sha256(generator_state.detach().cpu().contiguous().numpy().tobytes()).digest()
    return (int.from_bytes(digest[:8], "little") + r) % (1 << 63)


def _all_reduce_mean(t: torch.Tensor):
    """Start an all-reduce of t in place: AVG on CUDA (nccl), SUM on CPU (gloo; the caller scales)."""
    op = dist.ReduceOp.AVG if t.device.type == "cuda" else dist.ReduceOp.SUM
    return dist.all_reduce(t, op=op, async_op=True)


# --------------------------------------------------------------------------- trainer

class DistributedTrainer(Trainer):
    """A Trainer that is one rank of a data-parallel job (see the module docstring for the semantics).

    Needs an initialised process group (`launch` or `init_distributed`). `cfg` may be None on ranks > 0:
    every rank takes rank 0's config (a different one given elsewhere is an error). `driven=True` (the
    CLI) means ranks > 0 sit in `CliSession.follow` and rank 0's `train()` tells them when to train.
    """

    def __init__(self, cfg: Config | None, scene=None, driven: bool = False):
        if not dist.is_initialized():
            raise RuntimeError("DistributedTrainer needs a process group: use gridnerf.distributed.launch "
                               "or init_distributed() (torchrun)")
        from .configfile import dumps, loads

        self.rank, self.world_size = dist.get_rank(), dist.get_world_size()
        self.driven = driven
        text = broadcast_object(dumps(cfg) if self.rank == 0 else None)
        if cfg is not None and dumps(cfg) != text:
            raise ValueError(f"rank {self.rank}: config differs from rank 0's")
        cfg = loads(text, "rank 0's config") if cfg is None else cfg
        device = rank_device(cfg)
        # Build on this rank's GPU but keep the user's device string in cfg (checkpoints and config.toml).
        local = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, device=str(device)))
        super().__init__(local, scene)
        self.cfg = cfg
        self.generator.manual_seed(cfg.train.seed + self.rank)
        self._occ_tightened = False
        self._synced = False
        self._at_rest = True
        self._check, self._error, self._pending = False, None, None  # train()'s collective stop

    # -- state agreement ------------------------------------------------------------------------------

    def _modules(self):
        return [m for m in (self.field, self.estimator) if m is not None]

    def _shapes(self):
        return [(k, tuple(v.shape)) for m in self._modules() for k, v in m.state_dict().items()]

    @torch.no_grad()
    def broadcast_state(self) -> None:
        """Make every rank hold rank 0's state (train() calls this first; call it yourself after changing
        rank 0's state outside train()). When rank 0's step or any shape differs from a rank's, or at the
        first sync past step 0 (e.g. every rank restored the same checkpoint), rank 0's whole checkpoint
        dict goes over the control group and the others restore it and reseed their rays
        (`follower_seed`). At step 0 with equal shapes, parameters and buffers are broadcast in place.
        Later, with ranks in lockstep, nothing is sent."""
        from .checkpoint import restore_trainer, trainer_state

        mine = (self.global_step, self._shapes())
        head = broadcast_object(mine if self.rank == 0 else None)
        full = _any_rank(head != mine or (head[0] != 0 and not self._synced))
        if full:
            state = broadcast_object(trainer_state(self) if self.rank == 0 else None)
            if self.rank != 0:
                restore_trainer(self, state, "rank 0's state", rng=True)
                gens = state.get("estimator_generators") or {}
                if self.estimator is not None and len(gens) == 1:  # keyed by rank 0's device (cuda:0 ...)
                    self.estimator._generator(self.estimator.density.device).set_state(next(iter(gens.values())))
                self.generator.manual_seed(follower_seed(state["generator"], self.rank))
        elif head[0] == 0:
            for m in self._modules():
                for v in m.state_dict().values():
                    if v.numel():
                        dist.broadcast(v, src=0)
                if hasattr(m, "sync_host_state"):  # buffers written in place: refresh the field's host mirrors
                    m.sync_host_state()
        if self.estimator is not None:
            self._occ_tightened = bool(getattr(self.estimator, "_tightened", False))
        self._synced = True

    # -- hooks ----------------------------------------------------------------------------------------

    def step(self) -> torch.Tensor:
        if not self._synced:
            self.broadcast_state()
        return super().step()

    def reduce_gradients(self) -> None:
        """Average every parameter gradient over the ranks: big tensors in place, the rest flattened into
        one bucket per (device, dtype); asynchronous collectives, no host sync (on NCCL the waits only
        order the current stream)."""
        if self.world_size == 1:
            return
        params = [p for g in self.optimizer.param_groups for p in g["params"] if p.requires_grad]
        small: dict[tuple, list[torch.Tensor]] = {}
        jobs = []
        for p in params:
            if p.grad is None:  # unused on this rank: contributes zeros (and then steps like the others)
                p.grad = torch.zeros_like(p)
            g = p.grad
            if g.numel() >= BIG_TENSOR and g.is_contiguous():
                jobs.append((_all_reduce_mean(g), g, None))
            else:
                small.setdefault((g.device, g.dtype), []).append(g)
        for grads in small.values():
            flat = torch._utils._flatten_dense_tensors(grads)
            jobs.append((_all_reduce_mean(flat), flat, grads))
        scale = 1.0 / self.world_size
        for work, flat, grads in jobs:
            work.wait()
            if flat.device.type != "cuda":  # gloo has no AVG: sum, then scale
                flat.mul_(scale)
            if grads is not None:
                for g, v in zip(grads, torch._utils._unflatten_dense_tensors(flat, grads)):
                    g.copy_(v)

    @torch.no_grad()
    def after_occupancy_update(self) -> None:
        """Max-all-reduce the density grid, then threshold and bitfield by OccupancyGrid.rebuild, as update().
        If this update tightened the box, update() took the threshold before cropping: keep it (max-reduced)."""
        est = self.estimator
        if est is None or self.world_size == 1:
            return
        dist.all_reduce(est.density, op=dist.ReduceOp.MAX)
        tightened = bool(getattr(est, "_tightened", False))
        just_tightened = tightened and not self._occ_tightened
        self._occ_tightened = tightened
        if just_tightened:
            dist.all_reduce(est.threshold, op=dist.ReduceOp.MAX)
        # Trainer.step calls the hook right after update(self.global_step, ...): that step says warm-up.
        est.rebuild(self.global_step, recompute_threshold=not just_tightened)

    # -- loop -----------------------------------------------------------------------------------------

    def train(self, steps: int | None = None, max_seconds: float | None = None, callback=None):
        """Trainer.train in lockstep: rank 0's `steps` and `max_seconds` rule on every rank, and every rank
        stops at the same step once any of them asks to (time limit reached, or its callback raised; the
        exception is re-raised there after the collective stop). The stop flag lags one step, host-side."""
        if self.driven and self.rank == 0:
            broadcast_object(("train",))
        self._at_rest = False
        self.broadcast_state()
        steps = self.cfg.train.steps if steps is None else steps
        max_seconds = self.cfg.train.max_seconds if max_seconds is None else max_seconds
        steps, max_seconds = broadcast_object((steps, max_seconds) if self.rank == 0 else None)
        self._check = _any_rank(bool(max_seconds) or callback is not None)
        self._error, self._pending = None, None
        super().train(steps, max_seconds, None if callback is None else self._deferring(callback))

    def _deferring(self, callback):
        """callback, but an exception is kept for after the collective stop (and later steps skip it)."""
        def call(trainer, loss):
            if self._error is None:
                try:
                    callback(trainer, loss)
                except BaseException as e:  # noqa: BLE001 - re-raised after the others stop
                    self._error = e
        return call

    def should_stop(self, timed_out: bool) -> bool:
        """Max-all-reduce this step's stop flag (timed out, or the callback raised) without waiting; stop
        once the previous step's flag says any rank asked to."""
        if not self._check:
            return False
        if self._pending is not None:
            work, flag = self._pending
            work.wait()
            if flag[0]:
                self._pending = None
                return True
        flag = torch.tensor([int(timed_out or self._error is not None)], dtype=torch.int32)
        self._pending = (dist.all_reduce(flag, op=dist.ReduceOp.MAX, group=control_group(), async_op=True), flag)
        return False

    def after_train_loop(self) -> None:
        """Wait for the last stop flag, then re-raise a callback's exception (every rank has stopped)."""
        if self._pending is not None:
            self._pending[0].wait()
            self._pending = None
        self._at_rest = True
        error, self._error = self._error, None
        if error is not None:
            raise error


# --------------------------------------------------------------------------- launching

def _threads_default(device: torch.device, nproc: int) -> None:
    """CPU ranks share the host's cores: one share each, unless the user chose a thread count."""
    if device.type == "cpu" and not any(k in os.environ for k in ("GRIDNERF_THREADS", "OMP_NUM_THREADS")):
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, nproc)))


def _set_rank_env(r: int, nproc: int, port: int) -> None:
    os.environ.update(RANK=str(r), LOCAL_RANK=str(r), WORLD_SIZE=str(nproc), LOCAL_WORLD_SIZE=str(nproc),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    for k, v in NO_MULTICAST.items():
        os.environ.setdefault(k, v)


def _launch_worker(r: int, nproc: int, port: int, cfg: Config, fn, args, out_dir: str) -> None:
    _set_rank_env(r, nproc, port)
    device = resolve_device(cfg.train.device)
    _threads_default(device, nproc)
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


# --------------------------------------------------------------------------- the CLI

def wants_launch(args) -> bool:
    """`train --nproc N` with N > 1 in a process that is not already a rank: spawn the ranks."""
    return (getattr(args, "nproc", None) or 1) > 1 and not env_ranked()


class CliSession:
    """This process's part in a distributed `gridnerf train` (torchrun, or our `--nproc` launcher)."""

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
        if tr is None or tr._at_rest:
            with contextlib.suppress(Exception):
                broadcast_object(_DONE)
                # Every rank leaves through this barrier before the group is torn down: destroying it
                # while a follower still reads the broadcast killed that worker ("terminate called").
                dist.barrier(group=control_group())
            shutdown()

    def follow(self) -> int:
        """Ranks > 0: build the trainer from rank 0's config and train whenever rank 0 does; 0 when done."""
        from .cli import _quiet_warp

        with contextlib.suppress(ValueError):  # not the main thread: keep the handler
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # rank 0 handles Ctrl-C and stops everyone
        _quiet_warp()
        try:
            trainer = DistributedTrainer(None, driven=True)
            while True:
                msg = broadcast_object()
                if msg == ("train",):
                    trainer.train()
        except _LeaderDone:
            with contextlib.suppress(Exception):
                dist.barrier(group=control_group())
            shutdown()
            return 0


def cli_session() -> CliSession | None:
    """None unless this process is a rank (torchrun env, or spawned by `--nproc`); then joins the job."""
    if not env_ranked():
        return None
    if not dist.is_initialized():
        init_distributed(_env_device())
    global _SESSION
    _SESSION = CliSession()
    return _SESSION


def _env_device() -> torch.device:
    """Before the config is read: the device whose GPU a rank selects (cuda:LOCAL_RANK when CUDA is there;
    GRIDNERF_DEVICE=cpu, set by the --nproc launcher for CPU runs, keeps CUDA untouched)."""
    return resolve_device(os.environ.get("GRIDNERF_DEVICE", "auto"))


def _cli_worker(r: int, nproc: int, port: int, args, device: str) -> None:
    from . import cli

    _set_rank_env(r, nproc, port)
    os.environ["GRIDNERF_DEVICE"] = device
    try:
        cli._set_threads(getattr(args, "threads", None))
    except Exception:  # noqa: BLE001 - the parent validated it
        pass
    if getattr(args, "threads", None) is None:
        _threads_default(torch.device(device), nproc)
    rc = _run_cli(args)
    if _SESSION is not None:
        _SESSION.finish()  # rank 0 (atexit does not run in spawned workers)
    shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    # Leave without interpreter teardown: c10d's static destructors sometimes abort a finished worker
    # ("terminate called without an active exception"), turning a good run into a failed exit code.
    os._exit(rc)


def _run_cli(args) -> int:
    """args.func(args) with the CLI's error reporting (one line, exit 2 for user errors)."""
    import traceback

    from . import cli
    from .errors import GridNerfError

    debug = getattr(args, "debug", False)
    try:
        return int(args.func(args) or 0)
    except GridNerfError as e:
        if debug:
            traceback.print_exc()
        print(f"{cli.PROG}: error: {cli._one_line(e)}", file=sys.stderr)
        return cli.EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{cli.PROG}: interrupted", file=sys.stderr)
        return cli.EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - a bug, not bad input
        if debug:
            traceback.print_exc()
        print(f"{cli.PROG}: internal error (rank {rank()}): {type(e).__name__}: {cli._one_line(e)[:300]}",
              file=sys.stderr)
        return cli.EXIT_INTERNAL


def launch_cli(args) -> int:
    """`gridnerf train --nproc N`: spawn N ranks that each run the train command (rank 0 for real, the
    others following it); returns rank 0's exit status, else the first failing rank's. Once a rank has
    failed, the others get FAIL_GRACE seconds to finish (rank 0 tells them to) before they are ended."""
    import torch.multiprocessing as mp

    from .errors import ConfigError

    nproc = int(args.nproc)
    device = _launch_device(args)
    if device.type == "cuda" and nproc > torch.cuda.device_count():
        raise ConfigError(f"--nproc {nproc}: this host has {torch.cuda.device_count()} CUDA device(s)")
    ctx = mp.start_processes(_cli_worker, args=(nproc, free_port(), args, device.type), nprocs=nproc,
                             join=False, start_method="spawn")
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
    codes = [p.exitcode for p in procs]
    if codes[0]:
        return codes[0] if codes[0] > 0 else 1
    bad = [c for c in codes if c]
    if bad:
        print(f"gridnerf: error: a rank exited with status {bad[0]}", file=sys.stderr)
        return bad[0] if bad[0] > 0 else 1
    return 0


def _launch_device(args) -> torch.device:
    """The device type the ranks will train on: --device, else the resolved config's train.device. A
    config that does not resolve is reported here, before any rank starts (as rank 0 would report it)."""
    from .cli import _scene_extra
    from .configfile import read_config, resolve_config

    name = getattr(args, "device", None)
    if name is None:
        run_config = Path(args.out) / "config.toml" if args.out else None
        if getattr(args, "resume", False) and run_config is not None and run_config.is_file():
            try:
                name = read_config(run_config).train.device
            except Exception:  # noqa: BLE001 - rank 0 reports a damaged run directory itself
                name = "auto"
        else:
            name = resolve_config(args.config, list(args.set), _scene_extra(args)).train.device
    return resolve_device(name)


# --------------------------------------------------------------------------- scaling measurement

def _scaling_worker(cfg: Config, budgets: list[float], eval_views: int) -> dict:
    """One rank of `scaling`: warm-up (compile) apart, then one run evaluated by rank 0 at each training
    budget (the clock pauses while it evaluates), as gridnerf.bench.time_to_psnr does for one process."""
    from .train import scene_from_config

    scene = scene_from_config(cfg, None)
    t0 = time.perf_counter()
    warm = DistributedTrainer(cfg, scene)
    warm.train(steps=2)
    if rank() == 0:
        warm.evaluate("test", max_views=1, with_ssim=False)
    del warm
    compile_seconds = time.perf_counter() - t0
    tr = DistributedTrainer(cfg, scene)
    count = {"rays": 0}
    samples = torch.zeros((), dtype=torch.int64, device=tr.device)

    def counter(t, loss):
        nonlocal samples
        count["rays"] += t.budget.rays if t.budget is not None else t.cfg.train.batch_rays
        if t.estimator is not None:
            samples = samples + torch.clamp(t.estimator.demand, max=t.estimator.capacity)

    points = []
    for budget in budgets:
        remaining = broadcast_object(budget - tr.train_seconds if rank() == 0 else None)  # rank 0's clock
        if remaining > 0:
            tr.train(steps=tr.cfg.train.steps, max_seconds=remaining, callback=counter)
        totals = torch.tensor([count["rays"], int(samples)], dtype=torch.float64)
        dist.all_reduce(totals, group=control_group())  # every rank's rays and samples
        point = {"budget": budget, "seconds": tr.train_seconds, "steps": tr.global_step,
                 "rays_per_second": float(totals[0]) / max(tr.train_seconds, 1e-9),
                 "samples_per_second": float(totals[1]) / max(tr.train_seconds, 1e-9) if tr.estimator else None}
        if rank() == 0:
            point["psnr"] = tr.evaluate("test", max_views=eval_views, with_ssim=False).psnr
            print(f"scaling: {world_size()} rank(s): {point}", flush=True)
        points.append(point)
    dev = tr.device
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU, {torch.get_num_threads()} threads/rank"
    return {"nproc": world_size(), "card": card, "compile_seconds": compile_seconds, "points": points,
            "batch_rays_per_rank": tr.cfg.train.batch_rays}


def scaling(cfg: Config, nprocs: list[int], budgets: list[float], eval_views: int = 0) -> list[dict]:
    """Throughput and time-to-PSNR of data-parallel training for each rank count (rank 0's results)."""
    return [launch(cfg, n, _scaling_worker, budgets, eval_views)[0] for n in nprocs]


def main(argv=None) -> int:
    """python -m gridnerf.distributed --config lego --data PATH --nproc 1 2 4 --budgets 30 60 120 --out F.json"""
    import argparse
    import json

    from .cli import _scene_extra
    from .configfile import resolve_config

    p = argparse.ArgumentParser(prog="python -m gridnerf.distributed",
                                description="Data-parallel scaling: throughput and time-to-PSNR per rank count.")
    p.add_argument("--config", default="default")
    p.add_argument("--data")
    p.add_argument("--scene")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--nproc", type=int, nargs="+", default=[1, 2])
    p.add_argument("--budgets", type=float, nargs="+", default=[10, 30, 60])
    p.add_argument("--eval-views", type=int, default=0, help="first N test views (0 = all)")
    p.add_argument("--out", default="scaling.json")
    args = p.parse_args(argv)
    cfg = resolve_config(args.config, args.set, _scene_extra(args))
    rows = []
    for n in args.nproc:
        rows += scaling(cfg, [n], args.budgets, args.eval_views)
        Path(args.out).write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "config": args.config,
                                              "sets": args.set, "runs": rows}, indent=2))
    for row in rows:
        for pt in row["points"]:
            print(f"{row['nproc']} x {row['card']}: {pt['seconds']:.1f} s, step {pt['steps']}, "
                  f"PSNR {pt.get('psnr', float('nan')):.2f} dB, {pt['rays_per_second'] / 1e6:.3f} M rays/s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
