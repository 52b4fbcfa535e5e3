"""Typed configuration: one dataclass a section. TOML presets in configs/ fill these."""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any

from .occupancy_rule import DEFAULT_THRESHOLD

MLP_DTYPE_NAMES = ("float32", "float16", "bfloat16")  # render.mlp_dtype values (gridnerf.render.MLP_DTYPES)


@dataclass
class SceneConfig:
    source: str = "spheres"          # a built-in scene name or a dataset folder
    # auto | white | black: RGBA images are composited over white (auto) or the colour named; images without
    # alpha (real captures) keep their own background under auto: each training ray sees a random colour and
    # the photograph stays the target, so the field itself must produce what is behind (gridnerf.train)
    background: str = "auto"
    downscale: int = 1               # integer area-filter factor for photographs
    resolution: int = 64             # image size of built-in scenes
    test_resolution: int = 0         # image size of their test views (the same field of view; 0 = resolution)
    n_train: int = 48                # views of built-in scenes
    n_test: int = 8                  # held-out views of built-in scenes (the test split)
    max_images: int = 0              # 0 = all; otherwise evenly spaced per split (quick runs)
    # space: where the field lives (gridnerf/spaces.py). "box": the linear scene box; "ndc": NeRF's normalised
    # device coordinates of forward-facing captures (LLFF; needs near bounds, every camera looking down -z);
    # "contract": unbounded 360 captures, mip-NeRF 360's contraction of (x - center) / radius into [-2, 2]^3
    space: str = "box"               # box | ndc | contract
    center: list[float] = dataclasses.field(default_factory=list)  # contract: world point at the origin ([] = mean camera centre)
    radius: float = 0.0              # contract: world length of one normalised unit (0 = farthest camera from center)


@dataclass
class FieldConfig:
    resolution: int = 128            # final grid resolution (per axis)
    initial_resolution: int = 0      # 0 = start at `resolution`; else coarse-to-fine from here
    upsample_steps: list[int] = dataclasses.field(default_factory=list)  # steps at which the grid grows
    feat_dim: int = 16               # latent features a grid vertex
    hidden: int = 64                 # width of the decoder MLPs' hidden layer
    geo_feat_dim: int = 15           # geometry features the density MLP hands to the colour MLP
    sh_degree: int = 3               # spherical-harmonics degree of the view direction's encoding (0..3)
    density_shift: float = -4.0      # added to the raw density before its activation: a new field is near empty
    density_activation: str = "softplus"  # softplus | exp (Instant-NGP's: exp, its argument clamped at 15)
    init_scale: float = 0.1          # latent grid values start uniform in +-this
    fit_box: bool = False            # move the grid onto the occupancy grid's tightened box (occupancy.tighten_box)
    # encoding: "dense" = the latent voxel grid above (resolution, feat_dim, init_scale); "multires" = an
    # Instant-NGP multiresolution hash grid (the keys below; feat_dim is then levels * features_per_level,
    # resolution only the lattice it is sampled on for exports and snapshots; no upsample_steps, no tv_weight)
    encoding: str = "dense"          # dense | multires
    levels: int = 16                 # multires: L levels, N_l = floor(base_resolution * b^l) cells per axis
    features_per_level: int = 2      # multires: F features a level
    log2_table_size: int = 19        # multires: T = 2^this rows a level at most (finer levels are hashed into T)
    base_resolution: int = 16        # multires: N_min, the coarsest level's cells per axis
    max_resolution: int = 2048       # multires: N_max, the finest level's
    multires_init_scale: float = 1e-4  # multires: table entries start uniform in +-this (Instant-NGP's 1e-4)
    table_dtype: str = "float32"     # multires: float32 | float16 (reads a float16 copy; weights stay float32)
    # fused_mlp: "off" = the decoder MLPs are PyTorch (render.mlp_dtype's autocast applies); "float32" or
    # "float16" = on CUDA they run as one fused Warp kernel each (ops.fused_mlp; training and rendering), with
    # that compute precision (float16: float32 sums, float32 outputs). The CPU, and float64 fields, keep
    # PyTorch. Needs feat_dim and geo_feat_dim + SH terms <= 32, hidden <= 64, 1 + geo_feat_dim <= 16.
    fused_mlp: str = "off"           # off | float32 | float16


@dataclass
class RenderConfig:
    step_divisions: int = 1024       # marching step = sqrt(3) * box / step_divisions
    train_step_divisions: int = 0    # 0 = same as step_divisions; coarser steps train faster
    train_jitter: bool = False       # training rays start a random fraction of a step back (stratified samples)
    early_stop_eps: float = 1e-4     # stop a ray once transmittance falls below this
    round_samples: int = 0           # > 0: render in rounds of this many samples a ray (doubling); H100: slower
    mlp_dtype: str = "float32"       # rendering's decoder MLPs: float32 | float16 | bfloat16 (autocast)
    chunk: int = 1 << 15             # rays per chunk at evaluation
    chunk_samples: int = 1 << 20     # marched samples per evaluation chunk at most: its memory (~0.6-0.9 KB a sample)
    # scene.space = "contract" only, in normalised units (gridnerf/contraction.py): steps of the unit cube's
    # sqrt(3) * 2 / step_divisions up to t_lin, then growing in proportion to the distance, from near to far
    t_lin: float = 0.0               # contract: constant steps up to this distance (0 = farthest camera + 1)
    near: float = 0.05               # contract: samples start this far from the camera
    far: float = 1000.0              # contract: and end this far


@dataclass
class OccupancyConfig:
    enabled: bool = True             # skip empty space with an occupancy grid (off: march every step of the box)
    resolution: int = 128            # occupancy cells per axis (level 0)
    levels: int = 4                  # levels, each of half the last one's resolution (skips long empty runs)
    update_every: int = 16           # refresh the grid from the field's density every this many steps
    warmup_steps: int = 256          # every cell a camera sees counts as occupied until this step
    decay: float = 0.95              # each refresh keeps max(decay * old, new) density a cell
    threshold: float = DEFAULT_THRESHOLD  # occupied: 1 - exp(-sigma step) > this, in [0, 1), or sigma > the mean
    tighten_box: bool = False        # shrink the occupancy box to the occupied cells once (at tighten_step)
    tighten_step: int = 0            # tighten at the first update past warm-up and this step
    max_samples: int = 1 << 18       # device-side sample budget per training batch
    march_segments: int = 1          # threads a ray in the training march (the same samples; > 1: more parallel)


@dataclass
class TrainConfig:
    steps: int = 2000                # total training steps (the learning-rate schedule spans them)
    max_seconds: float = 0.0         # 0 = no wall-clock limit
    batch_rays: int = 4096           # rays a step (fewer when the sample budget is full)
    lr_grid: float = 0.05            # Adam learning rate of the latent grid
    lr_mlp: float = 2e-3             # Adam learning rate of the decoder MLPs
    lr_decay: float = 0.1            # final lr as a fraction of the initial one (exponential)
    grid_adam: str = "dense"         # dense | masked: the grid's Adam moves only the elements a step touched (DVGO)
    tv_weight: float = 0.0           # total variation of the latent grid (4 random vertices per ray a step)
    random_background: bool = False  # each training ray over its own random colour (needs alpha; as instant-ngp)
    seed: int = 0                    # seeds the rays drawn, the initial field and built-in scenes
    device: str = "auto"             # auto | cpu | cuda
    tf32: bool = True                # TensorFloat-32 matmuls for the MLPs on CUDA (Ampere and newer)
    cuda_graph: bool = False         # replay the step as a CUDA graph once its shapes settle (CUDA only)
    eval_every: int = 0              # 0 = only at the end
    log_every: int = 50              # a train.log line (loss, PSNR, rays/s) every this many steps
    checkpoint_every: int = 0        # 0 = only at the end


@dataclass
class VisibilityConfig:
    """NeRV-style visibility head, distilled from the density grid (gridnerf/visibility/)."""
    enabled: bool = False            # joint distillation during training
    weight: float = 20.0             # loss weight (NeRV: 20); the head has its own optimiser, targets are stop-gradient
    warmup_steps: int = 500          # start distilling after this many field steps
    every: int = 1                   # distillation steps once every this many field steps
    resolution: int = 32             # head latent grid (per axis)
    feat_dim: int = 8                # head latent features a vertex
    hidden: int = 64                 # head MLP width
    layers: int = 3                  # head MLP layers
    dir_freqs: int = 4               # frequencies of the direction's positional encoding
    pos_freqs: int = 2               # frequencies of the position's encoding
    probe_samples: int = 8           # near-field probe: the density snapshot at x + k h w, k = 1..K (0 = none)
    probe_spacing: float = 1.0       # h in voxels of the density snapshot
    lr: float = 5e-3                 # Adam learning rate of the head's MLP
    lr_grid: float = 0.05            # Adam learning rate of the head's latent grid
    batch: int = 8192                # (x, w) pairs per distillation step
    uniform_fraction: float = 0.25   # share of points uniform in occupied cells (rest: near camera-ray surfaces)
    grid_resolution: int = 0         # density vertex grid to march (0 = the field's resolution)
    refresh_every: int = 64          # re-sample the density grid every this many distillation steps


@dataclass
class MethodConfig:
    """[method]: what is trained. "grid" = the hybrid voxel grid ([field], [occupancy]); "nerf" = the NeRF
    paper's method in plain PyTorch (gridnerf/nerf.py; configs/nerf.toml), the baseline the grid accelerates.
    The other keys are NeRF's (ignored by the grid); sizes are the paper's."""
    name: str = "grid"               # grid | nerf
    pos_freqs: int = 10              # nerf: L of the position's encoding (x, sin 2^k pi x, cos 2^k pi x; k < L)
    dir_freqs: int = 4               # nerf: L of the view direction's encoding
    depth: int = 8                   # nerf: layers of the density MLP
    width: int = 256                 # nerf: their width
    skip: int = 5                    # nerf: the encoded position joins layer `skip`'s activation (0 = no skip)
    color_width: int = 128           # nerf: the colour branch (feature + encoded direction -> this -> rgb)
    coarse_samples: int = 64         # nerf: stratified samples a ray for the coarse network
    fine_samples: int = 128          # nerf: importance samples from the coarse weights (the fine network sees both)
    train_dtype: str = "bfloat16"    # nerf: training autocast on CUDA: bfloat16 | float32 (the CPU trains in float32)


@dataclass
class Config:
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    occupancy: OccupancyConfig = dataclasses.field(default_factory=OccupancyConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    visibility: VisibilityConfig = dataclasses.field(default_factory=VisibilityConfig)
    method: MethodConfig = dataclasses.field(default_factory=MethodConfig)


def config_sections() -> dict[str, type]:
    """{section name: its dataclass} of Config, in declaration order."""
    hints = typing.get_type_hints(Config)
    return {f.name: hints[f.name] for f in dataclasses.fields(Config)}


def field_types(cls: type) -> dict[str, Any]:
    """{field name: its resolved type} of a section dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}
