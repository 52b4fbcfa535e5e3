"""The multiresolution grid's kernels (ops.hashgrid_encode) on a training-like batch, median ms of repeats:
forward, the table gradient's atomic scatter, and the scatter on a buffer padded as a training step's
(a third of the slots unused: copies of one dummy point with zero gradient, which the backward skips).

    python3 -P benchmarks/hashgrid_bench.py [--rays 8192] [--per-ray 24] [--spacing 0.0017] [--runs 1,4,8,16]
        [--repeats 20] [--out hashgrid.json]

The batch: rays from a sphere of cameras through the unit cube, `per-ray` samples each, consecutive in
memory as the marcher writes them; Instant-NGP's layout (16 levels of 2 features, 16^3 to 2048^3, T = 2^19).
--spacing 0 spreads a ray's samples over a unit of its length (the batch of the [E3] figures); a positive
spacing (box units; the lego march's step is ~sqrt(3)/1024) packs them as the occupancy grid leaves them,
around a surface. backward_run{R}_ms: the scatter with R consecutive points a thread (`run` of
ops.hashgrid_table_grad; run 1 is one thread a point).
Before the skip (2026-12-25, H200) the padded scatter took 11.5 ms inside a lego_multires step against
0.8 ms unpadded.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from gridnerf import ops
from gridnerf.twins.hashgrid import hashgrid_layout, level_tensor


def ray_batch(n_rays: int, per_ray: int, device, spacing: float = 0.0) -> torch.Tensor:
    """Points [R * per_ray, 3] in [0, 1]^3, ray by ray, from cameras on a sphere of radius 1.5 about the
    centre: per_ray samples over t in [1, 2], or (spacing > 0) `spacing` apart from t = 1.5 - half their span."""
    gen = torch.Generator().manual_seed(0)
    cams = torch.nn.functional.normalize(torch.randn(n_rays, 3, generator=gen), dim=-1) * 1.5
    target = torch.rand(n_rays, 3, generator=gen) * 0.6 - 0.3
    d = torch.nn.functional.normalize(target - cams, dim=-1)
    if spacing > 0:
        t = (1.5 + spacing * (torch.arange(per_ray) - (per_ray - 1) / 2)).view(1, -1, 1)
    else:
        t = torch.linspace(1.0, 2.0, per_ray).view(1, -1, 1)
    return (cams[:, None] + t * d[:, None] + 0.5).clamp(0, 1).reshape(-1, 3).to(device)


def median_ms(fn, repeats: int, device) -> float:
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    fn()
    sync()
    times = []
    for _ in range(repeats):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times.append(1e3 * (time.perf_counter() - start))
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=8192)
    ap.add_argument("--per-ray", type=int, default=24)
    ap.add_argument("--spacing", type=float, default=0.0)
    ap.add_argument("--runs", default="1,4,8,16", help="backward runs to time (comma-separated)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    table_size = 2 ** 19
    lv = hashgrid_layout(16, 16, 2048, table_size)
    levels = level_tensor(lv, device)
    rows = sum(x.size for x in lv)
    table = (torch.rand(rows, 2, device=device) * 2e-4 - 1e-4)
    points = ray_batch(args.rays, args.per_ray, device, args.spacing)
    n = points.shape[0]
    grad_out = torch.rand(n, 32, device=device) * 2 - 1
    result = {"device": torch.cuda.get_device_name() if device.type == "cuda" else "cpu", "samples": n,
              "table_rows": rows, "levels": len(lv), "spacing": args.spacing,
              "default_run": ops.hashgrid.BACKWARD_RUN}
    result["forward_ms"] = median_ms(lambda: ops.hashgrid_encode(table, points, levels, table_size), args.repeats,
                                     device)
    result["backward_ms"] = median_ms(
        lambda: ops.hashgrid_table_grad(grad_out, points, levels, table_size, table.shape), args.repeats, device)
    for run in [int(r) for r in args.runs.split(",") if r]:
        result[f"backward_run{run}_ms"] = median_ms(
            lambda: ops.hashgrid_table_grad(grad_out, points, levels, table_size, table.shape, run=run),
            args.repeats, device)
    pad = n // 2  # used slots = 2/3 of the buffer, as in a planned training step
    padded_points = torch.cat([points, points.new_zeros(pad, 3)])
    padded_grad = torch.cat([grad_out, grad_out.new_zeros(pad, 32)])
    result["backward_padded_ms"] = median_ms(
        lambda: ops.hashgrid_table_grad(padded_grad, padded_points, levels, table_size, table.shape), args.repeats,
        device)
    for k, v in result.items():
        print(f"{k:>22}: {v:.4g}" if isinstance(v, float) else f"{k:>22}: {v}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
