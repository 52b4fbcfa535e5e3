"""Data-parallel scaling: throughput and time-to-PSNR per rank count (`python -m gridnerf.distributed`)."""
from __future__ import annotations

import time
from pathlib import Path

import torch
import torch.distributed as dist

from ..config import Config
from .group import broadcast_object, control_group, rank, world_size
from .launch import launch
from .trainer import DistributedTrainer


def _scaling_worker(cfg: Config, budgets: list[float], eval_views: int) -> dict:
    """One rank of `scaling`: warm-up (compile) apart, then one run evaluated by rank 0 at each training
    budget (the clock pauses while it evaluates), as gridnerf.bench.time_to_psnr does for one process."""
    from ..train import scene_from_config

    scene = scene_from_config(cfg, None)
    t0 = time.perf_counter()
    warm = DistributedTrainer(cfg, scene)
    warm.train(steps=2)
    if rank() == 0:
        warm.evaluate("test", max_views=1, with_ssim=False)
    del warm
    compile_seconds = time.perf_counter() - t0
    tr = DistributedTrainer(cfg, scene)
    count = {"rays": 0}
    samples = torch.zeros((), dtype=torch.int64, device=tr.device)

    def counter(t, loss):
        nonlocal samples
        count["rays"] += t.budget.last_rays if t.budget is not None else t.cfg.train.batch_rays
        if t.estimator is not None:
            samples = samples + torch.clamp(t.estimator.demand, max=t.estimator.capacity)

    points = []
    for budget in budgets:
        remaining = broadcast_object(budget - tr.train_seconds if rank() == 0 else None)  # rank 0's clock
        if remaining > 0:
            tr.train(steps=tr.cfg.train.steps, max_seconds=remaining, callback=counter)
        totals = torch.tensor([count["rays"], int(samples)], dtype=torch.float64)
        dist.all_reduce(totals, group=control_group())  # every rank's rays and samples
        point = {"budget": budget, "seconds": tr.train_seconds, "steps": tr.global_step,
                 "rays_per_second": float(totals[0]) / max(tr.train_seconds, 1e-9),
                 "samples_per_second": float(totals[1]) / max(tr.train_seconds, 1e-9) if tr.estimator else None}
        if rank() == 0:
            point["psnr"] = tr.evaluate("test", max_views=eval_views, with_ssim=False).psnr
            print(f"scaling: {world_size()} rank(s): {point}", flush=True)
        points.append(point)
    dev = tr.device
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU, {torch.get_num_threads()} threads/rank"
    return {"nproc": world_size(), "card": card, "compile_seconds": compile_seconds, "points": points,
            "batch_rays_per_rank": tr.cfg.train.batch_rays}


def scaling(cfg: Config, nprocs: list[int], budgets: list[float], eval_views: int = 0) -> list[dict]:
    """Throughput and time-to-PSNR of data-parallel training for each rank count (rank 0's results)."""
    return [launch(cfg, n, _scaling_worker, budgets, eval_views)[0] for n in nprocs]


def main(argv=None) -> int:
    """python -m gridnerf.distributed --config lego --data PATH --nproc 1 2 4 --budgets 30 60 120 --out F.json"""
    import argparse
    import json

    from ..configfile import resolve_config
    from ..scenes.source import source_config

    p = argparse.ArgumentParser(prog="python -m gridnerf.distributed",
                                description="Data-parallel scaling: throughput and time-to-PSNR per rank count.")
    p.add_argument("--config", default="default")
    p.add_argument("--data")
    p.add_argument("--scene")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--nproc", type=int, nargs="+", default=[1, 2])
    p.add_argument("--budgets", type=float, nargs="+", default=[10, 30, 60])
    p.add_argument("--eval-views", type=int, default=0, help="first N test views (0 = all)")
    p.add_argument("--out", default="scaling.json")
    args = p.parse_args(argv)
    cfg = resolve_config(args.config, args.set, source_config(args.data, args.scene))
    rows = []
    for n in args.nproc:
        rows += scaling(cfg, [n], args.budgets, args.eval_views)
        Path(args.out).write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "config": args.config,
                                              "sets": args.set, "runs": rows}, indent=2))
    for row in rows:
        for pt in row["points"]:
            print(f"{row['nproc']} x {row['card']}: {pt['seconds']:.1f} s, step {pt['steps']}, "
                  f"PSNR {pt.get('psnr', float('nan')):.2f} dB, {pt['rays_per_second'] / 1e6:.3f} M rays/s")
    return 0
