"""`gridnerf eval` (PSNR / SSIM of a run on a split -> RUN/metrics*.json) and `gridnerf render` (a split's
views or an orbit -> RUN/renders/*.png [+ mp4])."""
from __future__ import annotations

import math
from pathlib import Path

from ..errors import ConfigError, GridNerfError
from .runs import device_label, load_run, write_video


def register(sub, common) -> None:
    p = sub.add_parser("eval", parents=[common], help="PSNR / SSIM of a run on a split -> RUN/metrics.json")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--max-views", type=int, default=0, metavar="N", help="first N views only (0 = all)")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render", parents=[common], help="render views of a run -> RUN/renders/*.png [+ mp4]")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--orbit", action="store_true", help="an orbit around the scene instead of a split")
    p.add_argument("--frames", type=int, metavar="N", help="orbit frames (default 60)")
    p.add_argument("--elevation", type=float, metavar="DEG", help="orbit elevation (default: the cameras')")
    p.add_argument("--video", metavar="OUT.mp4", help="also write an mp4 (orbit default: RUN/renders/orbit.mp4)")
    p.add_argument("--fps", type=int, default=24)
    p.add_argument("--max-views", type=int, default=0, metavar="N", help="first N views only (0 = all)")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_render)


def _metrics(trainer, result, split: str) -> dict:
    est = getattr(trainer, "estimator", None)
    occ = 1.0
    if est is not None and hasattr(est, "occupied_fraction"):
        occ = float(est.occupied_fraction())
    return {
        "psnr": result.psnr,
        "ssim": result.ssim,
        "per_view": result.per_view,
        "steps": int(trainer.global_step),
        "train_seconds": float(trainer.train_seconds),
        "device": device_label(trainer.device),
        "samples_per_ray": result.samples_per_ray,
        "occupied_fraction": occ,
        "split": split,
        "n_views": len(result.per_view),
        "eval_seconds": result.seconds,
        "grid_resolution": list(trainer.field.resolution),
    }


def evaluate_split(trainer, run, split: str = "test", max_views: int = 0) -> dict:
    """Score `split` (first max_views views; 0 = all) and write RUN/metrics.json (metrics_SPLIT.json for
    other splits); returns the metrics."""
    scene_split = getattr(trainer.scene, split, None)
    if scene_split is None or len(scene_split) == 0:
        raise GridNerfError(f"{trainer.cfg.scene.source}: the scene has no '{split}' split")
    result = trainer.evaluate(split, max_views=max_views)
    metrics = _metrics(trainer, result, split)
    run.write_json("metrics.json" if split == "test" else f"metrics_{split}.json", metrics)
    return metrics


def cmd_eval(args) -> int:
    from ..rundir import RunDir

    run = RunDir(args.run)
    trainer = load_run(run, args.device, training_views=args.split == "train")
    m = evaluate_split(trainer, run, args.split, args.max_views)
    for v in m["per_view"]:
        print(f"{v['view']}: PSNR {v['psnr']:.2f} dB, SSIM {v['ssim']:.4f}")
    name = "metrics.json" if args.split == "test" else f"metrics_{args.split}.json"
    print(f"{args.split}: mean PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} over {m['n_views']} views "
          f"(step {m['steps']}) -> {run.path / name}")
    return 0


def orbit_cameras(split, aabb, frames: int, elevation_deg: float | None = None):
    """Cameras on a circle around the box centre (+Z up): radius and elevation of the split's cameras."""
    import torch

    from ..data.types import Cameras
    from ..scenes.analytic import look_at

    cams = split.cameras
    centre = (0.5 * (aabb[0] + aabb[1])).double().cpu()
    pos = cams.c2w[:, :3, 3].double().cpu() - centre
    radius = float(pos.norm(dim=-1).mean())
    if elevation_deg is None:
        elev = float(torch.asin((pos[:, 2] / pos.norm(dim=-1)).clamp(-1, 1)).mean())
        elev = min(max(elev, math.radians(10.0)), math.radians(60.0))
    else:
        elev = math.radians(elevation_deg)
    az = torch.arange(frames, dtype=torch.float64) * (2 * math.pi / frames)
    p = torch.stack([radius * math.cos(elev) * torch.cos(az), radius * math.cos(elev) * torch.sin(az),
                     torch.full_like(az, radius * math.sin(elev))], -1)
    c2w = look_at(p)
    c2w[:, :3, 3] += centre
    intr = cams.intrinsics[:1].repeat(frames, 1)
    return Cameras(c2w.float(), intr, cams.width, cams.height)


def cmd_render(args) -> int:
    import imageio.v3 as iio
    import numpy as np

    from ..data.types import Split
    from ..files import atomic_write_bytes
    from ..rundir import RunDir

    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, not {args.frames}")
    if args.fps < 1:
        raise ConfigError(f"--fps must be >= 1, not {args.fps}")
    if args.video and Path(args.video).suffix.lower() not in (".mp4", ".mov", ".mkv"):
        raise ConfigError(f"--video {args.video}: expected an .mp4 file")
    run = RunDir(args.run)
    trainer = load_run(run, args.device, training_views=args.split == "train" and not args.orbit)
    if args.orbit:
        base = trainer.scene.test if len(trainer.scene.test) else trainer.scene.train
        cams = orbit_cameras(base, trainer.aabb, args.frames or 60, args.elevation)
        import torch

        split = Split(torch.zeros(len(cams), 0, 0, 3), cams, [f"orbit_{i:03d}" for i in range(len(cams))])
        prefix = "orbit"
    else:
        split = getattr(trainer.scene, args.split, None)
        if split is None or len(split) == 0:
            raise GridNerfError(f"{trainer.cfg.scene.source}: the scene has no '{args.split}' split")
        prefix = args.split
    n = len(split) if not args.max_views else min(args.max_views, len(split))
    run.renders.mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(n):
        img, _ = trainer.render_view(split, i)
        u8 = (img.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        frames.append(u8)
        atomic_write_bytes(run.renders / f"{prefix}_{i:03d}.png", iio.imwrite("<bytes>", u8, extension=".png"))
    video = Path(args.video) if args.video else (run.renders / "orbit.mp4" if args.orbit else None)
    if video is not None:
        write_video(video, frames, args.fps, frames_dir=run.renders)
    print(f"rendered {n} {prefix} views -> {run.renders}" + (f", video {video}" if video else ""))
    return 0
