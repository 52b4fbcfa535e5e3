"""What `gridnerf train --viewer` costs in training throughput (issue 20's budget: <= ~10%).

    python benchmarks/viewer_overhead.py [--steps 2000] [--repeats 3] [--threads 1] [--json OUT.json]

Trains the tiny preset on the CPU three ways, interleaved `--repeats` times: plain; with --viewer and no
browser (the server alone); with --viewer and a headless Chromium tab watching (Debian's chromium, driven by
Playwright: frames are rendered while it trains). Each run's steps/s comes from its train.log ("trained to
step N in S s", the training loop's own clock); the medians are compared. The watched runs also report the
share of the training time that the training thread lent to rendering (the viewer's log line), and every run
the CPU time of its training process (the browser's not included): on a busy shared machine wall-clock
throughput swings by tens of percent between runs, CPU time far less. On a 2-core machine the browser itself
(software WebGL) competes for the cores: the watched runs' steps/s include that.
"""
from __future__ import annotations

import argparse
import json
import re
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def answers(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1.0) as r:
            return r.status == 200
    except OSError:
        return False


def train(out: Path, steps: int, threads: int, viewer: bool, browser=None) -> dict:
    """One tiny CPU run -> {steps_per_s, cpu_s (the training process's user + system time, start-up
    included), frames, lent_percent (the viewer's share of the training time)}."""
    cmd = [sys.executable, "-m", "gridnerf", "train", "--config", "tiny", "--steps", str(steps), "--no-progress",
           "--no-eval", "--device", "cpu", "--threads", str(threads), "--out", str(out)]
    port = free_port()
    if viewer:
        cmd += ["--viewer", "--port", str(port)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    page = None
    if browser is not None:
        end = time.monotonic() + 60
        while proc.poll() is None and not answers(port) and time.monotonic() < end:
            time.sleep(0.05)
        if proc.poll() is None:
            page = browser.new_page(viewport={"width": 640, "height": 480})
            page.goto(f"http://127.0.0.1:{port}")
    _, err = proc.communicate(timeout=3600)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the browser is not our child: not counted
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if page is not None:
        page.close()
    if proc.returncode != 0:
        raise SystemExit(f"training failed: {err[-800:]}")
    log = (out / "train.log").read_text()
    m = re.search(r"trained to step (\d+) in ([\d.]+) s", log)
    lent = re.search(r"viewer: (\d+) frames, (\d+) turns, ([\d.]+) s lent to rendering \(([\d.]+)%", log)
    return {"steps_per_s": int(m.group(1)) / float(m.group(2)), "cpu_s": cpu,
            "frames": int(lent.group(1)) if lent else None, "lent_percent": float(lent.group(4)) if lent else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of every run (default 1)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    rows = {"plain": [], "viewer, no browser": [], "viewer + Chromium tab": []}
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        for r in range(args.repeats):
            for k, (name, viewer, b) in enumerate((("plain", False, None), ("viewer, no browser", True, None),
                                                   ("viewer + Chromium tab", True, browser))):
                res = train(Path(tmp) / f"run{r}-{k}", args.steps, args.threads, viewer, b)
                rows[name].append(res)
                print(f"repeat {r}: {name:24s} {res['steps_per_s']:.1f} steps/s, {res['cpu_s']:.1f} CPU s"
                      + (f", {res['frames']} frames, {res['lent_percent']:.1f}% lent" if res["frames"] is not None
                         else ""), flush=True)
        browser.close()
    base = statistics.median(x["steps_per_s"] for x in rows["plain"])
    base_cpu = statistics.median(x["cpu_s"] for x in rows["plain"])
    summary = {}
    for name, rs in rows.items():
        med = statistics.median(x["steps_per_s"] for x in rs)
        cpu = statistics.median(x["cpu_s"] for x in rs)
        summary[name] = {"median_steps_per_s": med, "cost_percent": 100 * (1 - med / base), "median_cpu_s": cpu,
                         "cpu_cost_percent": 100 * (cpu / base_cpu - 1), "runs": rs}
        print(f"{name:24s} median {med:.1f} steps/s ({100 * (1 - med / base):+.1f}% cost), "
              f"{cpu:.1f} CPU s ({100 * (cpu / base_cpu - 1):+.1f}%)")
    if args.json:
        args.json.write_text(json.dumps({"steps": args.steps, "threads": args.threads, **summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
