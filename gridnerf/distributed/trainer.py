"""`DistributedTrainer`: a Trainer that is one rank of a data-parallel job (semantics: the package's
docstring). Gradients are averaged over the ranks; the occupancy grid's density is max-reduced."""
from __future__ import annotations

import dataclasses

import torch
import torch.distributed as dist

from ..config import Config
from ..train import Trainer
from .group import any_rank, broadcast_object, control_group, follower_seed, rank_device

BIG_TENSOR = 1 << 20  # gradients with at least this many elements are all-reduced in place, unflattened


def _all_reduce_mean(t: torch.Tensor):
    """Start an all-reduce of t in place: AVG on CUDA (nccl), SUM on CPU (gloo; the caller scales)."""
    op = dist.ReduceOp.AVG if t.device.type == "cuda" else dist.ReduceOp.SUM
    return dist.all_reduce(t, op=op, async_op=True)


class DistributedTrainer(Trainer):
    """A Trainer that is one rank of a data-parallel job (see gridnerf.distributed for the semantics).

    Needs an initialised process group (`launch` or `init_distributed`). `cfg` may be None on ranks > 0:
    every rank takes rank 0's config (a different one given elsewhere is an error). `driven=True` (the
    CLI) means ranks > 0 sit in `Session.follow` and rank 0's `train()` tells them when to train.
    """

    def __init__(self, cfg: Config | None, scene=None, driven: bool = False):
        if not dist.is_initialized():
            raise RuntimeError("DistributedTrainer needs a process group: use gridnerf.distributed.launch "
                               "or init_distributed() (torchrun)")
        from ..configfile import dumps, loads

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
        self.at_rest = True  # not inside train(): Session.finish may message the followers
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
        from ..checkpoint import restore_trainer, trainer_state

        mine = (self.global_step, self._shapes())
        head = broadcast_object(mine if self.rank == 0 else None)
        full = any_rank(head != mine or (head[0] != 0 and not self._synced))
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
        self.at_rest = False
        self.broadcast_state()
        steps = self.cfg.train.steps if steps is None else steps
        max_seconds = self.cfg.train.max_seconds if max_seconds is None else max_seconds
        steps, max_seconds = broadcast_object((steps, max_seconds) if self.rank == 0 else None)
        self._check = any_rank(bool(max_seconds) or callback is not None)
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
        self.at_rest = True
        error, self._error = self._error, None
        if error is not None:
            raise error
