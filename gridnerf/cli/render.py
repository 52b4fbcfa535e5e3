"""`gridnerf eval` (PSNR / SSIM of a run on a split -> RUN/metrics*.json) and `gridnerf render` (a split's
views -> RUN/renders/SPLIT_NNN[_depth|_opacity].png, or an orbit -> RUN/renders/orbit/ + orbit.mp4); both
can write ground truth | prediction | error images (--compare -> RUN/renders/compare/)."""
from __future__ import annotations

import math
from pathlib import Path

from ..errors import ConfigError, GridNerfError
from .report import created, hold
from .runs import check_finite, device_label, finite_float, load_run, write_video


def register(sub, common) -> None:
    p = sub.add_parser("eval", parents=[common], help="PSNR / SSIM of a run on a split -> RUN/metrics.json")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--max-views", type=int, default=0, metavar="N", help="first N views only (0 = all)")
    p.add_argument("--compare", action="store_true",
                   help="also write ground truth | prediction | error images -> RUN/renders/compare/")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render", parents=[common], help="render views of a run -> RUN/renders/*.png [+ mp4]")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--split", default="test", choices=("test", "train", "val"))
    p.add_argument("--orbit", action="store_true", help="an orbit around the scene instead of a split")
    p.add_argument("--path", metavar="CAMERA_PATH.json",
                   help="the cameras of a nerfstudio camera_path.json (the viewer's 'Save camera path') instead "
                        "of a split -> RUN/renders/path/ (a --video runs at the file's fps)")
    p.add_argument("--frames", type=int, metavar="N", help="orbit frames (default 60)")
    p.add_argument("--elevation", type=finite_float, metavar="DEG", help="orbit elevation (default: the cameras')")
    p.add_argument("--video", metavar="OUT.mp4", help="also write an mp4 (orbit default: RUN/renders/orbit.mp4)")
    p.add_argument("--fps", type=int, default=24)
    p.add_argument("--max-views", type=int, default=0, metavar="N", help="first N views only (0 = all)")
    p.add_argument("--output", default="rgb", metavar="KINDS",
                   help="comma-separated: rgb, depth (colour-mapped, with a legend), opacity (default: rgb)")
    p.add_argument("--compare", action="store_true",
                   help="also write ground truth | prediction | error images -> RUN/renders/compare/")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--downscale", type=float, metavar="F", help="render at 1/F of the cameras' size (2 = half)")
    size.add_argument("--resolution", metavar="WxH|W", help="render at this size (W alone keeps the aspect)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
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
        "views_total": len(getattr(trainer.scene, split)),
        "eval_seconds": result.seconds,
        "grid_resolution": list(trainer.field.resolution),
    }


def evaluate_split(trainer, run, split: str = "test", max_views: int = 0, progress: bool = False,
                   compare: bool = False) -> dict:
    """Score `split` (first max_views views; 0 = all; a progress bar on stderr with `progress`) and write
    RUN/metrics.json (metrics_SPLIT.json for other splits); `compare` also writes each view's
    ground truth | prediction | error image to RUN/renders/compare/SPLIT_NNN.png. Returns the metrics."""
    from ..images import comparison, write_png
    from .runs import view_bar

    scene_split = getattr(trainer.scene, split, None)
    if scene_split is None or len(scene_split) == 0:
        raise GridNerfError(f"{trainer.cfg.scene.source}: the scene has no '{split}' split")
    n = len(scene_split) if not max_views else min(max_views, len(scene_split))
    folder = run.renders / "compare"
    if compare:
        folder.mkdir(parents=True, exist_ok=True)
    bar = view_bar(n, f"eval {split}", progress)

    def on_view(i, img, target, out):
        if compare:
            write_png(folder / f"{split}_{i:03d}.png", comparison(target, img))
        bar.update(1)

    try:
        result = trainer.evaluate(split, max_views=max_views, on_view=on_view)
    finally:
        bar.close()
    for v in result.per_view:  # NaN is never a score: nothing is written
        check_finite(f"{run.path}: {split} view {v['view']}", {"PSNR": v["psnr"], "SSIM": v["ssim"]})
    metrics = _metrics(trainer, result, split)
    run.write_json("metrics.json" if split == "test" else f"metrics_{split}.json", metrics)
    return metrics


def skipped_evaluation(trainer, run, split: str = "test") -> dict:
    """`train --no-eval`: RUN/metrics.json saying that no view was scored (psnr and ssim null)."""
    est = getattr(trainer, "estimator", None)
    metrics = {"psnr": None, "ssim": None, "per_view": [], "steps": int(trainer.global_step),
               "train_seconds": float(trainer.train_seconds), "device": device_label(trainer.device),
               "split": split, "n_views": 0, "views_total": len(getattr(trainer.scene, split)),
               "occupied_fraction": float(est.occupied_fraction()) if hasattr(est, "occupied_fraction") else 1.0,
               "grid_resolution": list(trainer.field.resolution)}
    run.write_json("metrics.json" if split == "test" else f"metrics_{split}.json", metrics)
    return metrics


def cmd_eval(args) -> int:
    from ..rundir import RunDir

    if args.max_views < 0:
        raise ConfigError(f"--max-views must be >= 0 (0 = all), not {args.max_views}")
    run = RunDir(args.run)
    trainer = load_run(run, args.device, training_views=args.split == "train",
                       allow_non_finite=getattr(args, "allow_non_finite", False))
    if args.compare:  # writes RUN/renders/compare: one writer of RUN/renders at a time
        created().mkdir(run.renders)
        hold(run.lock_renders())
    m = evaluate_split(trainer, run, args.split, args.max_views, progress=not args.no_progress, compare=args.compare)
    for v in m["per_view"]:
        print(f"{v['view']}: PSNR {v['psnr']:.2f} dB, SSIM {v['ssim']:.4f}")
    name = "metrics.json" if args.split == "test" else f"metrics_{args.split}.json"
    print(f"{args.split}: mean PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} over {m['n_views']} views "
          f"(step {m['steps']}) -> {run.path / name}" + (f", {run.renders / 'compare'}" if args.compare else ""))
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


OUTPUTS = ("rgb", "depth", "opacity")


def parse_outputs(text: str) -> list[str]:
    """--output rgb,depth,opacity -> the kinds named, in that order, each once."""
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in OUTPUTS]
    if bad or not kinds:
        raise ConfigError(f"--output {text!r}: expected a comma-separated list of {', '.join(OUTPUTS)}")
    return list(dict.fromkeys(kinds))


def render_size(cams, downscale: float | None, resolution: str | None) -> tuple[int, int]:
    """(width, height) to render cameras at: theirs, 1/downscale of it, or --resolution WxH | W."""
    w, h = cams.width, cams.height
    if downscale is not None:
        if not math.isfinite(downscale) or downscale <= 0:
            raise ConfigError(f"--downscale must be > 0, not {downscale}")
        return max(1, round(w / downscale)), max(1, round(h / downscale))
    if resolution is not None:
        try:
            parts = [int(v) for v in resolution.lower().split("x")]
        except ValueError:
            parts = []
        if len(parts) == 1:
            parts.append(round(parts[0] * h / w))
        if len(parts) != 2 or min(parts) < 1 or max(parts) > 16384:
            raise ConfigError(f"--resolution {resolution!r}: expected WIDTHxHEIGHT or WIDTH, e.g. 800x800")
        return parts[0], parts[1]
    return w, h


def resized_split(split, width: int, height: int):
    """The split seen by the same cameras at width x height (intrinsics scaled; images resampled)."""
    import torch

    from ..data.types import Cameras, Split

    cams = split.cameras
    if (width, height) == (cams.width, cams.height):
        return split
    sx, sy = width / cams.width, height / cams.height
    intr = cams.intrinsics * torch.tensor([sx, sy, sx, sy], dtype=cams.intrinsics.dtype)
    images = split.images
    if images.numel():
        images = torch.nn.functional.interpolate(images.permute(0, 3, 1, 2), size=(height, width), mode="bilinear",
                                                 antialias=True, align_corners=False).permute(0, 2, 3, 1)
    return Split(images, Cameras(cams.c2w, intr, width, height, cams.distortion, cams.distortion_coeffs), split.names)


def cmd_render(args) -> int:
    from ..data.types import Split
    from ..images import comparison, depth_image, depth_range, opacity_image, to_u8, write_png
    from ..resources import check_frame_count, check_frames
    from ..rundir import RunDir
    from .runs import view_bar

    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames must be >= 1, not {args.frames}")
    if args.fps < 1:
        raise ConfigError(f"--fps must be >= 1, not {args.fps}")
    if args.max_views < 0:
        raise ConfigError(f"--max-views must be >= 0 (0 = all), not {args.max_views}")
    if args.video and Path(args.video).suffix.lower() not in (".mp4", ".mov", ".mkv"):
        raise ConfigError(f"--video {args.video}: expected an .mp4 file")
    if args.compare and args.orbit:
        raise ConfigError("--compare needs ground truth: a split's views, not --orbit")
    if args.path and (args.orbit or args.compare):
        raise ConfigError("--path renders a camera path: not with --orbit or --compare")
    if args.frames is not None:
        check_frame_count("--frames", args.frames)
    kinds = parse_outputs(args.output)
    run = RunDir(args.run)
    trainer = load_run(run, args.device, training_views=args.split == "train" and not args.orbit,
                       allow_non_finite=getattr(args, "allow_non_finite", False))
    if args.path:  # the viewer's camera convention (gridnerf.viewer.camera)
        from ..viewer.camera import camera_path_split

        split, args.fps = camera_path_split(args.path)
        prefix, folder = "path", run.renders / "path"
    elif args.orbit:
        base = trainer.scene.test if len(trainer.scene.test) else trainer.scene.train
        cams = orbit_cameras(base, trainer.space.world_aabb, args.frames or 60, args.elevation)
        import torch

        split = Split(torch.zeros(len(cams), 0, 0, 3), cams, [f"orbit_{i:03d}" for i in range(len(cams))])
        prefix, folder = "orbit", run.renders / "orbit"  # frames in their own folder, not among a split's views
    else:
        split = getattr(trainer.scene, args.split, None)
        if split is None or len(split) == 0:
            raise GridNerfError(f"{trainer.cfg.scene.source}: the scene has no '{args.split}' split")
        prefix, folder = args.split, run.renders
    split = resized_split(split, *render_size(split.cameras, args.downscale, args.resolution))
    n = len(split) if not args.max_views else min(args.max_views, len(split))
    video = Path(args.video) if args.video else (run.renders / "orbit.mp4" if args.orbit else None)
    if video is not None:  # its frames are kept in memory for the mp4
        check_frames("--frames" if args.orbit else "--max-views", n, split.cameras.width, split.cameras.height)
    made = created()  # removed again if this command fails
    made.mkdir(run.renders)
    hold(run.lock_renders())  # one writer of RUN/renders at a time
    made.mkdir(folder)
    if args.compare:
        made.mkdir(run.renders / "compare")
    frames, span = [], None
    bar = view_bar(n, f"render {prefix}", not args.no_progress)
    try:
        for i in range(n):
            img, out = trainer.render_view(split, i)
            check_finite(f"{run.path}: {prefix} view {i}", {"the rendered image": img})
            hw = img.shape[:2]
            images = {}
            if "rgb" in kinds:
                images[""] = to_u8(img)
            if "depth" in kinds:
                depth, opacity = out.depth.reshape(hw), out.opacity.reshape(hw)
                span = span or depth_range(depth, opacity)  # the first view's: one colour scale for every view
                images["_depth"] = depth_image(depth, opacity, *span)
            if "opacity" in kinds:
                images["_opacity"] = opacity_image(out.opacity.reshape(hw))
            for suffix, u8 in images.items():
                write_png(made.file(folder / f"{prefix}_{i:03d}{suffix}.png"), u8)
            if args.compare:
                write_png(made.file(run.renders / "compare" / f"{prefix}_{i:03d}.png"), comparison(split.images[i], img))
            if video is not None:
                frames.append(next(iter(images.values())))
            bar.update(1)
    finally:
        bar.close()
    made.keep()  # the views are written: a failing mp4 below leaves them (its message points to them)
    if video is not None:
        write_video(video, frames, args.fps, frames_dir=folder)
    size = f"{split.cameras.width}x{split.cameras.height}"
    print(f"rendered {n} {prefix} views ({size}, {'+'.join(kinds)}) -> {folder}"
          + (f", comparisons {run.renders / 'compare'}" if args.compare else "") + (f", video {video}" if video else ""))
    return 0
