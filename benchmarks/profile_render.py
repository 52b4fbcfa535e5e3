"""Where the accelerated renderer's time goes: synchronised ms per test view of a run, then a
torch.profiler trace of a few views (GPU and CPU tables) and the synchronising calls CUDA's sync debug
mode reports while rendering.

    python3 -P benchmarks/profile_render.py --run RUN --views 3 [--chunk N] [--variant NAME:KEY=V;...] \
        --out $OUT/render_profile.json

--variant times the same views with other render settings (rounds, MLP precision, chunk) on the same run.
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
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE;KEY=VALUE",
                    help="also time the views with these render settings (keys: round_samples, mlp_dtype, "
                         "chunk), e.g. 'onepass:round_samples=0' or 'half:mlp_dtype=float16'")
    ap.add_argument("--out", metavar="FILE.json")
    args = ap.parse_args(argv)
    if args.views < 1 or args.chunk < 0:
        ap.error("--views must be >= 1 and --chunk >= 0")
    variants = []
    for spec in args.variant:
        name, _, sets = spec.partition(":")
        pairs = [kv.split("=", 1) for kv in sets.split(";") if kv]
        if not name or any(len(kv) != 2 or kv[0] not in RENDER_KEYS for kv in pairs):
            ap.error(f"--variant {spec!r}: expected NAME:KEY=VALUE;... with keys {', '.join(RENDER_KEYS)}")
        try:
            settings = {k: RENDER_KEYS[k](v) for k, v in pairs}
        except ValueError:
            ap.error(f"--variant {spec!r}: a value is not a number")
        from gridnerf.config_rules import RULES

        for k, v in settings.items():
            check, expected = RULES[f"render.{k}"]
            if not check(v):
                ap.error(f"--variant {spec!r}: render.{k} must be {expected}, not {v!r}")
        variants.append((name, settings))

    from gridnerf.bench import profile_tables, synchronising_calls
    from gridnerf.cli.runs import load_run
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
    result["variants"] = {}
    for name, settings in [("as_run", {})] + variants:
        result["variants"][name] = row = time_views(trainer, n, settings)
        print(f"[{name}] {settings}: {row['ms_per_view']:.2f} ms/view, {row['psnr']:.3f} dB, "
              f"{row['marched_per_ray']:.2f} marched / {row['kept_per_ray']:.2f} kept samples a ray", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


RENDER_KEYS = {"round_samples": int, "mlp_dtype": str, "chunk": int}


def time_views(trainer, n: int, settings: dict) -> dict:
    """gridnerf.bench.time_render of `n` test views with `settings` (RENDER_KEYS) in place of the run's
    (restored after): ms per view, mean PSNR, marched and kept samples a ray."""
    from gridnerf.bench import time_render

    rc, est = trainer.cfg.render, trainer.estimator
    saved = {k: getattr(rc, k) for k in settings}
    try:
        for k, v in settings.items():
            setattr(rc, k, v)
        if est is not None:
            est.round_samples = rc.round_samples
        res = time_render(trainer, "test", "accelerated", n)
        return {"ms_per_view": res["ms_per_view"], "psnr": res["psnr"],
                "marched_per_ray": res.get("marched_per_ray", float("nan")), "kept_per_ray": res["samples_per_ray"]}
    finally:
        for k, v in saved.items():
            setattr(rc, k, v)
        if est is not None:
            est.round_samples = rc.round_samples


if __name__ == "__main__":
    raise SystemExit(main())
