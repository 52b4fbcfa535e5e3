"""The decoder MLPs, fused (ops.fused_mlp) against PyTorch: time per 2^20 samples, forward and forward +
backward (gradients of x, weights and biases), median of repeats.

    python3 -P benchmarks/mlp_bench.py [--samples 1048576] [--repeats 20] [--out mlp_bench.json]

Runs on CUDA when present, else on the CPU (fewer samples by default; there the fused kernels run Warp's
CPU tile code, a correctness path, not a fast one). Nets: the field's density MLP on a dense grid's 16 and a
hash grid's 32 features (-> 64 -> 16) and its colour MLP (31 -> 64 -> 64 -> 3). Paths: torch float32
(TF32 off), torch float16 (autocast, as render.mlp_dtype = "float16"; CUDA only), fused float32, fused
float16 (float32 sums). Each row also gives the largest deviation of its output from torch float32.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch import nn

from gridnerf import ops

NETS = {"density16": [16, 64, 16], "density32": [32, 64, 16], "color": [31, 64, 64, 3]}


def make_net(widths, device) -> nn.Sequential:
    layers = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers).to(device)


def path_fn(net: nn.Sequential, path: str):
    """x -> y for one path; the fused ones read the nn.Linear parameters, as the field does."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    if path.startswith("fused"):
        dtype = torch.float16 if path.endswith("16") else torch.float32
        return lambda x: ops.fused_mlp(x, [m.weight for m in linears], [m.bias for m in linears], dtype)
    if path == "torch16":
        def run(x):
            with torch.autocast(x.device.type, dtype=torch.float16):
                return net(x)
        return run
    return net


def timed(fn, device, repeats: int, warmup: int = 3) -> float:
    """Median seconds of fn() over repeats (CUDA events on the GPU)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
        else:
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_net(name: str, widths, n: int, device, repeats: int, paths) -> list[dict]:
    torch.manual_seed(0)
    net = make_net(widths, device)
    x = torch.randn(n, widths[0], device=device) * 0.5
    dy = torch.randn(n, widths[-1], device=device)
    params = list(net.parameters())
    with torch.no_grad():
        y_ref = net(x).float()
    rows = []
    for path in paths:
        fn = path_fn(net, path)
        xg = x.clone().requires_grad_()

        def forward():
            with torch.no_grad():
                return fn(x)

        def forward_backward():
            y = fn(xg)
            torch.autograd.grad(y, [xg, *params], dy.to(y.dtype))

        with torch.no_grad():
            err = float((fn(x).float() - y_ref).abs().max())
        scale = (1 << 20) / n  # times per 2^20 samples
        rows.append(dict(net=name, widths=widths, path=path, samples=n, max_abs_dev=err,
                         forward_ms=timed(forward, device, repeats) * scale * 1e3,
                         forward_backward_ms=timed(forward_backward, device, repeats) * scale * 1e3))
    return rows


def print_table(rows, device_name: str) -> None:
    print(f"decoder MLPs on {device_name}: ms per 2^20 samples (median), speed-up vs torch32 of the same net")
    print(f"{'net':<10} {'path':<8} {'fwd ms':>9} {'x':>6} {'fwd+bwd ms':>11} {'x':>6} {'max |dev|':>10}")
    base = {r["net"]: r for r in rows if r["path"] == "torch32"}
    for r in rows:
        b = base.get(r["net"])
        sf = b["forward_ms"] / r["forward_ms"] if b else float("nan")
        sb = b["forward_backward_ms"] / r["forward_backward_ms"] if b else float("nan")
        print(f"{r['net']:<10} {r['path']:<8} {r['forward_ms']:9.3f} {sf:6.2f} {r['forward_backward_ms']:11.3f} "
              f"{sb:6.2f} {r['max_abs_dev']:10.2e}")


def main() -> None:
    cuda = torch.cuda.is_available()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1 << 20 if cuda else 1 << 13)
    ap.add_argument("--repeats", type=int, default=20 if cuda else 3)
    ap.add_argument("--nets", default=",".join(NETS), help="comma-separated: " + ", ".join(NETS))
    ap.add_argument("--out", default="", help="also write the rows as JSON here")
    args = ap.parse_args()
    device = torch.device("cuda" if cuda else "cpu")
    if cuda:
        torch.backends.cuda.matmul.allow_tf32 = False
    name = torch.cuda.get_device_name(device) if cuda else f"CPU ({torch.get_num_threads()} torch threads)"
    paths = ["torch32", "torch16", "fused32", "fused16"] if cuda else ["torch32", "fused32", "fused16"]
    rows = []
    for net in args.nets.split(","):
        rows += bench_net(net, NETS[net], args.samples, device, args.repeats, paths)
    print_table(rows, name)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(device=name, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
