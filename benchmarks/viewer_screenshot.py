"""The README's viewer screenshot (docs/viewer.png): a run served by `gridnerf view`'s Viewer on 127.0.0.1,
opened in headless Chromium (Debian's chromium, driven by Playwright), shot once the full frame is shown.

    python benchmarks/viewer_screenshot.py RUN [--out docs/viewer.png] [--size 960x600] [--max-pixels 480]
    # docs/viewer.png came from `gridnerf train --config demo --out RUN` (the built-in spheres, CPU)

The browser's camera goes to test camera 0 (not a training one: its frustum would fill the middle), pulled
back along its axis (--back, x its distance to the scene centre) so that the frusta and the scene box
show, and stays still for the full frame.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "viewer.png")
    ap.add_argument("--size", default="960x600", help="browser viewport WxH")
    ap.add_argument("--max-pixels", type=int, default=480, help="the frame's longer side")
    ap.add_argument("--back", type=float, default=0.6, help="pull the camera back by this x its distance")
    ap.add_argument("--occupancy", action="store_true", help="also show the occupied cells")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir
    from gridnerf.viewer import open_viewer
    from gridnerf.viewer.camera import fov_from_focal

    trainer = load_run(RunDir(args.run), "cpu", training_views=True)
    viewer = open_viewer(trainer, None, port=7007)
    w, h = (int(v) for v in args.size.lower().split("x"))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=shutil.which("chromium") or "/usr/bin/chromium",
                                        args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": w, "height": h})
            page.goto(viewer.url)
            end = time.monotonic() + 120
            while not viewer.clients and time.monotonic() < end:
                time.sleep(0.1)
            cv = next(iter(viewer.clients.values()))
            cv.max_side.value = args.max_pixels
            cams = trainer.scene.test.cameras
            c2w = cams.c2w[0].double().numpy()
            c2w[:3, 3] += args.back * np.linalg.norm(c2w[:3, 3] - viewer.centre) * c2w[:3, 2]  # along +Z: back
            cv.move_to(c2w, fov_from_focal(float(cams.intrinsics[0, 1]), cams.height), viewer.centre)
            if args.occupancy:
                cv.show_occupancy.value = True
            while time.monotonic() < end and not (cv.frame is not None and cv.shown == (cv.version, True)
                                                  and max(cv.frame.shape[:2]) == min(args.max_pixels, max(w, h))):
                time.sleep(0.1)
            for close in page.locator("button.mantine-Notification-closeButton").all():
                close.click()  # the "software WebGL" notice
            time.sleep(1.5)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        viewer.close()
    print(f"{args.out}: {w}x{h}, frame {cv.frame.shape[1]}x{cv.frame.shape[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
