"""PyTorch twins of the occupancy and march kernels (same signatures as in gridnerf/occupancy.py).

`march_torch` is the brute-force traversal: every dense sample of `reference.uniform_samples` on the grid
box, kept where the level-0 cell of its midpoint is occupied. Re-exported by gridnerf.reference.
Only torch is imported at module level: reference.py imports this module at its end.
"""
from __future__ import annotations

import torch

__all__ = ["scatter_max_torch", "decayed_max_torch", "pack_bits_torch", "unpack_bits_torch", "coarsen_bits_torch",
           "build_bitfield_torch", "march_torch", "cell_of_points_torch"]


def scatter_max_torch(indices: torch.Tensor, values: torch.Tensor, n_cells: int) -> torch.Tensor:
    """Per-cell maximum of sampled values: indices [N] int, values [N] float32 -> fresh [n_cells] float32,
    -1 where no sample fell."""
    fresh = torch.full((n_cells,), -1.0, dtype=torch.float32, device=values.device)
    return fresh.scatter_reduce(0, indices.long(), values.float(), reduce="amax", include_self=True)


def decayed_max_torch(density: torch.Tensor, fresh: torch.Tensor, decay: float) -> torch.Tensor:
    """[C] float32: max(density * decay, fresh) where density >= 0 (seen) and fresh >= 0 (sampled), else density."""
    keep = (density < 0) | (fresh < 0)
    return torch.where(keep, density, torch.maximum(density * decay, fresh))


def pack_bits_torch(density: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
    """density [C] float32, threshold [1] -> bitfield [ceil(C / 8)] uint8, bit set where density > threshold."""
    occ = density.reshape(-1) > threshold.reshape(())
    return _pack(occ)


def unpack_bits_torch(bits: torch.Tensor, n_cells: int) -> torch.Tensor:
    """bitfield [>= ceil(n_cells / 8)] uint8 -> occupied [n_cells] bool."""
    shifts = torch.arange(8, device=bits.device, dtype=torch.uint8)
    return ((bits[:, None] >> shifts) & 1).bool().reshape(-1)[:n_cells]


def coarsen_bits_torch(fine: torch.Tensor, fine_res) -> torch.Tensor:
    """A level's bitfield for cells [rx, ry, rz] -> the next coarser level (ceil(r / 2) per axis): a coarse
    cell is occupied if any of its children is."""
    rx, ry, rz = (int(r) for r in fine_res)
    occ = unpack_bits_torch(fine, rx * ry * rz).reshape(rx, ry, rz)
    occ = torch.nn.functional.pad(occ, (0, rz % 2, 0, ry % 2, 0, rx % 2))
    cx, cy, cz = occ.shape[0] // 2, occ.shape[1] // 2, occ.shape[2] // 2
    return _pack(occ.reshape(cx, 2, cy, 2, cz, 2).any(5).any(3).any(1).reshape(-1))


def build_bitfield_torch(density: torch.Tensor, threshold: torch.Tensor, n_levels: int) -> torch.Tensor:
    """density [X, Y, Z], threshold [1] -> every level's bitfield, concatenated (finest first) [bytes] uint8."""
    res = tuple(density.shape)
    parts = [pack_bits_torch(density, threshold)]
    for _ in range(n_levels - 1):
        parts.append(coarsen_bits_torch(parts[-1], res))
        res = tuple(-(-r // 2) for r in res)
    return torch.cat(parts)


def cell_of_points_torch(x: torch.Tensor, aabb: torch.Tensor, res) -> torch.Tensor:
    """Level-0 cell [N, 3] long of points x [N, 3] (clamped into the grid), by the march kernel's formula."""
    lo, hi = aabb[0].to(x), aabb[1].to(x)
    r = torch.tensor([float(v) for v in res], dtype=x.dtype, device=x.device)
    u = (x - lo) * (r / (hi - lo))
    return torch.floor(torch.minimum(torch.clamp(u, min=0.0), r - 1)).long()


def march_torch(rays_o, rays_d, aabb, bitfield, levels, step: float, capacity: int | None = None,
                k_from: torch.Tensor | None = None, limit: int = 0, with_resume: bool = False):
    """Twin of `occupancy.march` by brute force: all dense samples on the grid box, kept where the cell of
    the midpoint is occupied (level 0 only; the coarser levels are an acceleration and change nothing);
    rounds by selecting from them (k >= k_from[r], the first `limit` a ray, resume = the next one's k).
    Returns (ray_indices [S] int32, t_start, t_end [S], demand [] int64[, resume [R] int32])."""
    from .reference import uniform_samples

    rx, ry, rz = (int(v) for v in levels[0, :3].tolist())
    aabb = aabb.to(rays_o)
    ray_idx, t0, t1 = uniform_samples(rays_o, rays_d, aabb, step)
    mid = 0.5 * (t0 + t1)
    x = rays_o[ray_idx] + mid[:, None] * rays_d[ray_idx].to(rays_o)
    c = cell_of_points_torch(x, aabb, (rx, ry, rz))
    occ = unpack_bits_torch(bitfield, rx * ry * rz)
    live = t1 > t0  # dead slots may sit at t = inf (rays missing the box): never index with them
    keep = live & occ[torch.where(live, (c[:, 0] * ry + c[:, 1]) * rz + c[:, 2], 0)]
    ray_idx, t0, t1 = ray_idx[keep].int(), t0[keep], t1[keep]
    n = rays_o.shape[0]
    resume = torch.full((n,), -1, dtype=torch.int32, device=rays_o.device)
    if k_from is not None or limit > 0:
        k = torch.round(t0 / step).long()
        if k_from is not None:
            after = k >= k_from.long()[ray_idx.long()]
            ray_idx, t0, t1, k = ray_idx[after], t0[after], t1[after], k[after]
        if limit > 0:
            rays = torch.arange(n, device=ray_idx.device, dtype=ray_idx.dtype)
            first = torch.searchsorted(ray_idx.contiguous(), rays)
            rank = torch.arange(ray_idx.shape[0], device=ray_idx.device) - first[ray_idx.long()]
            nxt = rank == limit
            resume[ray_idx[nxt].long()] = k[nxt].int()
            take = rank < limit
            ray_idx, t0, t1 = ray_idx[take], t0[take], t1[take]
    demand = torch.tensor(ray_idx.shape[0], dtype=torch.int64, device=rays_o.device)
    if capacity is not None:
        s, pad = min(ray_idx.shape[0], capacity), max(0, capacity - ray_idx.shape[0])
        ray_idx = torch.cat([ray_idx[:s], ray_idx.new_full((pad,), n)])
        t0, t1 = torch.cat([t0[:s], t0.new_zeros(pad)]), torch.cat([t1[:s], t1.new_zeros(pad)])
    return (ray_idx, t0, t1, demand, resume) if with_resume else (ray_idx, t0, t1, demand)


def _pack(occ: torch.Tensor) -> torch.Tensor:
    """bool [C] -> [ceil(C / 8)] uint8, cell i at bit (i & 7) of byte (i >> 3)."""
    pad = (-occ.shape[0]) % 8
    occ = torch.cat([occ, occ.new_zeros(pad)]).reshape(-1, 8).to(torch.uint8)
    shifts = torch.arange(8, device=occ.device, dtype=torch.uint8)
    return (occ << shifts).sum(-1).to(torch.uint8)
