"""Relightable training on a procedural multi-light scene: train under lights A, evaluate under unseen
lights B against the ground truth (gridnerf/scenes/relightable.py, gridnerf/relight/).

    python benchmarks/bench_relightable.py                              # CPU-sized defaults
    python benchmarks/bench_relightable.py --steps 3000 --device cuda --out bench_relightable.json

Writes a JSON with PSNR / SSIM under lights A (train views and test views) and under the held-out
lights B (test views), each with V from the visibility head, from the march and with V = 1 (no
shadows, a baseline), plus the albedo PSNR, head accuracy, timings, device and the configuration.
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def main(argv=None):
    from gridnerf.configfile import parse_field_override
    from gridnerf.errors import ConfigError
    from gridnerf.relight import RelightTrainConfig

    defaults = RelightTrainConfig()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="tabletop")
    ap.add_argument("--image", type=int, default=64, help="image size (pixels)")
    ap.add_argument("--n-train", type=int, default=24)
    ap.add_argument("--n-test", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--out", default="bench_relightable.json")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a RelightTrainConfig field (repeatable), e.g. --set steps=2000")
    for name in ("steps", "hull_steps", "batch_rays", "resolution", "distill_steps"):
        ap.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name))
    ap.add_argument("--geometry", default=defaults.geometry, choices=("sdf", "density"))
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    from gridnerf.scenes.relightable import make_relightable_scene
    from gridnerf.relight import train_relightable
    from gridnerf.train import resolve_device

    dev = resolve_device(args.device)

    kw = {k: getattr(args, k) for k in ("steps", "hull_steps", "batch_rays", "resolution", "distill_steps",
                                        "geometry")}
    for item in args.set:
        try:
            key, value = parse_field_override(item, RelightTrainConfig)
        except ConfigError as err:
            ap.error(str(err))
        kw[key] = value
    cfg = RelightTrainConfig(**kw)

    t0 = time.perf_counter()
    scene = make_relightable_scene(args.scene, resolution=args.image, n_train=args.n_train, n_test=args.n_test,
                                   seed=args.seed, device=dev)
    gt_seconds = time.perf_counter() - t0
    res = train_relightable(scene, cfg, device=dev)
    m = res["metrics"]
    summary = {
        "scene": args.scene, "image": args.image, "n_train": args.n_train, "n_test": args.n_test,
        "lights_a": len(scene.lights_a), "lights_b": len(scene.lights_b),
        "psnr_b_head": m["test_b"]["head"]["psnr"], "ssim_b_head": m["test_b"]["head"]["ssim"],
        "psnr_b_march": m["test_b"]["march"]["psnr"], "ssim_b_march": m["test_b"]["march"]["ssim"],
        "psnr_b_no_shadow": m["test_b"]["none"]["psnr"],
        "psnr_a_train_head": m["train_a"]["head"]["psnr"], "ssim_a_train_head": m["train_a"]["head"]["ssim"],
        "psnr_a_train_march": m["train_a"]["march"]["psnr"],
        "psnr_a_test_march": m["test_a"]["march"]["psnr"],
    }
    out = {
        "summary": summary,
        "metrics": m,
        "albedo_psnr": res["albedo_psnr"],
        "head_mean_abs_v": res["head_mean_abs_v"],
        "gt_seconds": gt_seconds,
        "train_seconds": res["train_seconds"],
        "hull_seconds": res["hull_seconds"],
        "distill_seconds": res["distill_seconds"],
        "eval_seconds": res["eval_seconds"],
        "total_seconds": time.perf_counter() - t0,
        "steps": res["steps"],
        "device": res["device"],
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else _cpu_name(),
        "threads": args.threads,
        "config": res["config"],
        "log": res["log"],
    }
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({**summary, "train_seconds": round(res["train_seconds"], 1),
                      "total_seconds": round(out["total_seconds"], 1), "device": res["device"]}))


if __name__ == "__main__":
    main()
