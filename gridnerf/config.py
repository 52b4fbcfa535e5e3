"""Typed configuration: one dataclass a section. TOML presets in configs/ fill these."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

MLP_DTYPE_NAMES = ("float32", "float16", "bfloat16")  # render.mlp_dtype values (gridnerf.render.MLP_DTYPES)


@dataclass
class SceneConfig:
    source: str = "spheres"          # a built-in scene name or a dataset folder
    background: str = "white"        # white | black
    downscale: int = 1               # integer area-filter factor for photographs
    resolution: int = 64             # image size of built-in scenes
    n_train: int = 48                # views of built-in scenes
    n_test: int = 8
    max_images: int = 0              # 0 = all; otherwise evenly spaced per split (quick runs)


@dataclass
class FieldConfig:
    resolution: int = 128            # final grid resolution (per axis)
    initial_resolution: int = 0      # 0 = start at `resolution`; else coarse-to-fine from here
    upsample_steps: list[int] = dataclasses.field(default_factory=list)  # steps at which the grid grows
    feat_dim: int = 16
    hidden: int = 64
    geo_feat_dim: int = 15
    sh_degree: int = 3
    density_shift: float = -4.0
    init_scale: float = 0.1
    fit_box: bool = False            # move the grid onto the occupancy grid's tightened box (occupancy.tighten_box)


@dataclass
class RenderConfig:
    step_divisions: int = 1024       # marching step = sqrt(3) * box / step_divisions
    train_step_divisions: int = 0    # 0 = same as step_divisions; coarser steps train faster
    train_jitter: bool = False       # training rays start a random fraction of a step back (stratified samples)
    early_stop_eps: float = 1e-4     # stop a ray once transmittance falls below this
    round_samples: int = 0           # > 0: render in rounds of this many samples a ray (doubling); H100: slower
    mlp_dtype: str = "float32"       # rendering's decoder MLPs: float32 | float16 | bfloat16 (autocast)
    chunk: int = 1 << 15             # rays per chunk at evaluation


@dataclass
class OccupancyConfig:
    enabled: bool = True
    resolution: int = 128
    levels: int = 4
    update_every: int = 16
    warmup_steps: int = 256
    decay: float = 0.95
    threshold: float = 0.01          # on sigma * step (opacity-like), capped by the mean
    tighten_box: bool = False
    tighten_step: int = 0            # tighten at the first update past warm-up and this step
    max_samples: int = 1 << 18       # device-side sample budget per training batch


@dataclass
class TrainConfig:
    steps: int = 2000
    max_seconds: float = 0.0         # 0 = no wall-clock limit
    batch_rays: int = 4096
    lr_grid: float = 0.05
    lr_mlp: float = 2e-3
    lr_decay: float = 0.1            # final lr as a fraction of the initial one (exponential)
    grid_adam: str = "dense"         # dense | masked: the grid's Adam moves only the elements a step touched (DVGO)
    tv_weight: float = 0.0           # total variation of the latent grid (4 random vertices per ray a step)
    random_background: bool = False  # each training ray over its own random colour (needs alpha; as instant-ngp)
    seed: int = 0
    device: str = "auto"             # auto | cpu | cuda
    tf32: bool = True                # TensorFloat-32 matmuls for the MLPs on CUDA (Ampere and newer)
    cuda_graph: bool = False         # replay the step as a CUDA graph once its shapes settle (CUDA only)
    eval_every: int = 0              # 0 = only at the end
    log_every: int = 50
    checkpoint_every: int = 0        # 0 = only at the end


@dataclass
class VisibilityConfig:
    """NeRV-style visibility head, distilled from the density grid (gridnerf/visibility.py)."""
    enabled: bool = False            # joint distillation during training
    weight: float = 20.0             # loss weight (NeRV: 20); the head has its own optimiser, targets are stop-gradient
    warmup_steps: int = 500          # start distilling after this many field steps
    every: int = 1                   # distillation steps once every this many field steps
    resolution: int = 32             # head latent grid (per axis)
    feat_dim: int = 8
    hidden: int = 64
    layers: int = 3
    dir_freqs: int = 4
    pos_freqs: int = 2
    probe_samples: int = 8           # near-field probe: the density snapshot at x + k h w, k = 1..K (0 = none)
    probe_spacing: float = 1.0       # h in voxels of the density snapshot
    lr: float = 5e-3
    lr_grid: float = 0.05
    batch: int = 8192                # (x, w) pairs per distillation step
    uniform_fraction: float = 0.25   # share of points uniform in occupied cells (rest: near camera-ray surfaces)
    grid_resolution: int = 0         # density vertex grid to march (0 = the field's resolution)
    refresh_every: int = 64          # re-sample the density grid every this many distillation steps


@dataclass
class Config:
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    occupancy: OccupancyConfig = dataclasses.field(default_factory=OccupancyConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    visibility: VisibilityConfig = dataclasses.field(default_factory=VisibilityConfig)
