"""Regenerate the README's `gridnerf inspect` screenshots (docs/inspect_*.png) from a lego run.

    # from an existing run (e.g. a GPU run of `gridnerf train --config lego --data path/to/lego_400`):
    python benchmarks/docs_screenshots.py RUN
    # or first train the lego_cpu preset (downscale 4, 96^3 grid, ~5 min on 2 cores) into RUN:
    python benchmarks/docs_screenshots.py RUN --train-cpu path/to/lego_400

The screenshots in docs/ came from that short CPU run (800 steps, 29.0 dB on the 200 test views, 2026-12-25),
the isosurface at inspect's automatic level; a full GPU run gives a cleaner surface.

Both screenshots go through the command line (`gridnerf inspect ... --screenshot`), off-screen, so they
show exactly what a user gets: the occupancy grid's voxels, and the isosurface (in the field's colours)
with the training cameras.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# The short CPU run is the lego_cpu preset (configs/lego_cpu.toml): 100x100 photographs, one 96^3 grid.
CPU_PRESET = "lego_cpu"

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
                    help="isosurface density (default: gridnerf inspect's, from the run's own density)")
    args = ap.parse_args(argv)

    from gridnerf.cli import main as gridnerf

    if args.train_cpu:
        rc = gridnerf(["train", "--config", CPU_PRESET, "--data", args.train_cpu, "--out", args.run, "--no-progress",
                       "--device", "cpu"])
        if rc:
            return rc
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
