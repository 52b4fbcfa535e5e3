"""The visibility head of relightable training: distilled from the final MarchGrid at the shading
origins x + bias n of the training views, directions in the hemisphere of n."""
from __future__ import annotations

import time

import torch

from ..types import Surface
from ..visibility import (Distiller, MarchGrid, VisibilityHead, points_from_weights, points_in_occupied,
                          sample_directions)
from .train import RelightTrainer


def into_hemisphere(w: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """Directions w [N, 3] flipped into the hemisphere of normal [N, 3] (w . n >= 0)."""
    return w * torch.where((w * normal).sum(-1, keepdim=True) < 0, -1.0, 1.0)


class ShadingDistiller(Distiller):
    """A Distiller whose near-surface points are the shading origins x + bias n of camera rays (where
    relighting queries the head), jittered isotropically, with directions flipped into the hemisphere
    of n (the only ones a light can shade from); the rest uniform in occupied cells, directions uniform.

    origins, normals: [M, 3] candidate points and their normals; weights [M] (e.g. the rays' opacity).
    """

    def __init__(self, head, grid, origins, normals, weights, jitter: float, **kwargs):
        super().__init__(head, grid=grid, refresh_every=0, jitter=jitter, **kwargs)
        self.origins, self.normals = origins.detach().float(), normals.detach().float()
        self.weights = weights.detach().float()

    def sample(self, rays=None):
        n_uni = int(round(self.batch * self.uniform_fraction))
        dev = self.origins.device
        x_uni = points_in_occupied(self.grid.occupancy, self.grid.aabb, n_uni, self.generator)
        w_uni = sample_directions(n_uni, dev, self.generator)
        x_s, idx = points_from_weights(self.origins, self.weights, self.batch - n_uni, self.jitter, self.generator,
                                       return_index=True)
        w_s = into_hemisphere(sample_directions(idx.shape[0], dev, self.generator), self.normals[idx])
        x = torch.cat([x_uni, x_s])
        x = torch.minimum(torch.maximum(x, self.grid.aabb[0]), self.grid.aabb[1])
        return x, torch.cat([w_uni, w_s])


def distill_head(trainer: RelightTrainer, grid: MarchGrid, surfaces: list[Surface]) -> tuple[VisibilityHead, float]:
    """A VisibilityHead distilled from `grid` at the shading origins of `surfaces`; returns (head, seconds)."""
    cfg = trainer.cfg
    t0 = time.perf_counter()
    head = VisibilityHead(trainer.aabb, cfg.head_resolution, cfg.head_feat_dim, cfg.head_hidden).to(trainer.device)
    x = torch.cat([s.point for s in surfaces])
    n = torch.cat([s.normal for s in surfaces])
    a = torch.cat([s.opacity for s in surfaces])
    gen = torch.Generator(device=trainer.device).manual_seed(cfg.seed + 1)
    dist = ShadingDistiller(head, grid, x + trainer.bias * n, n, a, jitter=grid.step, batch=cfg.distill_batch,
                            uniform_fraction=cfg.distill_uniform, generator=gen)
    for _ in range(cfg.distill_steps):
        dist.step()
    if trainer.device.type == "cuda":
        torch.cuda.synchronize(trainer.device)
    return head.eval(), time.perf_counter() - t0
