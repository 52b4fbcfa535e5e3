"""Range and consistency checks of a typed Config (validate), with RULES, the per-key ranges: what a
value must be, in words, for the one-line ConfigError that names the key."""
from __future__ import annotations

import math

from .config import MLP_DTYPE_NAMES, Config, config_sections, field_types
from .errors import ConfigError


def _gt0(v):
    return v > 0


def _ge0(v):
    return v >= 0


def _ge1(v):
    return v >= 1


def _ge2(v):
    return v >= 2


def _unit_open_closed(v):
    return 0 < v <= 1


# (check, what the value must be). Keys absent from the dataclasses are skipped, so sections may grow.
RULES: dict[str, tuple] = {
    "scene.source": (lambda v: bool(v.strip()), "set (pass --data PATH or --scene NAME)"),
    "scene.background": (lambda v: v in ("auto", "white", "black"), "'auto', 'white' or 'black'"),
    "scene.downscale": (_ge1, ">= 1"),
    "scene.resolution": (_ge2, ">= 2"),
    "scene.test_resolution": (lambda v: v == 0 or v >= 2, "0 (= scene.resolution) or >= 2"),
    "scene.n_train": (_ge1, ">= 1"),
    "scene.n_test": (_ge1, ">= 1"),
    "scene.max_images": (_ge0, ">= 0 (0 = all)"),
    "scene.space": (lambda v: v in ("box", "ndc", "contract"), "'box', 'ndc' or 'contract'"),
    "scene.center": (lambda v: len(v) in (0, 3) and all(math.isfinite(c) for c in v), "[] (auto) or [x, y, z]"),
    "scene.radius": (_ge0, ">= 0 (0 = auto)"),
    "render.t_lin": (_ge0, ">= 0 (0 = auto)"),
    "render.near": (_ge0, ">= 0"),
    "render.far": (_gt0, "> 0 (and above render.near)"),
    "field.resolution": (_ge2, ">= 2"),
    "field.initial_resolution": (lambda v: v == 0 or v >= 2, "0 (off) or >= 2"),
    "field.upsample_steps": (lambda v: all(s > 0 for s in v) and len(set(v)) == len(v),
                             "distinct steps > 0"),
    "field.feat_dim": (_ge1, ">= 1"),
    "field.hidden": (_ge1, ">= 1"),
    "field.geo_feat_dim": (_ge1, ">= 1"),
    "field.sh_degree": (lambda v: 0 <= v <= 3, "in 0..3"),
    "field.init_scale": (_gt0, "> 0"),
    "field.encoding": (lambda v: v in ("dense", "multires"), "'dense' or 'multires'"),
    "field.density_activation": (lambda v: v in ("softplus", "exp"), "'softplus' or 'exp'"),
    "field.levels": (lambda v: 1 <= v <= 64, "in 1..64"),
    "field.features_per_level": (lambda v: 1 <= v <= 64, "in 1..64"),
    "field.log2_table_size": (lambda v: 3 <= v <= 26, "in 3..26 (8 .. 2^26 rows a level)"),
    "field.base_resolution": (_ge1, ">= 1"),
    "field.max_resolution": (lambda v: 1 <= v <= 1 << 20, "in 1..2^20"),
    "field.multires_init_scale": (_gt0, "> 0"),
    "field.fused_mlp": (lambda v: v in ("off", "float32", "float16"), "'off', 'float32' or 'float16'"),
    "render.step_divisions": (_ge1, ">= 1"),
    "render.train_step_divisions": (_ge0, ">= 0 (0 = same as step_divisions)"),
    "render.early_stop_eps": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "render.chunk": (_ge1, ">= 1"),
    "render.chunk_samples": (_ge1, ">= 1"),
    "render.round_samples": (lambda v: 0 <= v <= 1 << 20, "in 0 .. 2^20 (0 = one pass)"),
    "render.mlp_dtype": (lambda v: v in MLP_DTYPE_NAMES, " or ".join(MLP_DTYPE_NAMES)),
    "train.grid_adam": (lambda v: v in ("dense", "masked"), "dense or masked"),
    "occupancy.resolution": (_ge2, ">= 2"),
    "occupancy.levels": (_ge1, ">= 1"),
    "occupancy.update_every": (_ge1, ">= 1"),
    "occupancy.warmup_steps": (_ge0, ">= 0"),
    "occupancy.tighten_step": (_ge0, ">= 0"),
    "occupancy.decay": (_unit_open_closed, "in (0, 1]"),
    "occupancy.threshold": (lambda v: 0 <= v < 1, "in [0, 1) (an opacity of one marching step)"),
    "occupancy.max_samples": (_ge1, ">= 1"),
    "occupancy.march_segments": (lambda v: 1 <= v <= 256, "in 1 .. 256"),
    "train.steps": (_gt0, "> 0"),
    "train.max_seconds": (_ge0, ">= 0 (0 = no limit)"),
    "train.batch_rays": (_gt0, "> 0"),
    "train.lr_grid": (_gt0, "> 0"),
    "train.lr_mlp": (_gt0, "> 0"),
    "train.lr_decay": (_unit_open_closed, "in (0, 1]"),
    "train.tv_weight": (_ge0, ">= 0"),
    "train.seed": (_ge0, ">= 0"),
    "train.device": (lambda v: v in ("auto", "cpu", "cuda") or (v.startswith("cuda:") and v[5:].isdigit()),
                     "'auto', 'cpu', 'cuda' or 'cuda:N'"),
    "train.eval_every": (_ge0, ">= 0 (0 = only at the end)"),
    "train.log_every": (_ge1, ">= 1"),
    "train.checkpoint_every": (_ge0, ">= 0 (0 = only at the end)"),
    "visibility.weight": (_ge0, ">= 0"),
    "visibility.warmup_steps": (_ge0, ">= 0"),
    "visibility.every": (_ge1, ">= 1 (1 = a distillation step every field step)"),
    "visibility.resolution": (_ge2, ">= 2"),
    "visibility.feat_dim": (_ge1, ">= 1"),
    "visibility.hidden": (_ge1, ">= 1"),
    "visibility.layers": (_ge0, ">= 0 (0 = a linear head)"),
    "visibility.dir_freqs": (_ge0, ">= 0"),
    "visibility.pos_freqs": (_ge0, ">= 0"),
    "visibility.probe_samples": (_ge0, ">= 0 (0 = no near-field probe)"),
    "visibility.probe_spacing": (_gt0, "> 0"),
    "visibility.lr": (_gt0, "> 0"),
    "visibility.lr_grid": (_gt0, "> 0"),
    "visibility.batch": (_ge1, ">= 1"),
    "visibility.uniform_fraction": (lambda v: 0 <= v <= 1, "in [0, 1]"),
    "visibility.grid_resolution": (lambda v: v == 0 or v >= 2, "0 (the field's resolution) or >= 2"),
    "visibility.refresh_every": (_ge0, ">= 0 (0 = never)"),
    "method.name": (lambda v: v in ("grid", "nerf"), "'grid' or 'nerf'"),
    "method.pos_freqs": (lambda v: 0 <= v <= 24, "in 0..24"),
    "method.dir_freqs": (lambda v: 0 <= v <= 24, "in 0..24"),
    "method.depth": (_ge1, ">= 1"),
    "method.width": (_ge1, ">= 1"),
    "method.skip": (_ge0, ">= 0 (0 = no skip connection)"),
    "method.color_width": (_ge1, ">= 1"),
    "method.coarse_samples": (_ge1, ">= 1"),
    "method.fine_samples": (_ge1, ">= 1"),
    "field.table_dtype": (lambda v: v in ("float32", "float16"), "'float32' or 'float16'"),
    "method.train_dtype": (lambda v: v in ("bfloat16", "float32"), "'bfloat16' or 'float32'"),
}


def validate(cfg: Config, where: str = "") -> None:
    """Range checks on a typed Config; the first violation raises ConfigError naming the key."""
    prefix = f"{where}: " if where else ""
    for sec, cls in config_sections().items():
        section = getattr(cfg, sec)
        for k in field_types(cls):
            v = getattr(section, k)
            key = f"{sec}.{k}"
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{prefix}'{key}' must be finite, not {v!r}")
            rule = RULES.get(key)
            if rule is not None and not rule[0](v):
                raise ConfigError(f"{prefix}'{key}' must be {rule[1]}, not {v!r}")
    fc = cfg.field
    if fc.fit_box and not (cfg.occupancy.enabled and cfg.occupancy.tighten_box):
        raise ConfigError(f"{prefix}'field.fit_box' needs 'occupancy.enabled' and 'occupancy.tighten_box' "
                          "(the grid moves onto the tightened occupancy box)")
    if fc.table_dtype != "float32" and fc.encoding != "multires":
        raise ConfigError(f"{prefix}'field.table_dtype' = {fc.table_dtype!r} needs 'field.encoding' = 'multires' "
                          "(the dense grid's storage is float32)")
    if fc.encoding == "multires":
        if fc.max_resolution < fc.base_resolution:
            raise ConfigError(f"{prefix}'field.max_resolution' ({fc.max_resolution}) must not be below "
                              f"'field.base_resolution' ({fc.base_resolution})")
        if fc.initial_resolution or fc.upsample_steps:
            raise ConfigError(f"{prefix}'field.encoding' = 'multires' has its levels for coarse-to-fine: "
                              "set 'field.initial_resolution' = 0 and 'field.upsample_steps' = []")
        if cfg.train.tv_weight > 0:
            raise ConfigError(f"{prefix}'train.tv_weight' needs 'field.encoding' = 'dense' (a hash table has "
                              "no neighbouring vertices)")
    if cfg.render.far <= cfg.render.near:
        raise ConfigError(f"{prefix}'render.far' ({cfg.render.far:g}) must be above 'render.near' "
                          f"({cfg.render.near:g})")
    if cfg.method.name == "nerf":
        _validate_nerf(cfg, prefix)
    if fc.initial_resolution and fc.initial_resolution > fc.resolution:
        raise ConfigError(f"{prefix}'field.initial_resolution' ({fc.initial_resolution}) must not exceed "
                          f"'field.resolution' ({fc.resolution})")


def _validate_nerf(cfg: Config, prefix: str) -> None:
    """method.name = "nerf" samples every ray without a grid: the grid's own options must be off."""
    mc = cfg.method
    if mc.skip >= mc.depth:
        raise ConfigError(f"{prefix}'method.skip' ({mc.skip}) must be below 'method.depth' ({mc.depth})")
    grid_only = [("occupancy.enabled", cfg.occupancy.enabled), ("visibility.enabled", cfg.visibility.enabled),
                 ("field.fit_box", cfg.field.fit_box), ("train.tv_weight", cfg.train.tv_weight > 0)]
    for key, on in grid_only:
        if on:
            raise ConfigError(f"{prefix}'method.name' = 'nerf' has no grid: set '{key}' = "
                              f"{'0' if key == 'train.tv_weight' else 'false'} (configs/nerf.toml does)")
