"""What a config costs on a CPU, before anything is allocated: seconds a training step and bytes of
memory, from the sizes in the config (for `train --device cpu` with a preset sized for a GPU).

The rates are measured on this project's CPU machines (a shared 2-core Xeon): the training step runs
~70-160 k samples a second a thread (lego_dense, then `lego`, at 256^3, 2^21 samples a step: 28 s a step on one thread,
9.8 GB peak; lego_cpu: 0.4 s, 1.3 GB); a training sample holds ~2 KB of activations and gradients, a
rendering sample ~0.6-0.9 KB, a grid element 16 bytes (value, gradient, two Adam moments).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

from .config import Config

SAMPLES_PER_SECOND_THREAD = 80_000
TRAIN_BYTES_PER_SAMPLE = 2048
RENDER_BYTES_PER_SAMPLE = 900
GRID_BYTES_PER_ELEMENT = 16
OCCUPIED_SHARE = 0.25  # of a ray's steps across the box that a training batch marches, before the cap

SLOW_STEP_SECONDS = 2.0  # a step slower than this on the CPU gets the warning


@dataclass
class Footprint:
    samples_per_step: int
    seconds_per_step: float
    memory_bytes: int
    grid_elements: int

    def hours(self, steps: int) -> float:
        return steps * self.seconds_per_step / 3600.0


def grid_elements(cfg: Config) -> int:
    """Trainable grid values at the final resolution (the hash tables' upper bound for multires)."""
    fc = cfg.field
    if getattr(fc, "encoding", "dense") == "multires":
        return fc.levels * (1 << fc.log2_table_size) * fc.features_per_level
    return fc.resolution ** 3 * fc.feat_dim


def estimate(cfg: Config, threads: int = 1) -> Footprint:
    """A training step's samples, its CPU seconds on `threads` threads and the peak memory (training or the
    evaluation chunk, whichever is larger; the images come on top)."""
    rc, tc = cfg.render, cfg.train
    divisions = rc.train_step_divisions or rc.step_divisions
    samples = int(tc.batch_rays * divisions * OCCUPIED_SHARE)
    if cfg.occupancy.enabled:
        samples = min(samples, cfg.occupancy.max_samples)
    elements = grid_elements(cfg)
    seconds = samples / (SAMPLES_PER_SECOND_THREAD * max(1, threads) ** 0.8) + elements * 4e-9
    peak = max(samples * TRAIN_BYTES_PER_SAMPLE, rc.chunk_samples * RENDER_BYTES_PER_SAMPLE)
    return Footprint(samples, seconds, elements * GRID_BYTES_PER_ELEMENT + peak, elements)


def physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def cpu_warning(cfg: Config, threads: int, preset: str | None = None, memory: int | None = None) -> str | None:
    """One line for a CPU run of a config sized for a GPU (a step slower than SLOW_STEP_SECONDS, or more
    than half the machine's memory), else None."""
    fp = estimate(cfg, threads)
    memory = physical_memory() if memory is None else memory
    heavy = memory is not None and fp.memory_bytes > memory // 2
    if fp.seconds_per_step < SLOW_STEP_SECONDS and not heavy:
        return None
    gb = fp.memory_bytes / 2 ** 30
    total = fp.hours(cfg.train.steps)
    span = f"{total:.1f} h" if total >= 1 else f"{total * 60:.0f} min"
    room = ""
    if memory is not None:
        room = f" (this machine has {memory / 2 ** 30:.0f} GB" + (": it would run out)" if fp.memory_bytes > memory
                                                                 else ")")
    name = f"'{preset}' " if preset else ""
    hint = "--config lego_cpu" if preset and str(preset).startswith("lego") else "a CPU-sized preset (e.g. lego_cpu)"
    return (f"config {name}is sized for a GPU: on this CPU ({threads} threads) expect ~{fp.seconds_per_step:.0f} s a "
            f"step ({cfg.train.steps} steps: ~{span}) and ~{gb:.1f} GB of memory{room}; for a CPU run use {hint}, "
            f"or fewer rays and samples (train.batch_rays, occupancy.max_samples)")
