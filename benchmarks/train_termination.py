"""Would early ray termination pay in training? For a trained run: the share of a training batch's marched
samples that lie behind transmittance < eps (what termination would drop), and the time share of the
colour stage (field.color forward + backward on those samples) in a training step.

    python3 -P benchmarks/train_termination.py --run RUN [--eps 1e-4] [--repeats 5] --out OUT.json

The batch is the one a training step of the run takes (its sample budget's ray count), and the colour stage
runs under the step's TF32 setting; `step_graph` says whether the timed steps were replayed as a CUDA graph.

Dropping the samples behind the cutoff saves at most behind_fraction x (colour share of the step): their
density is needed anyway to find them, and a fixed-shape (CUDA-graph) step would still have to compact them.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def _timed(fn, device: torch.device, repeats: int) -> float:
    """Median wall ms of fn() over `repeats` synchronised calls, after one warm-up call."""
    from gridnerf.bench import _sync

    fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    return sorted(times)[len(times) // 2]


def training_samples(trainer, rays_o: torch.Tensor, rays_d: torch.Tensor):
    """The training march of rays [R, 3] (every marched sample, no termination) and the field's decoding:
    -> (ray index [S] int64, t_start [S], t_end [S], sigma [S], geometry features [S, G], unit dirs [R, 3])."""
    from gridnerf.rays import unit_directions
    from gridnerf.ops import march

    est = trainer.estimator
    d = unit_directions(rays_d)
    with torch.no_grad():
        idx, t0, t1, _ = march(rays_o, d, est.aabb.to(rays_o), est.bitfield, est.levels, trainer.train_step_size)
        idx = idx.long()
        sigma, geo = trainer.field.decode(rays_o[idx] + (0.5 * (t0 + t1))[:, None] * d[idx])
    return idx, t0, t1, sigma, geo, d


def behind_cutoff(sigma, t_start, t_end, ray_indices, n_rays: int, eps: float) -> torch.Tensor:
    """[S] bool: the samples in front of which the ray's transmittance is already below eps."""
    from gridnerf.sampling import transmittance_before

    return transmittance_before(sigma, t_start, t_end, ray_indices, n_rays) < eps


def measure(trainer, eps: float, repeats: int) -> dict:
    field, dev = trainer.field, trainer.device
    n_rays = trainer.budget.rays if trainer.budget is not None else trainer.cfg.train.batch_rays
    o, d, _, _ = trainer.sample_batch(n_rays)
    idx, t0, t1, sigma, geo, d = training_samples(trainer, o, d)
    behind = behind_cutoff(sigma, t0, t1, idx, n_rays, eps)
    geo = geo.detach().requires_grad_(True)
    dirs = d[idx]
    upstream = torch.rand(idx.shape[0], 3, device=dev, generator=trainer.generator)
    matmul = torch.backends.cuda.matmul

    def colour_stage():  # under the training step's TF32 setting (Trainer.step sets it the same way)
        before = matmul.allow_tf32
        matmul.allow_tf32 = dev.type == "cuda" and trainer.cfg.train.tf32
        try:
            rgb = field.color(geo, dirs)
            torch.autograd.grad(rgb, [geo] + list(field.color_net.parameters()), upstream)
        finally:
            matmul.allow_tf32 = before

    step_ms = _timed(trainer.step, dev, repeats)  # steps the in-memory trainer only (nothing is saved)
    colour_ms = _timed(colour_stage, dev, repeats)
    fraction = float(behind.float().mean()) if behind.numel() else 0.0
    return {"rays": n_rays, "marched_samples": int(idx.shape[0]), "eps": eps, "behind_fraction": fraction,
            "step_ms": step_ms, "colour_ms": colour_ms, "colour_share": colour_ms / step_ms,
            "saving_bound": fraction * colour_ms / step_ms,
            "step_graph": trainer.step_graph.summary() if trainer.step_graph else None}


def main(argv=None) -> int:
    from gridnerf.bench import device_name
    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True)
    p.add_argument("--eps", type=float, default=1e-4, help="the termination threshold on transmittance")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default=None)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    trainer = load_run(RunDir(args.run), args.device)
    if trainer.estimator is None:
        raise SystemExit("train_termination: the run has no occupancy grid (occupancy.enabled is false)")
    step = trainer.global_step  # measure() steps the in-memory trainer
    res = measure(trainer, args.eps, args.repeats)
    res.update(card=device_name(trainer.device), run=str(args.run), step=step)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
