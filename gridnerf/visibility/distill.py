"""Distilling the head from a MarchGrid: the loss, a Distiller (head + optimiser + snapshot, one step at a
time) and JointDistillation, the Trainer hook that runs it alongside field training."""
from __future__ import annotations

import torch

from .head import SEED_OFFSET, VisibilityHead, config_of_saved_head, head_from_config, seeded_head
from .targets import MarchGrid, distill_targets, points_from_rays, points_in_occupied, sample_directions


def distill_loss(head: VisibilityHead, grid: MarchGrid, x: torch.Tensor, w: torch.Tensor,
                 depth_weight: float = 1.0):
    """MSE on V plus MSE on D in units of the box diagonal; targets under no_grad (the field gets no
    gradient from this loss). x, w [N, 3]. Returns (loss, predicted V, predicted D, target V, target D),
    each [N] but the 0-d loss; no host sync (the diagonal stays a device tensor)."""
    v_t, d_t = distill_targets(grid, x, w)
    v, d = head(x, w)
    diag = torch.linalg.norm(grid.aabb[1] - grid.aabb[0]).to(d.dtype)
    loss = torch.mean((v - v_t) ** 2) + depth_weight * torch.mean(((d - d_t) / diag) ** 2)
    return loss, v, d, v_t, d_t


class Distiller:
    """Holds a head, its optimiser and the density snapshot; `step(...)` runs one distillation step.

    Points: a fraction `uniform_fraction` uniform in occupied cells, the rest near surfaces (from the
    camera rays of the current batch when given, else from the occupied cells too); directions uniform
    on the sphere. The snapshot is refreshed from `field` every `refresh_every` steps (0 = never).
    Randomness comes from `generator` only (None: torch's global generator).
    """

    def __init__(self, head: VisibilityHead, field=None, grid: MarchGrid | None = None, lr: float = 5e-3,
                 lr_grid: float = 0.05, weight: float = 1.0, batch: int = 8192, uniform_fraction: float = 0.25,
                 grid_resolution=None, refresh_every: int = 64, jitter: float | None = None,
                 generator: torch.Generator | None = None):
        if field is None and grid is None:
            raise ValueError("Distiller needs a field or a MarchGrid")
        self.head = head
        self.field = field
        self.grid_resolution = grid_resolution
        self.grid = grid if grid is not None else MarchGrid.from_field(field, grid_resolution, aabb=head.aabb)
        head.set_probe(self.grid.density, copy=False)
        self.weight = weight
        self.batch = batch
        self.uniform_fraction = uniform_fraction
        self.refresh_every = refresh_every
        self.jitter = jitter if jitter is not None else 2.0 * self.grid.step
        self.generator = generator
        # fused: one kernel per step, and it honours `found_inf` (the non-finite skip below) on device
        self.optimizer = torch.optim.Adam([
            {"params": [head.grid], "lr": lr_grid},
            {"params": list(head.mlp.parameters()), "lr": lr},
        ], betas=(0.9, 0.99), eps=1e-15, fused=True)
        self.steps = 0
        self.non_finite = torch.zeros((), device=head.grid.device)  # skipped steps (a device counter)

    def refresh(self):
        """Re-sample the snapshot from the field (one density-grid pass). With grid_resolution None the
        lattice follows the field's resolution, and the march step (half a voxel) with it."""
        if self.field is None:
            return
        same = self.grid_resolution is not None or tuple(self.grid.density.shape) == tuple(self.field.resolution)
        self.grid = MarchGrid.from_field(self.field, self.grid_resolution, step=self.grid.step if same else None,
                                         eps=self.grid.eps, aabb=self.head.aabb)
        self.head.set_probe(self.grid.density, copy=False)

    def sample(self, rays=None):
        """(x [B, 3] inside the box, w [B, 3] unit) for one step; rays as in step()."""
        n_uni = int(round(self.batch * self.uniform_fraction)) if rays is not None else self.batch
        parts = [points_in_occupied(self.grid.occupancy, self.grid.aabb, n_uni, self.generator)]
        if rays is not None and self.batch - n_uni > 0:
            o, d, depth, opacity = rays
            parts.append(points_from_rays(o, d, depth, opacity, self.batch - n_uni, self.jitter, self.generator))
        x = torch.cat(parts).float()
        # a NaN point (from a non-finite render) would index the head's grid out of bounds
        x = torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
        lo, hi = self.grid.aabb[0], self.grid.aabb[1]
        x = torch.minimum(torch.maximum(x, lo), hi)
        w = sample_directions(x.shape[0], x.device, self.generator)
        return x, w

    def step(self, rays=None) -> torch.Tensor:
        """One step; rays: None or (origins [R, 3], dirs [R, 3], depth [R], opacity [R]) of the current
        camera batch. Returns the weighted loss (0-d device tensor). No host sync (but a refresh step
        samples the field's density grid); a non-finite loss or gradient skips the update on device."""
        if self.refresh_every and self.steps and self.steps % self.refresh_every == 0:
            self.refresh()
        x, w = self.sample(rays)
        loss = self.weight * distill_loss(self.head, self.grid, x, w)[0]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for p in self.head.parameters() if p.grad is not None]
        found = (~torch.isfinite(loss)).float().reshape(())
        torch._amp_foreach_non_finite_check_and_unscale_(grads, found, torch.ones((), device=loss.device))
        self.optimizer.found_inf = found
        self.optimizer.step()
        self.non_finite += found
        self.steps += 1
        return loss.detach()

    def state_dict(self) -> dict:
        """Optimiser, step count, non-finite counter and the density snapshot (not the head's parameters
        nor the generator: their owner saves those)."""
        return {"optimizer": self.optimizer.state_dict(), "steps": int(self.steps), "non_finite": self.non_finite,
                "grid": self.grid.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        dev = self.head.grid.device
        self.grid = MarchGrid.from_state(state["grid"], dev)
        self.head.set_probe(self.grid.density, copy=False)
        self.optimizer.load_state_dict(state["optimizer"])
        self.steps = int(state["steps"])
        self.non_finite = state["non_finite"].to(dev).reshape(()).clone()


class JointDistillation:
    """The Trainer hook for joint distillation ([visibility] enabled = true).

    Wire-up in Trainer: in __init__, `self.visibility = JointDistillation.from_trainer(self)` (None unless
    enabled); in step(), right after the field's optimiser step,
    `if self.visibility is not None: self.visibility.after_step(self, o, d, out)`.
    The head has its own optimiser; its targets are stop-gradient, so the field's update is unchanged.
    Its initial weights and its samples come from its own seed (CPU RNG forked for the init, a private
    generator for the samples), so enabling it leaves the Trainer's random streams where they were.
    Checkpoints carry state_dict() (head, optimiser, snapshot, generator): a resumed run continues it.
    """

    def __init__(self, vc, field, aabb: torch.Tensor, seed: int = 0):
        self.cfg = vc
        self.head = seeded_head(vc, aabb, seed)
        self.field = field
        self.generator = torch.Generator(device=aabb.device).manual_seed(seed)
        self.distiller: Distiller | None = None
        self.last_loss: torch.Tensor | None = None

    @staticmethod
    def from_trainer(trainer) -> "JointDistillation | None":
        vc = getattr(trainer.cfg, "visibility", None)
        if vc is None or not vc.enabled:
            return None
        return JointDistillation(vc, trainer.field, trainer.aabb, seed=trainer.cfg.train.seed + SEED_OFFSET)

    @property
    def steps(self) -> int:
        """Distillation steps so far."""
        return self.distiller.steps if self.distiller is not None else 0

    def _make_distiller(self, field, grid: MarchGrid | None = None) -> Distiller:
        vc = self.cfg
        return Distiller(self.head, field=field, grid=grid, lr=vc.lr, lr_grid=vc.lr_grid, weight=vc.weight,
                         batch=vc.batch, uniform_fraction=vc.uniform_fraction,
                         grid_resolution=vc.grid_resolution or None, refresh_every=vc.refresh_every,
                         generator=self.generator)

    def after_step(self, trainer, rays_o, rays_d, out) -> torch.Tensor | None:
        """After the optimiser step of field step `trainer.global_step` (0-based, not yet incremented):
        one distillation step once step >= warmup_steps, every `every` steps, on the batch's rays
        (rays_o, rays_d [R, 3]) and render `out` (depth, opacity [R]). Returns its loss (a device
        tensor) or None. The first one snapshots the density grid (a host sync, once)."""
        vc = self.cfg
        step = trainer.global_step
        if step < vc.warmup_steps or (vc.every > 1 and step % vc.every):
            return None
        if self.distiller is None:
            self.distiller = self._make_distiller(trainer.field)
        self.last_loss = self.distiller.step((rays_o, rays_d, out.depth, out.opacity))
        return self.last_loss

    def state_dict(self) -> dict:
        head = self.head.state_dict()
        if self.distiller is not None and self.head.probe_samples:
            del head["probe_density"]  # the distiller's snapshot (saved there); load_state_dict puts it back
        return {"head": head, "generator": self.generator.get_state(),
                "distiller": self.distiller.state_dict() if self.distiller is not None else None}

    def load_state_dict(self, state: dict) -> None:
        """Restore state_dict() but the generator (restore_trainer sets it with the other RNG states).
        A checkpoint from before the near-field probe continues its head without one (probe_samples 0)."""
        head = dict(state["head"])
        ds = state.get("distiller")
        vc = config_of_saved_head(self.cfg, head)
        if vc is not self.cfg:
            self.cfg = vc
            self.head = head_from_config(vc, self.head.aabb.cpu()).to(self.head.aabb.device)
        if ds is not None and self.head.probe_samples:
            head.setdefault("probe_density", ds["grid"]["density"].float()[..., None])
        self.head.load_state_dict(head)
        self.distiller = None
        if ds is not None:
            self.distiller = self._make_distiller(self.field, MarchGrid.from_state(ds["grid"], self.head.grid.device))
            self.distiller.load_state_dict(ds)
