"""Memory a setting asks for, estimated before anything is allocated, against what the device has free.

The estimates are upper-bound-ish sums of the big buffers (latent grid with its gradient and Adam moments,
occupancy grid, a training batch's rays and samples, kept video frames, export lattices), not a model of
every temporary: they catch settings that cannot fit (a 4096^3 grid, 2e9 rays a batch) with one line that
names the key, before a MemoryError or an OOM kill could. What fits by estimate may still run out of
memory; the CLI reports that as one line too.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

from .config import Config
from .errors import ConfigError

F32 = 4
RAY_BYTES = 256  # a training ray: indices, origin, direction, target, background, outputs and their grads
# An orbit or light-orbit video longer than this is refused whatever the memory (69 minutes at 24 fps).
MAX_FRAMES = 100_000


@dataclass
class Need:
    """`nbytes` of memory asked for by setting `key` (a config key or a flag), described by `what`."""

    key: str
    value: object
    nbytes: int
    what: str


def human(n: float) -> str:
    for unit, div in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if n >= div:
            return f"{n / div:.1f} {unit}"
    return f"{int(n)} bytes"


def _cgroup_free() -> int | None:
    """Memory left under this process's cgroup limit (containers), or None when there is none."""
    for limit_path, used_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                  ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                   "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = Path(limit_path).read_text().strip()
            used = int(Path(used_path).read_text().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 1 << 60:
            return max(0, int(limit) - used)
    return None


def free_bytes(device) -> int | None:
    """Free memory of a torch device: CUDA's free memory, or the host's available memory (MemAvailable,
    within a cgroup limit); None when it cannot be told (then nothing is refused)."""
    if getattr(device, "type", str(device)) == "cuda":
        import torch

        return int(torch.cuda.mem_get_info(device)[0])
    free = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                free = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if free is None:
        try:
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    cg = _cgroup_free()
    return free if cg is None else min(free, cg)


# --------------------------------------------------------------------------- training

def _multires_rows(fc) -> int:
    """Table rows of all levels of a multires encoding (each level at most 2^log2_table_size)."""
    levels = max(1, fc.levels)
    growth = math.exp((math.log(fc.max_resolution) - math.log(fc.base_resolution)) / max(1, levels - 1))
    return sum(min(1 << fc.log2_table_size, (int(fc.base_resolution * growth ** level) + 1) ** 3)
               for level in range(levels))


def training_needs(cfg: Config) -> list[Need]:
    """The big buffers of training `cfg`: field, occupancy grid, batch, visibility head."""
    fc, oc, tc, rc, vc = cfg.field, cfg.occupancy, cfg.train, cfg.render, cfg.visibility
    per_sample = (fc.feat_dim + 2 * fc.hidden + fc.geo_feat_dim + 16 + 12) * F32 * 3  # saved for backward + grads
    if fc.encoding == "multires":
        needs = [Need("field.log2_table_size", fc.log2_table_size, _multires_rows(fc) * fc.features_per_level * F32 * 4,
                      "the hash tables with their gradient and Adam moments"),
                 Need("field.resolution", fc.resolution, fc.resolution ** 3 * F32, "its density lattice")]
    else:
        # param, grad, two Adam moments, and the new grid next to the old one while upsampling
        needs = [Need("field.resolution", fc.resolution, fc.resolution ** 3 * fc.feat_dim * F32 * 5,
                      f"the latent grid {fc.resolution}^3 x {fc.feat_dim} features with its gradient and Adam moments")]
    if oc.enabled:
        needs.append(Need("occupancy.resolution", oc.resolution, oc.levels * oc.resolution ** 3 * 8,
                          f"the occupancy grid, {oc.levels} levels of {oc.resolution}^3"))
        samples = Need("occupancy.max_samples", oc.max_samples, oc.max_samples * per_sample,
                       "a training batch's samples")
    else:
        per_ray = math.ceil(math.sqrt(3.0) * (rc.train_step_divisions or rc.step_divisions)) + 3
        samples = Need("train.batch_rays", tc.batch_rays, tc.batch_rays * per_ray * per_sample,
                       f"a training batch's samples ({per_ray} a ray without occupancy skipping)")
    needs += [Need("train.batch_rays", tc.batch_rays, tc.batch_rays * RAY_BYTES, "a training batch's rays"), samples]
    if vc.enabled:
        needs += [Need("visibility.resolution", vc.resolution, vc.resolution ** 3 * vc.feat_dim * F32 * 4,
                       "the visibility head's grid with its gradient and Adam moments"),
                  Need("visibility.batch", vc.batch, vc.batch * (2 * fc.resolution + 64) * F32 * 4,
                       "a distillation batch's marches")]
    return needs


def _with(cfg: Config, key: str, value) -> Config:
    sec, k = key.split(".")
    return dataclasses.replace(cfg, **{sec: dataclasses.replace(getattr(cfg, sec), **{k: value})})


def check_training(cfg: Config, device) -> None:
    """ConfigError naming the key that asks for the most memory when training cfg cannot fit the free
    memory of device (with the largest value of that key that would fit)."""
    needs = training_needs(cfg)
    check(needs, device, lambda key, v: sum(n.nbytes for n in training_needs(_with(cfg, key, v))))


def check(needs: list[Need], device, total_for=None) -> None:
    """ConfigError when the needs add up to more than device's free memory: it names the biggest need's key
    and value, the bytes, the free memory and (with total_for(key, value) -> bytes, for an int key) the
    largest value of that key that fits."""
    free = free_bytes(device)
    total = sum(n.nbytes for n in needs)
    if free is None or total <= free:
        return
    big = max(needs, key=lambda n: n.nbytes)
    fits = ""
    if total_for is not None and isinstance(big.value, int) and not isinstance(big.value, bool):
        best = largest_fitting(lambda v: total_for(big.key, v), big.value, free)
        fits = f"; at most {best} fits" if best else "; no value fits"
    rest = f" (all together {human(total)})" if total > 1.05 * big.nbytes else ""
    where = getattr(device, "type", str(device))
    raise ConfigError(f"'{big.key}' = {big.value} needs about {human(big.nbytes)} for {big.what}{rest}, more than "
                      f"the {human(free)} of free memory on {where}{fits}")


def largest_fitting(total_for, value: int, free: int) -> int:
    """The largest v in [1, value] with total_for(v) <= free (0 if none), by bisection."""
    lo, hi = 0, value
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if total_for(mid) <= free:
            lo = mid
        else:
            hi = mid - 1
    return lo


# --------------------------------------------------------------------------- other commands

def check_frame_count(flag: str, frames: int) -> None:
    """At most MAX_FRAMES frames (before cameras for them are made)."""
    if frames > MAX_FRAMES:
        raise ConfigError(f"{flag} {frames}: at most {MAX_FRAMES} frames (69 minutes at 24 fps)")


def check_frames(flag: str, frames: int, width: int, height: int, device="cpu") -> None:
    """A video of `frames` frames of width x height kept in memory (for the mp4): at most MAX_FRAMES and
    within the host's free memory."""
    check_frame_count(flag, frames)
    per = width * height * 3 + 160  # uint8 frame + its camera
    check([Need(flag, frames, frames * per, f"{frames} frames of {width}x{height} kept for the video")], device,
          lambda key, v: v * per)


def check_lattice(flag: str, resolution: int, device="cpu") -> None:
    """An export lattice of resolution^3 samples in memory: its points (meshgrid and stacked), the density
    (device and host copies), occupancy and the marching-cubes work: about 10 floats a sample."""
    per = 10 * F32
    check([Need(flag, resolution, resolution ** 3 * per, f"a {resolution}^3 density lattice")], device,
          lambda key, v: v ** 3 * per)


def check_march_grid(flag: str, resolution: int, pairs: int, device) -> None:
    """A density vertex grid of resolution^3 to march and `pairs` (x, w) pairs marched through it."""
    needs = [Need(flag, resolution, resolution ** 3 * F32 * 2, f"a {resolution}^3 density grid to march"),
             Need("--batch", pairs, pairs * (2 * resolution + 64) * F32 * 4, f"{pairs} marched pairs a step")]
    check(needs, device)
