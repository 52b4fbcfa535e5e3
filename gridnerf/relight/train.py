"""Relightable training: density + albedo from images under known lights A, a visibility head distilled
from the learned density, and evaluation under held-out lights B (gridnerf/scenes/relightable.py).

Image model (gridnerf/relight/shading.py): a camera ray renders, with no background, into albedo A,
opacity alpha and depth; x = o + d depth / alpha; n = -grad sigma by central differences of the learned
density;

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
relit under each light with V from the head and from the march; PSNR / SSIM against the ground truth
(distill.py, evaluate.py: train_relightable runs it all).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from ..density_grid import vertex_points
from ..field import default_step
from ..occupancy import OccupancyGrid, SampleBudget
from ..rays import pixel_rays
from ..visibility import MarchGrid
from .carve import signed_distance_from_solid, visibility_hull
from .field import DensityRelightField, SdfRelightField, render_batch
from .shading import density_normals, direct_light
from .shadows import march_visibility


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
