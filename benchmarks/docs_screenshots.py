"""Regenerate the README's `gridnerf inspect` screenshots (docs/inspect_*.png) from a lego run.

    # from an existing run (e.g. a GPU run of `gridnerf train --config lego --data ../shared/data/lego_400`):
    python benchmarks/docs_screenshots.py RUN
    # or first train a short CPU run (downscale 4, 96^3 grid, <= 15 min on 2 cores) into RUN:
    python benchmarks/docs_screenshots.py RUN --train-cpu ../shared/data/lego_400

The screenshots in docs/ came from that short CPU run (800 steps, train PSNR ~25 dB) with
--threshold 5; a full GPU run gives a cleaner surface at the default level.

Both screenshots go through the command line (`gridnerf inspect ... --screenshot`), off-screen, so they
show exactly what a user gets: the occupancy grid's voxels, and the isosurface (in the field's colours)
with the training cameras.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# A short CPU run of the lego preset: the photographs at 100x100, one 96^3 grid from the start.
SHORT_CPU = ["--set", "scene.downscale=4", "--set", "field.resolution=96", "--set", "field.initial_resolution=0",
             "--set", "field.upsample_steps=[]", "--set", "render.step_divisions=256",
             "--set", "render.train_step_divisions=128", "--set", "occupancy.resolution=64",
             "--set", "occupancy.warmup_steps=64", "--set", "occupancy.max_samples=65536",
             "--set", "train.steps=800", "--set", "train.batch_rays=2048", "--set", "train.device=cpu",
             "--set", "render.mlp_dtype=float32", "--set", "train.max_seconds=900"]

SHORT_CPU_THRESHOLD = 5.0

SHOTS = [
    ("inspect_occupancy.png", ["--what", "occupancy"]),
    ("inspect_isosurface_cameras.png", ["--what", "isosurface", "--cameras", "--colour", "field"]),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="run directory (trained, or to train with --train-cpu)")
    ap.add_argument("--train-cpu", metavar="DATA", help="first train a short CPU lego run on DATA into RUN")
    ap.add_argument("--out", default=str(REPO / "docs"), help="folder for the PNGs (default: docs/)")
    ap.add_argument("--window-size", default="1024x768", metavar="WxH")
    ap.add_argument("--threshold", type=float,
                    help=f"isosurface density (default: gridnerf inspect's, ln 2 / voxel; with --train-cpu "
                         f"{SHORT_CPU_THRESHOLD:g}: a short run's density is still low)")
    args = ap.parse_args(argv)

    from gridnerf.cli import main as gridnerf

    if args.train_cpu:
        rc = gridnerf(["train", "--config", "lego", "--data", args.train_cpu, "--out", args.run, "--no-progress",
                       *SHORT_CPU])
        if rc:
            return rc
        if args.threshold is None:
            args.threshold = SHORT_CPU_THRESHOLD
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, opts in SHOTS:
        extra = ["--threshold", str(args.threshold)] if args.threshold is not None and "isosurface" in opts else []
        rc = gridnerf(["inspect", args.run, *opts, *extra, "--screenshot", str(out / name),
                       "--window-size", args.window_size])
        if rc:
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
