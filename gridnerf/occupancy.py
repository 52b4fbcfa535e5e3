"""Occupancy grid: a decayed-max density grid with a multi-level bitfield, and the skipping march.

The functional core lives in `gridnerf.ops` (`scatter_max`, `decayed_max`, `pack_bits`, `coarsen_bits`,
`build_bitfield`, `march`; twins in `gridnerf.twins`). Here sits `OccupancyGrid`, an nn.Module (buffers,
so `.to(device)` and state dicts work) that reaches the user's network only through callbacks, as
nerfacc's OccGridEstimator does, and `SampleBudget`, the adaptive ray count for a fixed sample buffer.
Nothing in `OccupancyGrid.update` or in `sample` with grad enabled reads a device value on the host.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .occupancy_rule import DEFAULT_THRESHOLD, density_threshold
from .marching import BoxMarch
from .ops import build_bitfield, decayed_max, level_table, scatter_max
from .rays import project
from .sampling import optical_depth_before, transmittance_before
from .twins import build_bitfield_torch, unpack_bits_torch
from .types import as_resolution

ROUND_GROWTH = 2  # each rendering round takes this many times the samples a ray of the one before

UNSEEN = -1.0  # density of a cell no training camera sees: never updated, never occupied
_EVAL_CHUNK = 1 << 18  # points per density_fn call in update()


class OccupancyGrid(nn.Module):
    """Occupancy estimator over a box (nerfacc's OccGridEstimator pattern, instant-ngp's rules).

    Buffers: `density` [X, Y, Z] float32, the decayed maximum of sigma at jittered points per cell (UNSEEN for
    cells no camera sees; in contracted space sigma times how much longer than `step` the cell's samples can
    be, marcher.step_growth, so the threshold below stays a bound on one sample's opacity); `bitfield`
    [bytes] uint8, cells with density > `threshold` [1] = min(mean density,
    density_threshold(tau, step)) (gridnerf.occupancy_rule: a step through the cell more opaque than tau, or
    denser than the mean) and `n_levels - 1` coarser any-child levels;
    `aabb` [2, 3] the grid box (tightened by `tighten`), `scene_aabb` the box it started from; `n_updates`.
    Until warm-up ends every seen cell counts as occupied.

    sample() with grad enabled (training) fills a fixed buffer of `capacity` slots with no host sync;
    without grad (rendering) it returns exactly the samples, minus those behind transmittance < early_stop_eps.
    `marcher` (gridnerf.marching) is how it marches: the linear box (default) or contracted space.
    """

    def __init__(self, aabb: torch.Tensor, resolution=128, levels: int = 4, step: float | None = None,
                 update_every: int = 16, warmup_steps: int = 256, decay: float = 0.95,
                 threshold: float = DEFAULT_THRESHOLD, tighten_box: bool = False, max_samples: int = 1 << 18,
                 early_stop_eps: float = 1e-4, seed: int = 0, tighten_step: int = 0, round_samples: int = 0,
                 marcher=None, march_segments: int = 1):
        super().__init__()
        self.marcher = marcher if marcher is not None else BoxMarch()
        aabb = aabb.detach().float().clone()
        res = as_resolution(resolution)
        self.step = step if step is not None else math.sqrt(3.0) * float((aabb[1] - aabb[0]).max()) / 1024
        self.n_levels = max(1, min(int(levels), 1 + int(math.log2(max(res)))))
        self.update_every = update_every
        self.warmup_steps = warmup_steps
        self.decay = decay
        self.tau = threshold  # an opacity per step (occupancy_rule)
        density_threshold(threshold, self.step)  # ConfigError now for a tau outside [0, 1)
        self.tighten_box = tighten_box
        self.tighten_step = tighten_step  # tighten at the first update past warm-up and this step
        self.max_samples = max_samples
        self.early_stop_eps = early_stop_eps
        self.round_samples = round_samples  # rendering marches in rounds of this many samples a ray (0: one pass)
        self.march_segments = march_segments  # threads a ray in the training march (ops.march's segments)
        self.seed = seed
        self.register_buffer("scene_aabb", aabb)
        self.register_buffer("aabb", aabb.clone())
        dev = aabb.device  # build on the box's device: the GPU machine's Warp has no CPU device
        self.register_buffer("density", torch.zeros(res, device=dev))
        self.register_buffer("threshold", torch.zeros(1, device=dev))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.int64, device=dev))
        # [1] bool: tightened once already (also when the crop kept the whole box), so a resumed run
        # does not tighten again; _tightened is its host copy
        self.register_buffer("tightened_flag", torch.zeros(1, dtype=torch.bool, device=dev))
        self.register_buffer("bitfield", torch.zeros(0, dtype=torch.uint8, device=dev))
        self.register_buffer("levels", torch.zeros(0, 4, dtype=torch.int32, device=dev), persistent=False)
        self._set_occupied(torch.ones(res, dtype=torch.bool, device=dev))
        self._generators: dict[str, torch.Generator] = {}
        self._tightened = False
        self.capacity = max_samples
        self.demand = torch.zeros((), dtype=torch.int64, device=dev)
        self._stats = None  # rendering sample counters: off until reset_stats() starts them

    @classmethod
    def from_config(cls, cfg, aabb: torch.Tensor, step: float, early_stop_eps: float = 1e-4, seed: int = 0,
                    round_samples: int = 0, marcher=None):
        """From an OccupancyConfig; `step` is the marching step the threshold refers to."""
        return cls(aabb, cfg.resolution, cfg.levels, step, cfg.update_every, cfg.warmup_steps, cfg.decay,
                   cfg.threshold, cfg.tighten_box, cfg.max_samples, early_stop_eps, seed, cfg.tighten_step,
                   round_samples, marcher, cfg.march_segments)

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(self.density.shape)

    @property
    def tightened(self) -> bool:
        """Whether the box was tightened (once, past warm-up and tighten_step, with tighten_box)."""
        return self._tightened

    def cell_size(self) -> torch.Tensor:
        """[3] side lengths of a level-0 cell."""
        # from the device level table: a resolution built from host numbers (torch.tensor, or numbers
        # written into a tensor) is a host-to-device copy, which waits for the GPU in every update
        return (self.aabb[1] - self.aabb[0]) / self.levels[0, :3].to(self.aabb.dtype)

    def occupied(self, level: int = 0) -> torch.Tensor:
        """Occupancy of one level as a bool grid [rx, ry, rz]."""
        rx, ry, rz, offset = self.levels[level].tolist()
        return unpack_bits_torch(self.bitfield[offset:], rx * ry * rz).reshape(rx, ry, rz)

    def occupied_fraction(self) -> float:
        """Fraction of level-0 cells marked occupied (host sync)."""
        return float(self.occupied(0).float().mean())

    # -- upkeep -------------------------------------------------------------------------------------------

    def _set_levels(self):
        rows, _ = level_table(self.resolution, self.n_levels)
        self.levels = torch.tensor(rows, dtype=torch.int32, device=self.density.device)

    def _set_occupied(self, occupied: torch.Tensor):
        """Level table and bitfield (all levels) from a bool grid [X, Y, Z] of the density's shape.

        By the torch twin (bit-identical to the kernels, tested): it runs at construction, which must
        launch no Warp kernel, as a module built on the CPU and moved to CUDA may sit where Warp has no
        CPU compiler; and it is rare (construction, mark_invisible, tighten), never per step."""
        self._set_levels()
        self.bitfield = build_bitfield_torch(occupied.float(), torch.full((1,), 0.5, device=occupied.device),
                                             self.n_levels)

    def _generator(self, device: torch.device) -> torch.Generator:
        key = str(device)
        if key not in self._generators:
            self._generators[key] = torch.Generator(device=device).manual_seed(self.seed)
        return self._generators[key]

    def _cell_points(self, cells: torch.Tensor, jitter: torch.Tensor | None) -> torch.Tensor:
        """World points [N, 3] in cells [N] (linear index): the centre, or centre + jitter in [-0.5, 0.5)."""
        _, ry, rz = self.resolution
        c = cells.long()
        ijk = torch.stack([c // (ry * rz), (c // rz) % ry, c % rz], -1).float() + 0.5
        if jitter is not None:
            ijk = ijk + jitter
        return self.aabb[0] + ijk * self.cell_size()

    def _occupied_cells(self, m: int, gen: torch.Generator) -> torch.Tensor:
        """m cells [m] int32, sync-free: every occupied cell if at most m are (else a random cyclic window of
        them), the remaining slots random cells."""
        n = self.density.numel()
        dev = self.density.device
        occ = self.density.reshape(-1) > self.threshold
        rank = torch.cumsum(occ, 0) - 1
        count = torch.clamp(rank[-1:] + 1, min=1)
        shift = torch.randint(n, (1,), device=dev, generator=gen)
        slot = torch.remainder(rank + shift, count)
        slot = torch.where(occ & (slot < m), slot, torch.full_like(slot, m))
        out = torch.randint(n, (m + 1,), device=dev, generator=gen, dtype=torch.int32)
        out.scatter_(0, slot, torch.arange(n, device=dev, dtype=torch.int32))  # duplicates only in dump slot m
        return out[:m]

    @torch.no_grad()
    def update(self, step: int, density_fn) -> bool:
        """Refresh the grid if `step` is a multiple of update_every; density_fn(x [N, 3]) -> sigma [N].

        Warm-up (step < warmup_steps) evaluates every cell and keeps every seen cell occupied; later a
        random quarter of the cells plus the occupied ones (up to another quarter) are evaluated and cells
        at or under `threshold` are skipped. With tighten_box the box is tightened once, at the first update
        past warm-up and tighten_step (a young field's floaters would keep it loose).
        Returns whether it updated. No host sync (tightening aside, which happens once).
        """
        if step % self.update_every:
            return False
        n = self.density.numel()
        dev = self.density.device
        gen = self._generator(dev)
        warm = step < self.warmup_steps
        if warm:
            cells = torch.arange(n, device=dev, dtype=torch.int32)
        else:
            cells = torch.cat([torch.randint(n, (n // 4,), device=dev, generator=gen, dtype=torch.int32),
                               self._occupied_cells(n // 4, gen)])
        jitter = torch.rand(cells.shape[0], 3, device=dev, generator=gen) - 0.5
        x = self._cell_points(cells, jitter)
        sigma = torch.cat([density_fn(x[s:s + _EVAL_CHUNK]).reshape(-1).float() for s in range(0, x.shape[0], _EVAL_CHUNK)])
        sigma = torch.nan_to_num(sigma, nan=0.0, posinf=torch.finfo(torch.float32).max).clamp(min=0.0)
        growth = self.marcher.step_growth(x, self.aabb, self.resolution)
        if growth is not None:  # longer steps than the threshold's: as opaque as a density that much higher
            sigma = sigma * growth
        fresh = scatter_max(cells, sigma, n)
        self.density = decayed_max(self.density.reshape(-1), fresh, self.decay).reshape(self.resolution)
        self.rebuild(step)
        self.n_updates += 1
        if self.tighten_box and not warm and step >= self.tighten_step and not self._tightened:
            self.tighten()
        return True

    @torch.no_grad()
    def rebuild(self, step: int, recompute_threshold: bool = True) -> None:
        """Threshold [1] = min(mean seen density, density_threshold(tau, step)) and bitfield from the density
        [X, Y, Z], as update(step) sets them; during warm-up (step < warmup_steps) every seen cell is occupied.
        No host sync."""
        if recompute_threshold:
            seen = self.density >= 0
            mean = self.density.clamp(min=0.0).sum() / seen.sum().clamp(min=1)
            self.threshold = torch.clamp(mean, max=density_threshold(self.tau, self.step)).reshape(1)
        # During warm-up nothing is skipped yet: a young field's density says little, and a voxel grid only
        # learns where rays sample, so skipping early would freeze empty-looking cells that hold matter.
        marching = torch.full_like(self.threshold, UNSEEN / 2) if step < self.warmup_steps else self.threshold
        self.bitfield = build_bitfield(self.density, marching, self.n_levels)

    @torch.no_grad()
    def mark_invisible(self, c2w: torch.Tensor, intrinsics: torch.Tensor, width: int, height: int,
                       near: float = 0.0) -> None:
        """Mark UNSEEN every cell that no camera sees: c2w [N, 4, 4] (OpenGL), intrinsics [N, 4] (fx, fy, cx, cy).

        A cell counts as seen if its bounding sphere reaches into some camera's image, in front of `near`.
        """
        cells = torch.arange(self.density.numel(), device=self.density.device)
        centres = self._cell_points(cells, None)
        radius = 0.5 * float(torch.linalg.norm(self.cell_size()))
        seen = torch.zeros(cells.shape[0], dtype=torch.bool, device=cells.device)
        c2w = c2w.to(centres)
        intrinsics = intrinsics.to(centres)
        for i in range(c2w.shape[0]):
            depth, u, v, inv = project(centres, c2w[i], intrinsics[i])
            mu, mv = intrinsics[i, 0] * radius * inv, intrinsics[i, 1] * radius * inv
            seen |= (depth > near - radius) & (u > -mu) & (u < width + mu) & (v > -mv) & (v < height + mv)
        seen = seen.reshape(self.resolution)
        self.density = torch.where(seen, self.density, torch.full_like(self.density, UNSEEN))
        self._set_occupied(self.occupied() & seen)

    @torch.no_grad()
    def tighten(self) -> torch.Tensor:
        """Crop the grid to the occupied cells plus a one-cell margin (whole cells, so every kept cell keeps
        its value and bits); returns the new box [2, 3]. No-op without occupied cells. Host sync."""
        occ = self.occupied(0)
        self._tightened = True
        self.tightened_flag.fill_(True)
        if not bool(occ.any()):
            return self.aabb
        idx = occ.nonzero()
        res = torch.tensor(self.resolution, device=idx.device)
        lo = torch.clamp(idx.amin(0) - 1, min=0)
        hi = torch.minimum(idx.amax(0) + 2, res)
        cs = self.cell_size()
        (x0, y0, z0), (x1, y1, z1) = lo.tolist(), hi.tolist()
        self.aabb = torch.stack([self.aabb[0] + lo * cs, self.aabb[0] + hi * cs])
        self.density = self.density[x0:x1, y0:y1, z0:z1].contiguous()
        self._set_occupied(occ[x0:x1, y0:y1, z0:z1])
        return self.aabb

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Tightening changes buffer shapes: take the checkpoint's shapes before the default copy.
        for name in ("density", "bitfield"):
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name], device=self.density.device))
        if prefix + "tightened_flag" not in state_dict and prefix + "aabb" in state_dict:  # an older checkpoint
            cropped = not torch.equal(state_dict[prefix + "aabb"].cpu(), state_dict[prefix + "scene_aabb"].cpu())
            state_dict[prefix + "tightened_flag"] = torch.tensor([cropped])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._set_levels()
        self._tightened = bool(self.tightened_flag)

    # -- sampling -----------------------------------------------------------------------------------------

    def sample(self, field, rays_o: torch.Tensor, rays_d: torch.Tensor, step: float):
        """Packed samples (ray_indices [S] int32, t_start [S], t_end [S]) sorted by ray, for render_rays.

        With grad enabled (training): S = self.capacity (<= max_samples, planned by SampleBudget) and no
        host sync; unused slots belong to a dummy ray R and have zero length, and `self.demand` keeps the
        untruncated count (device). Without grad (rendering): exact size, and the samples behind
        transmittance < early_stop_eps (field.density evaluated on every marched sample) are dropped.
        """
        if torch.is_grad_enabled():
            ray_idx, t0, t1, self.demand = self.marcher.march(rays_o, rays_d, self.aabb.to(rays_o), self.bitfield,
                                                              self.levels, step, self.capacity,
                                                              segments=self.march_segments)
            return ray_idx, t0, t1
        return self._render_samples(field, rays_o, rays_d, step, decode=False)[:3]

    def sample_counts(self, rays_o: torch.Tensor, rays_d: torch.Tensor, step: float) -> torch.Tensor:
        """Samples a rendering march gives each ray (before early termination) -> [R] int32, no host sync."""
        return self.marcher.counts(rays_o, rays_d, self.aabb.to(rays_o), self.bitfield, self.levels, step)

    def sample_decoded(self, field, rays_o: torch.Tensor, rays_d: torch.Tensor, step: float):
        """Rendering only (no grad): sample()'s exact samples plus the field's decoding of them,
        -> (ray_indices [S] int32, t_start [S], t_end [S], sigma [S], geometry features [S, G]) from
        field.decode(x). Early termination decodes every marched sample anyway, so the renderer then needs
        only field.color() on the kept ones instead of a second density pass."""
        return self._render_samples(field, rays_o, rays_d, step, decode=True)

    def _render_samples(self, field, rays_o: torch.Tensor, rays_d: torch.Tensor, step: float, decode: bool):
        if self.round_samples > 0 and self.early_stop_eps > 0 and rays_o.shape[0]:
            ray_idx, t0, t1, sigma, geo, marched = self._render_rounds(field, rays_o, rays_d, step, decode)
            self._count(rays_o, rays_d, step, marched, t0.shape[0])
            return ray_idx, t0, t1, sigma, geo
        ray_idx, t0, t1, _ = self.marcher.march(rays_o, rays_d, self.aabb.to(rays_o), self.bitfield, self.levels, step)
        marched = t0.shape[0]
        sigma = geo = None
        if decode or (self.early_stop_eps > 0 and marched):
            mid = 0.5 * (t0 + t1)
            idx = ray_idx.long()
            x = self.marcher.points(rays_o[idx], rays_d[idx], mid)
            if decode:
                sigma, geo = field.decode(x)
            else:
                sigma = field.density(x)
            if self.early_stop_eps > 0 and marched:
                keep = transmittance_before(sigma.to(t0.dtype), t0, t1, ray_idx, rays_o.shape[0]) >= self.early_stop_eps
                kept = keep.nonzero().squeeze(1)  # one host sync for the gathers (a mask index syncs each)
                ray_idx, t0, t1 = ray_idx[kept], t0[kept], t1[kept]
                if decode:
                    sigma, geo = sigma[kept], geo[kept]
        self._count(rays_o, rays_d, step, marched, t0.shape[0])
        return ray_idx, t0, t1, sigma, geo

    def _render_rounds(self, field, rays_o: torch.Tensor, rays_d: torch.Tensor, step: float, decode: bool):
        """The early-terminated samples of _render_samples, marched in rounds so that a ray stops being
        marched (and decoded) once it is opaque: round i takes at most round_samples * ROUND_GROWTH^i
        samples of each ray still live, from where its last round stopped; a ray leaves once its
        transmittance is below early_stop_eps or its samples are used up. The kept samples are the one-pass
        ones (the same transmittance rule, accumulated across rounds in float64), sorted by ray (a stable
        sort: rounds come in t order); identical up to float64 rounding of a transmittance at the threshold.
        Three host syncs a round (the sizes of the march, of the kept samples and of the live rays).
        -> (ray_idx, t0, t1, sigma, geo (None unless decode), marched)."""
        n, dev = rays_o.shape[0], rays_o.device
        aabb = self.aabb.to(rays_o)
        live = torch.arange(n, device=dev)
        k_from = None  # the first round starts every ray at the box
        optical = torch.zeros(n, dtype=torch.float64, device=dev)  # of the live rays' samples so far
        parts, marched, limit = [], 0, self.round_samples
        while live.shape[0]:
            o, d = rays_o[live], rays_d[live]
            idx, t0, t1, _, resume = self.marcher.march(o, d, aabb, self.bitfield, self.levels, step, k_from=k_from,
                                                        limit=limit, with_resume=True)
            marched += t0.shape[0]
            x = self.marcher.points(o[idx.long()], d[idx.long()], 0.5 * (t0 + t1))
            sigma, geo = field.decode(x) if decode else (field.density(x), None)
            before, total = optical_depth_before(sigma.to(t0.dtype), t0, t1, idx, live.shape[0])
            kept = (torch.exp(-(optical[idx.long()] + before)) >= self.early_stop_eps).nonzero().squeeze(1)
            parts.append((live[idx[kept].long()], t0[kept], t1[kept], sigma[kept], geo[kept] if decode else None))
            optical = optical + total
            going = ((resume >= 0) & (torch.exp(-optical) >= self.early_stop_eps)).nonzero().squeeze(1)
            live, k_from, optical = live[going], resume[going], optical[going]
            limit = min(limit * ROUND_GROWTH, 1 << 24)  # a ray's samples a round: int32-safe in the kernel
        ray_idx = torch.cat([p[0] for p in parts])
        order = torch.sort(ray_idx, stable=True).indices
        t0, t1, sigma = (torch.cat([p[i] for p in parts])[order] for i in (1, 2, 3))
        geo = torch.cat([p[4] for p in parts])[order] if decode else None
        return ray_idx[order].int(), t0, t1, sigma, geo, marched

    def _count(self, rays_o, rays_d, step: float, marched: int, rendered: int) -> None:
        """Add a rendering chunk to the sample counters (when reset_stats() started them)."""
        if self._stats is not None:
            box = self.marcher.dense_samples(rays_o, rays_d, self.scene_aabb, step)
            self._stats["rays"] += rays_o.shape[0]
            self._stats["box_samples"] = self._stats["box_samples"] + box  # a device sum: read in sample_stats()
            self._stats["marched_samples"] += marched
            self._stats["rendered_samples"] += rendered

    def reset_stats(self, enabled: bool = True) -> None:
        """Start (or restart) counting the rendering samples; enabled=False stops. Counting is off until
        started: the dense-sample count of the box costs ~25 small ops a render chunk."""
        self._stats = {"rays": 0, "box_samples": 0, "marched_samples": 0, "rendered_samples": 0} if enabled else None

    def sample_stats(self) -> dict:
        """Counters of the rendering (no-grad) samples since reset_stats(), and the derived fractions:
        skipped_fraction (of the dense samples in the scene box, never marched: empty, or with rendering
        rounds also behind an opaque ray's last round), terminated_fraction (of the marched samples, dropped
        by early termination), samples_per_ray (rendered)."""
        if self._stats is None:
            raise RuntimeError("sample_stats(): call reset_stats() before rendering to count samples")
        s = dict(self._stats)
        s["box_samples"] = int(s["box_samples"])
        s["skipped_fraction"] = 1.0 - s["marched_samples"] / max(1, s["box_samples"])
        s["terminated_fraction"] = 1.0 - s["rendered_samples"] / max(1, s["marched_samples"])
        s["samples_per_ray"] = s["rendered_samples"] / max(1, s["rays"])
        return s


class SampleBudget:
    """Ray count and sample buffer size per training step, planned from an earlier step's demand with no
    host sync: record() copies the demand (a device count) to pinned host memory without blocking, and
    plan() uses it once the copy has landed (a CUDA event says so), usually one step late.

    With s = demand / rays from the last landed record: rays = min(max_rays, fill * max_samples / s) and
    capacity = min(max_samples, headroom * rays * s) rounded up to a multiple of `granule`, so a batch
    whose rays need few samples does not pay for a full buffer. Before any record: (max_rays, max_samples).
    """

    def __init__(self, max_samples: int, max_rays: int, fill: float = 0.9, headroom: float = 1.15,
                 min_rays: int = 64, granule: int = 1 << 10):
        self.max_samples = max_samples
        self.max_rays = max_rays
        self.fill = fill
        self.headroom = headroom
        self.min_rays = min(min_rays, max_rays)
        self.granule = granule
        self.rays, self.capacity = max_rays, max_samples
        self.last_rays = max_rays  # the rays of the step record() saw last (what progress counters add up)
        self._host = None
        self._event = None
        self._pending_rays = 0

    def record(self, demand: torch.Tensor, n_rays: int) -> None:
        """Note the untruncated sample count (device tensor) of a step that used n_rays rays."""
        if self._host is None:
            cuda = demand.device.type == "cuda"
            self._host = torch.zeros(1, dtype=torch.int64, pin_memory=cuda)
            self._event = torch.cuda.Event() if cuda else None
        self._host.copy_(demand.reshape(1), non_blocking=True)
        if self._event is not None:
            self._event.record()
        self._pending_rays = n_rays
        self.last_rays = n_rays

    def plan(self) -> tuple[int, int]:
        """(rays, buffer capacity) for the next step."""
        if self._pending_rays and (self._event is None or self._event.query()):
            per_ray = max(int(self._host.numpy()[0]) / self._pending_rays, 1e-3)  # host memory: no sync
            self._pending_rays = 0
            rays = min(self.max_rays, self.fill * self.max_samples / per_ray)
            self.rays = int(max(self.min_rays, rays))
            need = self.headroom * self.rays * per_ray
            self.capacity = int(min(self.max_samples, self.granule * math.ceil(need / self.granule)))
        return self.rays, self.capacity
