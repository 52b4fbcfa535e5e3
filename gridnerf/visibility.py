"""NeRV-style visibility head: V(x, w) and D(x, w) in one query, distilled from the density grid.

V(x, w) = exp(-int_0^inf sigma(x + s w) ds) and D(x, w) = int_0^inf T(t) sigma(x + t w) t dt (the expected
termination depth, NOT normalised by 1 - V; the hit depth given a hit is D / (1 - V)), both to the exit
of the scene box. Targets come from marching a stop-gradient density vertex grid sampled from the field
(kernels/visibility.py, with empty-cell skipping), so the head follows the shape and never pulls it.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .density_grid import density_grid, occupancy_from_density
from .ops import head_input_width, head_inputs, visibility_march


class VisibilityHead(nn.Module):
    """Coarse latent grid [R, R, R, F] (Warp trilinear) + Fourier encodings of the normalised position
    and of the direction, decoded by a small MLP into V = sigmoid(.) and D = t_exit * sigmoid(.).

    With probe_samples K > 0 the MLP also reads a near-field probe: log(1 + sigma h) of a stop-gradient
    density grid (the distillation snapshot, set by set_probe) at x + k h w, k = 1..K, h = probe_spacing
    voxels of that grid. The occlusion right next to a surface point (whether w points into the surface)
    is the sharpest part of V; a coarse latent grid smears it, the probe reads it (lego, CPU: mean |dV|
    0.059 -> 0.032 with K = 8 at equal steps). The probe grid is a buffer (saved with the head), so the
    head never pulls the field.

    The sigmoid times the box-exit distance keeps D in [0, t_exit] with a gradient everywhere (a clamp
    of a softplus would stop the gradient wherever it bites).
    One Warp kernel (ops_visibility.head_inputs) builds the MLP input and t_exit; its column order
    [feats | fourier(w) | fourier(2 unit - 1) | probe] is what saved heads were trained on.
    forward(x [N, 3], w [N, 3] unit) -> (V [N], D [N]).
    """

    def __init__(self, aabb: torch.Tensor, resolution: int = 32, feat_dim: int = 8, hidden: int = 64,
                 layers: int = 3, dir_freqs: int = 4, pos_freqs: int = 2, init_scale: float = 0.1,
                 probe_samples: int = 0, probe_spacing: float = 1.0):
        super().__init__()
        self.register_buffer("aabb", aabb.detach().clone().float())
        self.dir_freqs = dir_freqs
        self.pos_freqs = pos_freqs
        self.probe_samples = probe_samples
        self.probe_spacing = probe_spacing
        self.grid = nn.Parameter(torch.empty(resolution, resolution, resolution, feat_dim)
                                 .uniform_(-init_scale, init_scale))
        # the probe's density grid [X, Y, Z, 1] and its spacing h (0-d); a 2^3 zero grid until set_probe
        self.register_buffer("probe_density", torch.zeros(2, 2, 2, 1))
        self.register_buffer("probe_step", torch.zeros(()))
        self.register_buffer("probe_voxel", self.aabb[1] - self.aabb[0], persistent=False)  # [3]
        n_in = head_input_width(feat_dim, dir_freqs, pos_freqs, probe_samples)
        mods, width = [], n_in
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
            width = hidden
        mods.append(nn.Linear(width, 2))
        self.mlp = nn.Sequential(*mods)
        with torch.no_grad():
            self.mlp[-1].bias.copy_(torch.tensor([2.0, -1.0]))  # start mostly visible, shallow depth

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(self.grid.shape[:3])

    @torch.no_grad()
    def set_probe(self, density: torch.Tensor, copy: bool = True) -> None:
        """Use the vertex density grid [X, Y, Z] over this head's box as the probe (detached; copied unless
        copy=False: the Distiller hands over its snapshot, which nothing writes in place)."""
        if not self.probe_samples:
            return
        dens = density.detach().float().reshape(*density.shape[:3], 1).contiguous().to(self.aabb.device)
        self.probe_density = dens.clone() if copy else dens
        self._set_probe_voxel()
        self.probe_step = (self.probe_spacing * self.probe_voxel.min()).reshape(())

    def _set_probe_voxel(self) -> None:
        # divisors are python numbers: a tensor of the shape built on the device would be a host copy
        ext = self.aabb[1] - self.aabb[0]
        self.probe_voxel = torch.stack([ext[i] / max(1, self.probe_density.shape[i] - 1) for i in range(3)])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the probe grid's shape follows the snapshot it was set from, not the constructor
        key = prefix + "probe_density"
        if not self.probe_samples:  # files from before the probe have no (here unused) probe buffers
            for name in ("probe_density", "probe_step"):
                state_dict.setdefault(prefix + name, getattr(self, name))
        if key in state_dict:
            self.probe_density = torch.empty_like(state_dict[key], device=self.probe_density.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._set_probe_voxel()

    def inputs(self, x: torch.Tensor, w: torch.Tensor):
        """(MLP input [N, n_in], box-exit distance t_exit [N]) of points x and unit directions w [N, 3] in the
        head's dtype, from one Warp kernel (ops_visibility.head_inputs; twin: twins_visibility.head_inputs_torch)."""
        return head_inputs(self.grid, x, w, self.aabb, self.dir_freqs, self.pos_freqs, self.probe_samples,
                           self.probe_density, self.probe_step, self.probe_voxel)

    def forward(self, x: torch.Tensor, w: torch.Tensor):
        in_dtype = x.dtype
        dt = self.grid.dtype
        inputs, t_exit = self.inputs(x.to(dt), w.to(dt))
        h = self.mlp(inputs)
        vis = torch.sigmoid(h[:, 0])
        depth = t_exit * torch.sigmoid(h[:, 1])
        return vis.to(in_dtype), depth.to(in_dtype)


# ----------------------------------------------------------------------------------------- sampling

def sample_directions(n: int, device, generator: torch.Generator | None = None, dtype=torch.float32):
    """n unit vectors uniform on the sphere [n, 3]."""
    v = torch.randn(n, 3, device=device, generator=generator, dtype=dtype)
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-12)


def _safe_probs(p: torch.Tensor) -> torch.Tensor:
    """Non-negative finite float copy of p (NaN/inf -> 0): torch.multinomial on CUDA fails with a
    device-side assert (a dead context) on a NaN or negative entry, e.g. after a non-finite step."""
    return torch.nan_to_num(p.detach().float(), nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0.0)


def points_from_weights(positions: torch.Tensor, weights: torch.Tensor, n: int, jitter: float = 0.0,
                        generator: torch.Generator | None = None, return_index: bool = False):
    """n points drawn from packed camera-ray samples [S, 3] with probability ~ their weights [S]
    (no host sync), plus a Gaussian jitter of std `jitter`; with return_index also the drawn rows [n]."""
    probs = _safe_probs(weights) + 1e-12
    idx = torch.multinomial(probs, n, replacement=True, generator=generator)
    p = positions.detach()[idx]
    if jitter > 0:
        p = p + jitter * torch.randn(p.shape, device=p.device, generator=generator, dtype=p.dtype)
    return (p, idx) if return_index else p


def points_from_rays(rays_o: torch.Tensor, rays_d: torch.Tensor, depth: torch.Tensor, opacity: torch.Tensor,
                     n: int, jitter: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """n points near the surfaces seen by camera rays: the expected termination point o + d D / alpha of
    rays chosen with probability ~ alpha (their total weight), jittered along the ray by N(0, jitter)."""
    a = _safe_probs(opacity)
    idx = torch.multinomial(a + 1e-12, n, replacement=True, generator=generator)
    t = depth.detach()[idx] / a[idx].clamp(min=1e-6)
    if jitter > 0:
        t = t + jitter * torch.randn(t.shape, device=t.device, generator=generator, dtype=t.dtype)
    return rays_o.detach()[idx] + t[:, None] * rays_d.detach()[idx]


def points_in_occupied(occupancy: torch.Tensor, aabb: torch.Tensor, n: int,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """n points uniform in the occupied cells of a cell grid [Ox, Oy, Oz] over aabb (no host sync; an
    all-empty grid falls back to uniform in the box)."""
    q = occupancy.shape
    dev = occupancy.device
    probs = (occupancy.reshape(-1) != 0).float() + 1e-12
    cell = torch.multinomial(probs, n, replacement=True, generator=generator)
    u = torch.rand(n, 3, device=dev, generator=generator)
    # fractions of the box per axis, with python-number divisors (no host-to-device copy)
    frac = torch.stack([(cell // (q[1] * q[2]) + u[:, 0]) / q[0], ((cell // q[2]) % q[1] + u[:, 1]) / q[1],
                        (cell % q[2] + u[:, 2]) / q[2]], -1)
    lo, hi = aabb[0].to(dev).float(), aabb[1].to(dev).float()
    return lo + frac * (hi - lo)


# ----------------------------------------------------------------------------------------- distillation

@dataclass
class MarchGrid:
    """A stop-gradient snapshot of the field's density for the target march."""

    density: torch.Tensor           # [X, Y, Z] vertex grid over aabb
    occupancy: torch.Tensor         # [Ox, Oy, Oz] uint8 cells
    aabb: torch.Tensor              # [2, 3]
    step: float
    eps: float = 1e-4

    @staticmethod
    def from_field(field, resolution=None, occ_resolution: int | None = None, step: float | None = None,
                   eps: float = 1e-4, threshold: float = 1e-3, aabb: torch.Tensor | None = None) -> "MarchGrid":
        """Bake field.density over aabb (default the field's box; a head's probe needs the head's box,
        which a fitted field (field.fit_box) no longer shares)."""
        aabb = (field.aabb if aabb is None else aabb).detach().float().clone()  # not the field's own tensor
        dens = density_grid(field, resolution, aabb=aabb.to(field.aabb.device))
        if step is None:
            voxel = float(((aabb[1] - aabb[0]) / (torch.tensor(dens.shape, device=aabb.device) - 1)).min())
            step = 0.5 * voxel
        cells = occ_resolution or max(1, (dens.shape[0] - 1) // 2)
        return MarchGrid(dens, occupancy_from_density(dens, cells, step, threshold), aabb, step, eps)

    @staticmethod
    def from_density_fn(density_fn, aabb: torch.Tensor, resolution: int, step: float | None = None,
                        eps: float = 1e-4, threshold: float = 1e-3) -> "MarchGrid":
        """The same from any density function (analytic scenes)."""
        class _F:
            pass
        f = _F()
        f.aabb = aabb
        f.density = density_fn
        return MarchGrid.from_field(f, resolution, step=step, eps=eps, threshold=threshold)

    def state_dict(self) -> dict:
        return {"density": self.density, "occupancy": self.occupancy, "aabb": self.aabb, "step": float(self.step),
                "eps": float(self.eps)}

    @staticmethod
    def from_state(g: dict, device) -> "MarchGrid":
        return MarchGrid(g["density"].to(device), g["occupancy"].to(device), g["aabb"].to(device), float(g["step"]),
                         float(g["eps"]))

    def march(self, x: torch.Tensor, w: torch.Tensor, t_max: torch.Tensor | None = None,
              skip: bool = True, return_samples: bool = False):
        return visibility_march(self.density, self.aabb, x.float(), w.float(), self.step,
                                self.occupancy if skip else None, self.eps, t_max, return_samples)


def distill_targets(grid: MarchGrid, x: torch.Tensor, w: torch.Tensor):
    """Stop-gradient targets (V, D) [N] from marching the density grid."""
    with torch.no_grad():
        return grid.march(x.detach(), w.detach())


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


@torch.no_grad()
def evaluate_head(head: VisibilityHead, grid: MarchGrid, x: torch.Tensor, w: torch.Tensor,
                  chunk: int = 1 << 16) -> dict:
    """Mean |V - V_t|, median |D - D_t| (and in voxels of the grid) on held-out pairs."""
    dv, dd = [], []
    for s in range(0, x.shape[0], chunk):
        v_t, d_t = grid.march(x[s:s + chunk], w[s:s + chunk])
        v, d = head(x[s:s + chunk], w[s:s + chunk])
        dv.append((v - v_t).abs())
        dd.append((d - d_t).abs())
    dv, dd = torch.cat(dv), torch.cat(dd)
    voxel = float(((grid.aabb[1] - grid.aabb[0]) / (torch.tensor(grid.density.shape, device=dv.device) - 1)).max())
    return {"mean_abs_v": float(dv.mean()), "median_abs_d": float(dd.median()),
            "median_abs_d_voxels": float(dd.median()) / voxel, "voxel": voxel, "n": int(x.shape[0])}


# ----------------------------------------------------------------------------------------- from config / runs

def config_of_saved_head(vc, head_state: dict):
    """vc as a saved head state was built: probe_samples 0 when the state has no probe buffers (heads
    and checkpoints from before the near-field probe)."""
    if vc.probe_samples and "probe_step" not in head_state:
        import dataclasses

        return dataclasses.replace(vc, probe_samples=0)
    return vc


def head_from_config(vc, aabb: torch.Tensor) -> VisibilityHead:
    """A VisibilityHead from a VisibilityConfig ([visibility] section)."""
    return VisibilityHead(aabb, vc.resolution, vc.feat_dim, vc.hidden, vc.layers, vc.dir_freqs, vc.pos_freqs,
                          probe_samples=vc.probe_samples, probe_spacing=vc.probe_spacing)


SEED_OFFSET = 7919  # the head's seed is train.seed + this: its own stream, apart from the Trainer's


def seeded_head(vc, aabb: torch.Tensor, seed: int) -> VisibilityHead:
    """head_from_config initialised from `seed` on a forked CPU RNG (torch's global streams untouched),
    then moved to aabb's device."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        head = head_from_config(vc, aabb.detach().cpu())
    return head.to(aabb.device)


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


def save_head(head: VisibilityHead, vc, path, extra: dict | None = None) -> None:
    """RUN/visibility.pt: the head's state_dict, its config and metrics (loads with weights_only=True)."""
    import dataclasses
    import io

    from .files import atomic_write_bytes

    buf = io.BytesIO()
    torch.save({"format": "gridnerf-visibility", "version": 1,
                "head": {k: v.detach().cpu() for k, v in head.state_dict().items()},
                "config": dataclasses.asdict(vc), "extra": extra or {}}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_head(path, aabb: torch.Tensor, device="cpu") -> VisibilityHead:
    """The head saved by save_head at path (its own config decides the architecture); a missing or foreign
    file -> CheckpointError with a one-line message."""
    import warnings

    from .config import VisibilityConfig
    from .errors import CheckpointError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no visibility head (run `gridnerf distill RUN` or train with "
                              f"[visibility] enabled = true; or relight with --visibility march)") from None
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: not a readable visibility head ({type(e).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != "gridnerf-visibility" \
            or not isinstance(state.get("config"), dict) or not isinstance(state.get("head"), dict):
        raise CheckpointError(f"{path}: not a gridnerf visibility head")
    known = {k: v for k, v in state["config"].items() if k in VisibilityConfig.__dataclass_fields__}
    try:
        head = head_from_config(config_of_saved_head(VisibilityConfig(**known), state["head"]), aabb).to(device)
        head.load_state_dict(state["head"])
    except (RuntimeError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: visibility head does not match its stored config "
                              f"({' '.join(str(e).split())[:160]})") from None
    return head
