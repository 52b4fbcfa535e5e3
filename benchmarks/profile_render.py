"""Where the accelerated renderer's time goes: synchronised ms per test view of a run, then a
torch.profiler trace of a few views (GPU and CPU tables) and the synchronising calls CUDA's sync debug
mode reports while rendering.

    python3 -P benchmarks/profile_render.py --run RUN --views 3 [--chunk N] --out $OUT/render_profile.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a run directory of `gridnerf train`")
    ap.add_argument("--views", type=int, default=3, help="test views to time and trace")
    ap.add_argument("--chunk", type=int, default=0, help="rays per render chunk (0: the run's render.chunk)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--out", metavar="FILE.json")
    args = ap.parse_args(argv)
    if args.views < 1 or args.chunk < 0:
        ap.error("--views must be >= 1 and --chunk >= 0")

    from gridnerf.bench import profile_tables, synchronising_calls
    from gridnerf.cli import load_run
    from gridnerf.rundir import RunDir
    from gridnerf.train import resolve_device

    dev = resolve_device(args.device)
    trainer = load_run(RunDir(args.run), str(dev), training_views=False)
    if args.chunk:
        trainer.cfg.render.chunk = args.chunk
    split = trainer.scene.test
    n = min(args.views, len(split))
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def render_all():
        for i in range(n):
            trainer.render_view(split, i)

    render_all()  # warm-up: kernel loading, allocator growth
    sync()
    start = time.perf_counter()
    render_all()
    sync()
    ms = 1e3 * (time.perf_counter() - start) / n
    syncs = [m[:300] for m in synchronising_calls(lambda: trainer.render_view(split, 0), dev)]
    table, cpu_table = profile_tables(render_all, dev)
    result = {"run": args.run, "device": str(dev),
              "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
              "views": n, "chunk": trainer.cfg.render.chunk, "ms_per_view": ms,
              "grid_resolution": list(trainer.field.resolution), "syncs_per_view": len(syncs), "syncs": syncs,
              "table": table, "cpu_table": cpu_table}
    print(f"{ms:.2f} ms/view over {n} views (chunk {result['chunk']}), {len(syncs)} syncs in one view")
    print(result["table"])
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
