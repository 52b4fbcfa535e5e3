"""Relightable training: density + albedo from images under known lights A, a visibility head distilled
from the learned density, and evaluation under held-out lights B (gridnerf/data/relightable.py).

Image model (gridnerf/relight.py): a camera ray renders, with no background, into albedo A, opacity alpha
and depth; x = o + d depth / alpha; n = -grad sigma by central differences of the learned density;

    C = A * (ambient + sum_l E_l max(0, n . l) V(x + bias n, l)) + (1 - alpha) * bg

Training (geometry = "sdf", the default), in two stages:

1. Hull: a VoxelField-based density with a per-light radiance branch (DensityRelightField) is trained
   as a plain NeRF on the lights-A images for `hull_steps`. Its images are right but its density is a
   fog: -grad sigma at the expected termination point is no normal (measured median error > 60 deg).
2. Carve + refine: every grid vertex that some training camera sees through the hull density
   (transmittance > hull_threshold) is free space, the rest solid; the signed distance of that solid
   (scipy's exact EDT, once, on the host) initialises an SdfRelightField, sigma = sigmoid(-s/beta)/beta
   with beta annealed, trained with the shaded loss (the image model above, n differentiable in the
   grid, V from a stop-gradient MarchGrid of the current density refreshed every `shadow_every` steps),
   the radiance loss and an eikonal term. Matter is solid, so the normals are the surface's.

geometry = "density" trains DensityRelightField alone with both losses throughout (the baseline).
Each step draws the same number of rays from the images of every light A, so the batch splits into
per-light groups of static size, and a step reads no device value on the host, except on the steps
that rebuild the shadow MarchGrid (every `shadow_every`: MarchGrid.from_field reads the box) and at the
carve (once).

After training, a VisibilityHead is distilled from a final MarchGrid (ShadingDistiller: points at the
shading origins x + bias n of the training rays, directions in the hemisphere of n) and the scene is
relit under each light with V from the head and from the march; PSNR / SSIM against the ground truth.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch
from torch import nn

from . import ops
from .rays import camera_rays, pixel_rays, project, unit_directions
from .field import VoxelField, default_step, grid_tv
from .types import as_resolution
from .metrics import psnr, ssim
from .occupancy import OccupancyGrid, SampleBudget
from .ops import composite
from .density_grid import vertex_points
from .render import packed_samples
from .relight import (Surface, camera_surface, density_normals, direct_light, head_visibility, march_visibility,
                      shade)
from .visibility import (Distiller, MarchGrid, VisibilityHead, evaluate_head, points_from_weights, points_in_occupied,
                         sample_directions)


@dataclass
class RelightTrainConfig:
    geometry: str = "sdf"            # "sdf" (hull stage, then SdfRelightField) | "density" (baseline)
    steps: int = 3200                # field steps in all (the hull stage included)
    hull_steps: int = 300            # sdf: steps of the density (NeRF) stage before the carve
    max_seconds: float = 0.0         # 0 = no wall-clock limit on the field's training
    batch_rays: int = 1536           # rays per step, split evenly over the lights A
    resolution: int = 48             # field grids (per axis)
    feat_dim: int = 16
    hidden: int = 64
    geo_feat_dim: int = 15           # density model
    density_shift: float = -4.0      # density model
    lr_grid: float = 0.2             # latent grids
    lr_mlp: float = 2e-3
    lr_sdf: float = 0.002            # sdf grid (world units per step, Adam)
    lr_decay: float = 0.1            # final lr as a fraction of the stage's initial one (the hull: constant)
    hull_threshold: float = 0.5      # a vertex is free if some camera sees it with transmittance above this
    hull_resolution: int = 0         # density grid marched for the hull (0 = the field's resolution)
    hull_blur: float = 1.0           # Gaussian blur (voxels) of the carved signed distance
    sdf_resolution: int = 32         # sdf grids at the carve (0 = resolution) ...
    sdf_upsample_step: int = 1400    # ... grown to `resolution` at this step (0 = never)
    beta_init: float = 0.04          # sdf: sigmoid width of the surface at the carve ...
    beta_final: float = 0.02         # ... annealed geometrically to this over beta_steps
    beta_steps: int = 300
    eikonal_weight: float = 0.1
    smooth_weight: float = 0.0       # sdf curvature penalty (voxel * Laplacian)^2
    tv_weight: float = 0.0           # total variation of the latent grid
    tv_voxels: int = 1 << 14         # random vertices per step for the eikonal / TV terms
    step_divisions: int = 128        # training march step = sqrt(3) * box / step_divisions
    eval_step_divisions: int = 256
    occupancy: bool = True           # skip empty space while training (OccupancyGrid)
    occ_resolution: int = 48
    occ_update_every: int = 16
    occ_warmup: int = 64
    max_samples: int = 1 << 18
    normal_h: float = 0.5            # finite-difference step of the normals, in voxels (1 voxel reads the
    #                                  saturated sigmoid of a sharp sdf density: ~3-6 degrees off on a sphere)
    bias: float | None = None        # shadow-ray offset along n (None: the scene's)
    shadow_every: int = 20           # refresh the stop-gradient MarchGrid every this many steps
    shadow_resolution: int = 64      # its density vertex grid (0 = the model's grid resolution)
    radiance_weight: float = 1.0     # weight of the auxiliary per-light radiance loss (0 = off)
    normal_grad: bool = True         # the shaded loss reaches the geometry through the normals
    shade_density_grad: bool = True  # ... and through A and alpha
    shade_start: int = 0             # density geometry: the shaded loss joins at this step
    head_resolution: int = 32
    head_feat_dim: int = 8
    head_hidden: int = 64
    distill_steps: int = 800
    distill_batch: int = 4096
    distill_uniform: float = 0.25    # share of distillation points uniform in occupied cells
    seed: int = 0
    log_every: int = 0               # 0 = silent


class DensityRelightField(nn.Module):
    """A VoxelField with sh_degree 0 (density + albedo) and an auxiliary radiance branch: one
    view-independent colour per training light, decoded from the same geometry features.

    The radiance branch is plain NeRF supervision (TensoIR's joint radiance field). Measured on the
    tabletop scene this geometry renders well (radiance PSNR > 30 dB) but stays a low-density fog whose
    gradient at the expected termination point is no surface normal (median error > 60 degrees): kept
    as the baseline model (`geometry = "density"`).
    query(x, d) -> (sigma [N], albedo [N, 3]); query_all(x) -> sigma, albedo, radiance [N, L, 3].
    """

    def __init__(self, aabb: torch.Tensor, n_lights: int, resolution=64, feat_dim: int = 16, hidden: int = 64,
                 geo_feat_dim: int = 15, density_shift: float = -4.0):
        super().__init__()
        self.field = VoxelField(aabb, resolution, feat_dim, hidden, geo_feat_dim, sh_degree=0,
                                density_shift=density_shift)
        self.n_lights = n_lights
        self.radiance_net = nn.Sequential(nn.Linear(geo_feat_dim, hidden), nn.ReLU(inplace=True),
                                          nn.Linear(hidden, 3 * n_lights))

    @property
    def aabb(self) -> torch.Tensor:
        return self.field.aabb

    @property
    def resolution(self):
        return self.field.resolution

    def voxel_size(self) -> torch.Tensor:
        return self.field.voxel_size()

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self.field.density(x)

    def query(self, x: torch.Tensor, d: torch.Tensor):
        return self.field.query(x, d)

    def query_all(self, x: torch.Tensor):
        f = self.field
        sigma, geo = f._decode_density(f.features(x), x)
        sh0 = geo.new_full((geo.shape[0], 1), 0.28209479177387814)  # sh_encode(d, 0): a constant
        albedo = torch.sigmoid(f.color_net(torch.cat([geo, sh0], -1)))
        radiance = torch.sigmoid(self.radiance_net(geo)).reshape(-1, self.n_lights, 3)
        return sigma, albedo, radiance

    def param_groups(self, cfg) -> list[dict]:
        rest = [p for name, p in self.named_parameters() if name != "field.grid"]
        return [{"params": [self.field.grid], "lr": cfg.lr_grid}, {"params": rest, "lr": cfg.lr_mlp}]

    def regularizer(self, cfg, generator) -> torch.Tensor | None:
        return cfg.tv_weight * grid_tv(self.field.grid, cfg.tv_voxels, generator) if cfg.tv_weight > 0 else None


def _init_sdf(pts: torch.Tensor, shape: str, size: float) -> torch.Tensor:
    """Signed distance [...] at points [..., 3] to a centred sphere of radius `size` or cube of half side `size`."""
    if shape == "sphere":
        return torch.linalg.norm(pts, dim=-1) - size
    if shape == "box":
        q = pts.abs() - size
        return torch.linalg.norm(q.clamp(min=0.0), dim=-1) + q.amax(-1).clamp(max=0.0)
    raise ValueError(f"init_shape must be 'box' or 'sphere', not {shape!r}")


class SdfRelightField(nn.Module):
    """Geometry as a signed distance s on a vertex grid [X, Y, Z, 1] (trilinear), density
    sigma = sigmoid(-s / beta) / beta (VolSDF / NeuS style; beta a buffer the trainer anneals), albedo and the
    auxiliary per-light radiance decoded by small MLPs from a latent grid [X, Y, Z, F].

    Why: the image model takes n = -grad sigma at the expected termination point, and a free density
    learnt from a few hundred steps is a fog there (see DensityRelightField). Here sigma is a monotone
    function of s, so -grad sigma is parallel to grad s, which the eikonal term keeps a distance
    gradient: matter is solid and the normal is the surface's. s starts as the distance to a centred box
    or sphere of size init_size; RelightTrainer.carve() overwrites it with the carved hull's.
    query(x, d) -> (sigma [N], albedo [N, 3]); query_all(x) -> sigma, albedo, radiance [N, L, 3].
    """

    def __init__(self, aabb: torch.Tensor, n_lights: int, resolution=48, feat_dim: int = 16, hidden: int = 64,
                 init_shape: str = "box", init_size: float = 0.9, beta: float = 0.1, init_scale: float = 0.1):
        super().__init__()
        self.register_buffer("aabb", aabb.detach().clone().float())
        res = as_resolution(resolution)
        self.sdf = nn.Parameter(_init_sdf(vertex_points(self.aabb, res), init_shape, init_size)[..., None])
        self.grid = nn.Parameter(torch.empty(*res, feat_dim, device=self.aabb.device).uniform_(-init_scale, init_scale))
        self._set_res()
        self.register_buffer("beta", torch.tensor(float(beta), device=self.aabb.device))
        self.n_lights = n_lights
        self.color_net = nn.Sequential(nn.Linear(feat_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 3))
        self.radiance_net = nn.Sequential(nn.Linear(feat_dim, hidden), nn.ReLU(inplace=True),
                                          nn.Linear(hidden, 3 * n_lights))

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(self.sdf.shape[:3])

    def _set_res(self) -> None:
        # the grid shape as a device buffer (as VoxelField._voxel_scale): torch.tensor(shape, device=cuda)
        # per query is a pageable host-to-device copy, which waits for the stream in every training step
        self.register_buffer("_res", torch.tensor(self.resolution, device=self.sdf.device), persistent=False)

    def voxel_size(self) -> torch.Tensor:
        return (self.aabb[1] - self.aabb[0]) / (self._res - 1)

    def _voxel(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.aabb[0], self.aabb[1]
        scale = (self._res - 1).to(x.dtype)
        return ((x - lo) / (hi - lo) * scale).contiguous()

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return ops.trilinear(self.sdf, self._voxel(x.float()))[:, 0]

    def _sigma(self, s: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(-s / self.beta) / self.beta

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self._sigma(self.signed_distance(x)).to(x.dtype)

    def query_all(self, x: torch.Tensor):
        in_dtype = x.dtype
        x = x.float()
        v = self._voxel(x)
        sigma = self._sigma(ops.trilinear(self.sdf, v)[:, 0])
        feats = ops.trilinear(self.grid, v)
        albedo = torch.sigmoid(self.color_net(feats))
        radiance = torch.sigmoid(self.radiance_net(feats)).reshape(-1, self.n_lights, 3)
        return sigma.to(in_dtype), albedo.to(in_dtype), radiance.to(in_dtype)

    def query(self, x: torch.Tensor, d: torch.Tensor):
        sigma, albedo, _ = self.query_all(x)
        return sigma, albedo

    def param_groups(self, cfg) -> list[dict]:
        rest = [p for name, p in self.named_parameters() if name not in ("sdf", "grid")]
        return [{"params": [self.grid], "lr": cfg.lr_grid}, {"params": rest, "lr": cfg.lr_mlp},
                {"params": [self.sdf], "lr": cfg.lr_sdf}]

    @torch.no_grad()
    def upsample(self, resolution) -> None:
        """Resample both grids (vertex aligned, trilinear); they become new Parameters."""
        res = as_resolution(resolution)
        for name in ("sdf", "grid"):
            g = getattr(self, name)
            new = torch.nn.functional.interpolate(g.permute(3, 0, 1, 2)[None], size=res, mode="trilinear",
                                                  align_corners=True)[0].permute(1, 2, 3, 0)
            setattr(self, name, nn.Parameter(new.contiguous()))
        self._set_res()

    def eikonal(self, n: int, generator) -> torch.Tensor:
        """Mean (|grad s| - 1)^2 by forward differences at n random vertices (sync-free)."""
        s = self.sdf[..., 0]
        res = self._res
        i, j, k = (torch.rand(n, 3, device=s.device, generator=generator) * (res - 1)).long().unbind(-1)
        c = s[i, j, k]
        vox = self.voxel_size()
        g = torch.stack([(s[i + 1, j, k] - c) / vox[0], (s[i, j + 1, k] - c) / vox[1],
                         (s[i, j, k + 1] - c) / vox[2]], -1)
        return ((torch.linalg.norm(g, dim=-1) - 1.0) ** 2).mean()

    def laplacian(self, n: int, generator) -> torch.Tensor:
        """Mean (voxel * Laplacian s)^2 at n random interior vertices: a curvature penalty that keeps the
        normals of a noisy carve smooth (sync-free)."""
        s = self.sdf[..., 0]
        res = self._res
        i, j, k = (1 + torch.rand(n, 3, device=s.device, generator=generator) * (res - 2)).long().clamp(
            max=res - 2).unbind(-1)
        c = s[i, j, k]
        lap = (s[i + 1, j, k] + s[i - 1, j, k] + s[i, j + 1, k] + s[i, j - 1, k] + s[i, j, k + 1] + s[i, j, k - 1]
               - 6.0 * c) / self.voxel_size().min()
        return (lap ** 2).mean()

    def regularizer(self, cfg, generator) -> torch.Tensor | None:
        loss = cfg.eikonal_weight * self.eikonal(cfg.tv_voxels, generator)
        if cfg.smooth_weight > 0:
            loss = loss + cfg.smooth_weight * self.laplacian(cfg.tv_voxels, generator)
        if cfg.tv_weight > 0:
            loss = loss + cfg.tv_weight * grid_tv(self.grid, cfg.tv_voxels, generator)
        return loss


def render_batch(model, rays_o, rays_d, light_index, aabb, step: float, estimator=None,
                 albedo_density_grad: bool = True):
    """Training render of camera rays [R, 3] whose pixels were lit by light `light_index` [R] (long):
    -> albedo A [R, 3] and its opacity [R] and depth [R]; radiance of the ray's light [R, 3] and its
    opacity [R] (no background). One field query serves both composites; no host sync (see render_rays).
    albedo_density_grad=False composites A (its opacity, depth) with a stop-gradient density, so what is
    computed from them trains the albedo only; the radiance and its opacity keep the density's gradient."""
    rays_d = unit_directions(rays_d)
    n = rays_o.shape[0]
    rays_o, rays_d, idx, t0, t1 = packed_samples(model, rays_o, rays_d, aabb, step, estimator)
    if rays_o.shape[0] > n:  # the padding's dummy ray (see packed_samples)
        light_index = torch.cat([light_index, light_index.new_zeros(1)])
    mid = 0.5 * (t0 + t1)
    sigma, albedo, radiance = model.query_all(rays_o[idx] + mid[:, None] * rays_d[idx])
    rad = radiance[torch.arange(idx.shape[0], device=idx.device), light_index[idx]]
    a, opacity, depth = composite(sigma if albedo_density_grad else sigma.detach(), albedo, t0, t1, idx, n, None)
    r, r_opacity, _ = composite(sigma, rad, t0, t1, idx, n, None)
    return a, opacity, depth, r, r_opacity


# ----------------------------------------------------------------------------------------- the carve

def _in_view(pts: torch.Tensor, c2w: torch.Tensor, intrinsics: torch.Tensor, width: int, height: int):
    """[N] bool: points [N, 3] in front of an OpenGL camera c2w [4, 4] and inside its image."""
    depth, u, v, _ = project(pts, c2w, intrinsics)
    return (depth > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


@torch.no_grad()
def visibility_hull(grid: MarchGrid, vertices: torch.Tensor, c2w: torch.Tensor, intrinsics: torch.Tensor,
                    width: int, height: int, threshold: float = 0.5, chunk: int = 1 << 17) -> torch.Tensor:
    """Solid mask [N] of points [N, 3]: no camera (c2w [C, 4, 4], intrinsics [C, 4]) that has the point
    in its image sees it through `grid` with transmittance above threshold (marched from the point to
    the camera centre). Points no camera sees count as solid."""
    free = torch.zeros(vertices.shape[0], dtype=torch.bool, device=vertices.device)
    for c in range(c2w.shape[0]):
        for s in range(0, vertices.shape[0], chunk):
            x = vertices[s:s + chunk]
            seen = _in_view(x, c2w[c], intrinsics[c], width, height)
            to_cam = c2w[c, :3, 3] - x
            dist = torch.linalg.norm(to_cam, dim=-1)
            v, _ = grid.march(x, to_cam / dist.clamp(min=1e-9)[:, None], dist)
            free[s:s + chunk] |= seen & (v > threshold)
    return ~free


def signed_distance_from_solid(solid: torch.Tensor, voxel: torch.Tensor, blur: float = 1.0) -> torch.Tensor:
    """Signed distance [X, Y, Z] (negative inside) of a solid vertex mask [X, Y, Z] with vertex spacing
    voxel [3]: exact Euclidean distance transforms (scipy, on the host: a one-off), the surface half way
    between solid and free vertices, then a Gaussian blur of `blur` vertices against the staircase."""
    import numpy as np
    from scipy import ndimage

    m = solid.detach().cpu().numpy().astype(bool)
    spacing = voxel.detach().cpu().double().numpy()
    if m.all() or not m.any():
        raise ValueError("the carved hull is all solid or all free: no surface to start from")
    outside = ndimage.distance_transform_edt(~m, sampling=spacing)
    inside = ndimage.distance_transform_edt(m, sampling=spacing)
    half = 0.5 * float(spacing.min())
    sdf = np.where(m, -(inside - half), outside - half)
    if blur > 0:
        sdf = ndimage.gaussian_filter(sdf, blur, mode="nearest")
    return torch.from_numpy(sdf.astype(np.float32)).to(solid.device)


class RelightTrainer:
    """Trains the relightable model on a RelightableScene's lights-A images (see the module docstring);
    `step()` runs one step and returns the loss (device tensor)."""

    def __init__(self, scene, cfg: RelightTrainConfig, device="cpu"):
        if cfg.geometry not in ("sdf", "density"):
            raise ValueError(f"geometry must be 'sdf' or 'density', not {cfg.geometry!r}")
        self.scene = scene
        self.cfg = cfg
        self.device = torch.device(device)
        torch.manual_seed(cfg.seed)
        dev = self.device
        self.aabb = scene.aabb.to(dev).float()
        self.background = scene.background.to(dev).float()
        self.images = scene.images["train_a"].to(dev).float()  # [L, N, H, W, 3]
        self.c2w = scene.train.c2w.to(dev).float()
        self.intrinsics = scene.train.intrinsics.to(dev).float()
        self.lights = [light.to(dev) for light in scene.lights_a]
        self.ambient = float(scene.ambient)
        self.bias = float(scene.bias if cfg.bias is None else cfg.bias)
        self.model = DensityRelightField(self.aabb, len(self.lights), cfg.resolution, cfg.feat_dim, cfg.hidden,
                                         cfg.geo_feat_dim, cfg.density_shift).to(dev)
        self.stage = "hull" if cfg.geometry == "sdf" else "density"
        self.train_step = default_step(self.aabb, cfg.step_divisions)
        self.eval_step = default_step(self.aabb, cfg.eval_step_divisions)
        self.normal_h = cfg.normal_h * float(self.model.voxel_size().min())
        self.estimator = self.budget = None
        self._make_estimator(cfg.occ_warmup)
        self.global_step = 0
        self.stage_start = 0
        self.train_seconds = 0.0
        self.hull_seconds = 0.0
        self.optimizer = None
        self._build_optimizer()
        self.generator = torch.Generator(device=dev).manual_seed(cfg.seed)
        self.grid: MarchGrid | None = None
        self.last_mse = torch.zeros(2, device=dev)

    def _make_estimator(self, warmup_until: int):
        """A fresh occupancy grid (all cells evaluated and kept until step warmup_until) and sample budget."""
        cfg = self.cfg
        if not cfg.occupancy:
            return
        cams = self.scene.train
        self.estimator = OccupancyGrid(self.aabb, cfg.occ_resolution, 4, self.train_step, cfg.occ_update_every,
                                       warmup_until, max_samples=cfg.max_samples, seed=cfg.seed).to(self.device)
        self.estimator.mark_invisible(self.c2w, self.intrinsics, cams.width, cams.height)
        self.budget = SampleBudget(cfg.max_samples, cfg.batch_rays)

    def _build_optimizer(self, keep: bool = False):
        """Adam over the model's parameter groups (a fresh one per stage; keep=True carries over the
        moments of parameters that survived, e.g. the MLPs across an upsampling)."""
        old = self.optimizer.state if keep and self.optimizer is not None else {}
        groups = self.model.param_groups(self.cfg)
        self.base_lr = [g["lr"] for g in groups]
        self.optimizer = torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15)
        for g in groups:
            for p in g["params"]:
                if p in old:
                    self.optimizer.state[p] = old[p]
        self._apply_lr()

    def _maybe_upsample(self):
        cfg = self.cfg
        if (self.stage == "sdf" and cfg.sdf_upsample_step and self.global_step == cfg.sdf_upsample_step
                and tuple(self.model.resolution) != (cfg.resolution,) * 3):
            self.model.upsample(cfg.resolution)
            self.normal_h = cfg.normal_h * float(self.model.voxel_size().min())
            self._build_optimizer(keep=True)

    def _apply_lr(self):
        """Constant in the hull stage; otherwise exponential decay from the stage's start to cfg.steps."""
        cfg = self.cfg
        frac = 0.0 if self.stage == "hull" else \
            min(1.0, (self.global_step - self.stage_start) / max(1, cfg.steps - self.stage_start))
        for group, base in zip(self.optimizer.param_groups, self.base_lr):
            group["lr"] = base * cfg.lr_decay ** frac

    # -- stages --------------------------------------------------------------------------------------------

    @torch.no_grad()
    def carve(self) -> None:
        """End the hull stage: the visibility hull of the density model becomes the SDF model's start."""
        t0 = time.perf_counter()
        cfg = self.cfg
        dens = MarchGrid.from_field(self.model, cfg.hull_resolution or None)
        sdf_model = SdfRelightField(self.aabb, len(self.lights), cfg.sdf_resolution or cfg.resolution, cfg.feat_dim,
                                    cfg.hidden, beta=cfg.beta_init).to(self.device)
        res = sdf_model.resolution
        verts = vertex_points(self.aabb, res).reshape(-1, 3)
        cams = self.scene.train
        solid = visibility_hull(dens, verts, self.c2w, self.intrinsics, cams.width, cams.height,
                                cfg.hull_threshold).reshape(res)
        sdf_model.sdf.copy_(signed_distance_from_solid(solid, sdf_model.voxel_size(), cfg.hull_blur)[..., None])
        self.model = sdf_model
        self.stage = "sdf"
        self.stage_start = self.global_step
        # The hull's occupancy says where the fog was, not where the solid is: start the grid over.
        self._make_estimator(self.global_step + cfg.occ_warmup)
        self.normal_h = cfg.normal_h * float(self.model.voxel_size().min())
        self._build_optimizer()
        self.grid = None
        self.hull_seconds = time.perf_counter() - t0

    def shading(self) -> bool:
        """Whether the shaded loss (and its shadow march) is on at this step: never in the hull stage."""
        return self.stage == "sdf" or (self.stage == "density" and self.global_step >= self.cfg.shade_start)

    # -- pieces shared with evaluation ---------------------------------------------------------------------

    def march_grid(self) -> MarchGrid:
        """A stop-gradient density snapshot of the current model (vertex grid of shadow_resolution), for
        shadow rays."""
        return MarchGrid.from_field(self.model, self.cfg.shadow_resolution or None)

    def sample_batch(self, n_per_light: int):
        """n_per_light random pixels of the training views under each light A: origins, dirs [L*n, 3],
        targets [L*n, 3] and light indices [L*n] (long), grouped by light in the order of `self.lights`."""
        n_light, n_img, h, w = self.images.shape[:4]
        flat = torch.randint(0, n_img * h * w, (n_light, n_per_light), device=self.device, generator=self.generator)
        img, pix = flat // (h * w), flat % (h * w)
        row, col = pix // w, pix % w
        light = torch.arange(n_light, device=self.device)[:, None].expand_as(flat)
        target = self.images[light, img, row, col].reshape(-1, 3)
        img, row, col = img.reshape(-1), row.reshape(-1), col.reshape(-1)
        o, d = pixel_rays(self.c2w[img], self.intrinsics[img], col.float() + 0.5, row.float() + 0.5)
        return o, d, target, light.reshape(-1)

    def shade_groups(self, albedo, opacity, x, normal, n_per_light: int, visibility):
        """Image model for a batch grouped by light (n_per_light rays each) -> rgb [L*n, 3]."""
        e = [direct_light(light, x[k * n_per_light:(k + 1) * n_per_light],
                          normal[k * n_per_light:(k + 1) * n_per_light], visibility, self.bias)
             for k, light in enumerate(self.lights)]
        return albedo * (self.ambient + torch.cat(e)) + (1.0 - opacity)[:, None] * self.background

    # -- the loop ------------------------------------------------------------------------------------------

    def step(self) -> torch.Tensor:
        cfg = self.cfg
        if self.stage == "hull" and self.global_step >= cfg.hull_steps:
            self.carve()
        self._maybe_upsample()
        if self.stage == "sdf":
            frac = min(1.0, (self.global_step - self.stage_start) / max(1, cfg.beta_steps))
            self.model.beta.fill_(cfg.beta_init * (cfg.beta_final / cfg.beta_init) ** frac)
        self.model.train()
        n_rays = cfg.batch_rays
        if self.estimator is not None:
            self.estimator.update(self.global_step, self.model.density)
            n_rays, self.estimator.capacity = self.budget.plan()  # from an earlier step's demand: no sync
        shading = self.shading()
        if shading and (self.grid is None or self.global_step % cfg.shadow_every == 0):
            self.grid = self.march_grid()
        n_per = max(1, n_rays // len(self.lights))
        o, d, target, light_index = self.sample_batch(n_per)
        albedo, alpha, depth, radiance, r_alpha = render_batch(self.model, o, d, light_index, self.aabb,
                                                               self.train_step, self.estimator, cfg.shade_density_grad)
        if self.budget is not None:
            self.budget.record(self.estimator.demand, o.shape[0])
        rad = torch.mean((radiance + (1.0 - r_alpha)[:, None] * self.background - target) ** 2)
        loss = cfg.radiance_weight * rad if self.stage != "hull" else rad
        shaded = torch.zeros((), device=self.device)
        if shading:
            x = (o + (depth / alpha.clamp(min=1e-6))[:, None] * d).detach()
            normal = density_normals(self.model.density, x, self.normal_h, fallback=-d)
            if not cfg.normal_grad:
                normal = normal.detach()
            rgb = self.shade_groups(albedo, alpha, x, normal, n_per, march_visibility(self.grid))
            shaded = torch.mean((rgb - target) ** 2)
            loss = loss + shaded
        self.last_mse = torch.stack([shaded.detach(), rad.detach()])  # [shaded, radiance] (device)
        reg = self.model.regularizer(cfg, self.generator)
        if reg is not None:
            loss = loss + reg
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.global_step += 1
        self._apply_lr()
        return loss.detach()

    def train(self) -> list[tuple]:
        """Run to cfg.steps (or max_seconds); returns the logged (step, loss, shaded MSE, radiance MSE) rows."""
        cfg = self.cfg
        log = []
        t0 = time.perf_counter()
        while self.global_step < cfg.steps:
            loss = self.step()
            if cfg.log_every and self.global_step % cfg.log_every == 0:
                mse = self.last_mse.tolist()  # a host sync, at log intervals only
                log.append((self.global_step, float(loss), *mse))
                db = lambda m: -10 * math.log10(max(m, 1e-12)) if m > 0 else float("nan")  # noqa: E731
                print(f"step {self.global_step:5d} [{self.stage}]  loss {log[-1][1]:.5f}  shaded psnr "
                      f"{db(mse[0]):.2f}  radiance psnr {db(mse[1]):.2f}  {time.perf_counter() - t0:.1f}s", flush=True)
            if cfg.max_seconds and time.perf_counter() - t0 > cfg.max_seconds:
                break
        if self.stage == "hull":  # a run stopped early still ends with the relightable model
            self.carve()
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.train_seconds += time.perf_counter() - t0
        return log


# ----------------------------------------------------------------------------------------- distillation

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


@torch.no_grad()
def view_surfaces(trainer: RelightTrainer, cameras) -> list[Surface]:
    """The learned expected surface (A, alpha, x, n) of every view of a Cameras set (eval step)."""
    out = []
    for k in range(len(cameras)):
        o, d = camera_rays(cameras.c2w[k].to(trainer.device).float(), cameras.intrinsics[k].to(trainer.device).float(),
                           cameras.width, cameras.height)
        out.append(camera_surface(trainer.model, o, d, trainer.aabb, trainer.eval_step, trainer.normal_h,
                                  trainer.estimator))
    return out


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


# ----------------------------------------------------------------------------------------- evaluation

def _no_shadow(x, w, t_max=None):
    return torch.ones(x.shape[0], device=x.device, dtype=x.dtype), torch.zeros(x.shape[0], device=x.device,
                                                                               dtype=x.dtype)


@torch.no_grad()
def evaluate_relit(trainer: RelightTrainer, visibilities: dict, surfaces: dict | None = None,
                   groups=None, keep_images: bool = False) -> dict:
    """Relight the learned scene and compare with the ground truth.

    visibilities: {name: (x, w, t_max) -> (V, D)} (e.g. head, march, none); surfaces: {split: [Surface]}
    (computed here when missing); groups: (split, "a" | "b") pairs, default all the scene has.
    Returns {f"{split}_{group}": {name: {"psnr", "ssim", "per_light"}}}:
    means over every (view, light) pair, per_light the PSNR mean of each light; with keep_images also
    "images" {key: {name: [L, N, H, W, 3]}}.
    """
    scene = trainer.scene
    if groups is None:  # every ground-truth group the scene has
        groups = [tuple(k.split("_")) for k in ("train_a", "train_b", "test_a", "test_b") if k in scene.images]
    surfaces = dict(surfaces or {})
    res, images = {}, {}
    for split, group in groups:
        cams = scene.cameras(split)
        if split not in surfaces:
            surfaces[split] = view_surfaces(trainer, cams)
        gt = scene.images[f"{split}_{group}"].to(trainer.device).float()
        key = f"{split}_{group}"
        res[key], images[key] = {}, {}
        for name, vis in visibilities.items():
            p_all, s_all, per_light, imgs = [], [], [], []
            for li, light in enumerate(scene.lights(group)):
                light = light.to(trainer.device)
                ps, row = [], []
                for k, surf in enumerate(surfaces[split]):
                    rgb = shade(surf, light, vis, trainer.bias, trainer.ambient, trainer.background)
                    img = rgb.reshape(cams.height, cams.width, 3).clamp(0.0, 1.0)
                    ps.append(float(psnr(img, gt[li, k])))
                    s_all.append(float(ssim(img, gt[li, k])))
                    if keep_images:
                        row.append(img.cpu())
                p_all += ps
                per_light.append(sum(ps) / len(ps))
                if keep_images:
                    imgs.append(torch.stack(row))
            res[key][name] = {"psnr": sum(p_all) / len(p_all), "ssim": sum(s_all) / len(s_all),
                              "per_light": per_light}
            if keep_images:
                images[key][name] = torch.stack(imgs)
    if keep_images:
        res["images"] = images
    return res


@torch.no_grad()
def albedo_psnr(trainer: RelightTrainer, surfaces: list[Surface], split: str) -> float:
    """PSNR of the learned albedo over white (A + 1 - alpha) against the ground truth's, mean over views."""
    scene = trainer.scene
    cams = scene.cameras(split)
    gt_a = scene.albedo[split].to(trainer.device).float()
    gt_o = scene.opacity[split].to(trainer.device).float()
    out = []
    for k, s in enumerate(surfaces):
        pred = (s.albedo + (1.0 - s.opacity)[:, None]).reshape(cams.height, cams.width, 3)
        out.append(float(psnr(pred, gt_a[k] + (1.0 - gt_o[k])[..., None])))
    return sum(out) / len(out)


def train_relightable(scene, cfg: RelightTrainConfig | None = None, device="cpu", keep_images: bool = False,
                      baselines: bool = True) -> dict:
    """Train density + albedo on lights A, distill the visibility head, evaluate under lights A (train and
    test views) and B (test views) with V from the head and from the march (plus V = 1 when `baselines`).

    Returns a dict: metrics per (split, lights) and visibility (see evaluate_relit), albedo PSNR, head
    accuracy, train / distill / eval seconds, steps, device, config; "trainer" and "head" hold the models.
    """
    cfg = cfg or RelightTrainConfig()
    trainer = RelightTrainer(scene, cfg, device)
    log = trainer.train()
    t0 = time.perf_counter()
    trainer.model.eval()
    grid = trainer.march_grid()
    surfaces = {"train": view_surfaces(trainer, scene.train), "test": view_surfaces(trainer, scene.test)}
    head, distill_seconds = distill_head(trainer, grid, surfaces["train"])
    vis = {"head": head_visibility(head), "march": march_visibility(grid)}
    if baselines:
        vis["none"] = _no_shadow
    metrics = evaluate_relit(trainer, vis, surfaces, keep_images=keep_images)
    # Head accuracy at the test views' shading origins, directions in the hemisphere of n.
    s = surfaces["test"]
    x = torch.cat([v.point + trainer.bias * v.normal for v in s])
    n = torch.cat([v.normal for v in s])
    keep = torch.cat([v.opacity for v in s]) > 0.5
    x, n = x[keep], n[keep]
    w = sample_directions(x.shape[0], x.device, torch.Generator(device=x.device).manual_seed(cfg.seed + 2))
    head_stats = evaluate_head(head, grid, x, into_hemisphere(w, n))
    result = {
        "metrics": {k: v for k, v in metrics.items() if k != "images"},
        "albedo_psnr": {"train": albedo_psnr(trainer, surfaces["train"], "train"),
                        "test": albedo_psnr(trainer, surfaces["test"], "test")},
        "head_mean_abs_v": head_stats["mean_abs_v"],
        "train_seconds": trainer.train_seconds,
        "hull_seconds": trainer.hull_seconds,
        "distill_seconds": distill_seconds,
        "eval_seconds": time.perf_counter() - t0 - distill_seconds,
        "steps": trainer.global_step,
        "device": str(trainer.device),
        "config": asdict(cfg),
        "log": log,
        "trainer": trainer,
        "head": head,
        "grid": grid,
    }
    if keep_images:
        result["images"] = metrics["images"]
    return result
