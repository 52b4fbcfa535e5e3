"""Would early ray termination pay in training? For a trained run: the share of a training batch's marched
samples that lie behind transmittance < eps (what termination would drop), and the time share of the
colour stage (field.color forward + backward on those samples) in a training step.

    python3 -P benchmarks/train_termination.py --run RUN [--rays N] [--eps 1e-4] [--repeats 5] --out OUT.json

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
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(1e3 * (time.perf_counter() - start))
    return sorted(times)[len(times) // 2]


def measure(trainer, n_rays: int, eps: float, repeats: int) -> dict:
    from gridnerf.data.rays import unit_directions
    from gridnerf.occupancy import march, transmittance_before

    est, field, dev = trainer.estimator, trainer.field, trainer.device
    o, d, _, _ = trainer.sample_batch(n_rays)
    d = unit_directions(d)
    with torch.no_grad():  # the training march (every marched sample, no termination)
        idx, t0, t1, _ = march(o, d, est.aabb.to(o), est.bitfield, est.levels, trainer.train_step_size)
        idx = idx.long()
        x = o[idx] + (0.5 * (t0 + t1))[:, None] * d[idx]
        sigma, geo = field.decode(x)
        behind = transmittance_before(sigma, t0, t1, idx, n_rays) < eps
    geo = geo.detach().requires_grad_(True)
    dirs = d[idx]
    upstream = torch.rand(x.shape[0], 3, device=dev, generator=trainer.generator)

    def colour_stage():
        rgb = field.color(geo, dirs)
        torch.autograd.grad(rgb, [geo] + list(field.color_net.parameters()), upstream)

    step_ms = _timed(trainer.step, dev, repeats)  # steps the in-memory trainer only (nothing is saved)
    colour_ms = _timed(colour_stage, dev, repeats)
    fraction = float(behind.float().mean()) if behind.numel() else 0.0
    return {"rays": n_rays, "marched_samples": int(x.shape[0]), "eps": eps, "behind_fraction": fraction,
            "step_ms": step_ms, "colour_ms": colour_ms, "colour_share": colour_ms / step_ms,
            "saving_bound": fraction * colour_ms / step_ms}


def main(argv=None) -> int:
    from gridnerf.bench import device_name
    from gridnerf.cli import load_run
    from gridnerf.rundir import RunDir

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True)
    p.add_argument("--rays", type=int, default=0, help="rays of the batch (default: the run's batch_rays)")
    p.add_argument("--eps", type=float, default=1e-4, help="the termination threshold on transmittance")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default=None)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    trainer = load_run(RunDir(args.run), args.device)
    if trainer.estimator is None:
        raise SystemExit("train_termination: the run has no occupancy grid (occupancy.enabled is false)")
    res = measure(trainer, args.rays or trainer.cfg.train.batch_rays, args.eps, args.repeats)
    res.update(card=device_name(trainer.device), run=str(args.run), step=trainer.global_step)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
