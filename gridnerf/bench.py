"""Run time against error — accelerated vs dense rendering, and time-to-PSNR (measured here; the
`gridnerf bench` command is gridnerf.cli.bench).

Protocol (../shared/BENCHMARK_PROTOCOL.md): device synchronised around every timed region, one warm-up
view before rendering is timed, compilation and data loading reported apart from training time.
Time-to-PSNR comes from one run evaluated at each budget (the clock is paused while evaluating).
"""
from __future__ import annotations

import gc
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from .distortion import view_rays
from .files import atomic_write, atomic_write_bytes
from .metrics import psnr
from .reference import render_rays_dense


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    import platform

    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def synchronising_calls(fn, device: torch.device) -> list[str]:
    """Run fn() under CUDA's sync debug mode and return the messages of the host-device syncs it reported
    (nothing to report on the CPU: then fn is not run)."""
    if device.type != "cuda":
        return []
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    # torch also warns that the sync debug mode is a prototype: that notice is not a sync
    return [str(w.message) for w in caught if "prototype feature" not in str(w.message)]


def profile_tables(fn, device: torch.device, rows: int = 30, cpu_rows: int = 20) -> tuple[str, str]:
    """torch.profiler trace of fn() (device synchronised at its end): the top ops by device time (CPU time
    on the CPU) and by self CPU time, as printable tables."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        fn()
        _sync(device)
    sort = "cuda_time_total" if device.type == "cuda" else "cpu_time_total"
    ops = prof.key_averages()
    return ops.table(sort_by=sort, row_limit=rows), ops.table(sort_by="self_cpu_time_total", row_limit=cpu_rows)


@torch.no_grad()
def time_render(trainer, split_name: str = "test", mode: str = "accelerated", max_views: int = 0,
                repeats: int = 1) -> dict:
    """Render a split with the accelerated path or the dense reference; time each view's render (rays,
    march, decode, composite; not its PSNR) after one warm-up view, `repeats` times over the views.

    Returns psnr (mean over views, first repeat), seconds (all timed views: the median repeat), ms_per_view,
    samples_per_ray, rays_per_second, views and repeat_seconds (each repeat's total).
    """
    split = getattr(trainer.scene, split_name)
    n = len(split) if not max_views else min(max_views, len(split))
    cams = split.cameras
    field, dev = trainer.field, trainer.device
    field.eval()

    def render(i):
        if mode == "accelerated":
            img, out = trainer.render_view(split, i)
            return img, out.samples_per_ray
        o, d = view_rays(cams, i, dev, getattr(trainer, "direction_cache", None))
        space = trainer.space  # scene.space: the oracle samples the same space
        out = space.render(lambda o2, d2: render_rays_dense(field, o2, d2, trainer.aabb, trainer.eval_step_size,
                                                            trainer.background, chunk=trainer.cfg.render.chunk,
                                                            space=space.sampling), o, d)
        return out.rgb.reshape(cams.height, cams.width, 3), out.samples_per_ray

    render(0)  # warm-up: kernel loading and allocator growth stay out of the timing
    psnrs, spr, repeat_seconds = [], [], []
    for r in range(max(1, repeats)):
        seconds = 0.0
        for i in range(n):  # each view timed alone: the PSNR and the copy of its target are not rendering
            _sync(dev)
            start = time.perf_counter()
            img, samples = render(i)
            _sync(dev)
            seconds += time.perf_counter() - start
            if r == 0:  # the same field and views: later repeats only time
                psnrs.append(psnr(img, split.images[i].to(dev)))
                spr.append(samples.mean())
        repeat_seconds.append(seconds)
    seconds = sorted(repeat_seconds)[(len(repeat_seconds) - 1) // 2]  # the median (lower of an even count)
    rays = n * cams.width * cams.height
    result = {"psnr": float(torch.stack(psnrs).mean()), "seconds": seconds, "ms_per_view": 1e3 * seconds / n,
              "samples_per_ray": float(torch.stack(spr).mean()), "rays_per_second": rays / seconds, "views": n,
              "repeat_seconds": repeat_seconds, "per_view_psnr": [float(p) for p in psnrs]}
    est = trainer.estimator
    if mode == "accelerated" and est is not None:  # where the samples go, counted on view 0 after the timing
        est.reset_stats()
        render(0)
        stats = est.sample_stats()
        est.reset_stats(enabled=False)
        result.update(marched_per_ray=stats["marched_samples"] / max(1, stats["rays"]),
                      terminated_fraction=stats["terminated_fraction"], box_skipped_fraction=stats["skipped_fraction"])
    return result


@torch.no_grad()
def write_comparisons(trainer, out: Path, views: int = 2, split_name: str = "test") -> list[Path]:
    """out/compare_NNN.png for the first `views` views: ground truth | accelerated render | 4x absolute
    error, side by side and labelled (gridnerf.images.comparison), to see what the PSNR misses (blur,
    floaters, colour)."""
    from .images import comparison, write_png

    split = getattr(trainer.scene, split_name)
    paths = []
    for i in range(min(views, len(split))):
        img, _ = trainer.render_view(split, i)
        paths.append(write_png(out / f"compare_{i:03d}.png", comparison(split.images[i], img)))
    return paths


class PhasePeaks:
    """CUDA peak memory (torch.cuda.max_memory_allocated) by phase, from the clock's start: training (every
    segment so far) and each evaluation apart, so a report can say which one sets the peak. Torch's peak is
    reset at the start (the compile warm-up's second trainer is not counted) and after every reading. On a
    CPU every figure is None."""

    def __init__(self, device: torch.device):
        self.cuda, self.device = device.type == "cuda", device
        self.train = self.overall = 0
        if self.cuda:
            torch.cuda.reset_peak_memory_stats(device)

    def _take(self) -> int:
        peak = int(torch.cuda.max_memory_allocated(self.device))
        torch.cuda.reset_peak_memory_stats(self.device)
        self.overall = max(self.overall, peak)
        return peak

    def end_training(self) -> None:
        if self.cuda:
            self.train = max(self.train, self._take())

    def end_evaluation(self) -> dict:
        """-> {peak_gpu_bytes (all so far), peak_train_gpu_bytes (training so far), peak_eval_gpu_bytes (this
        evaluation)}."""
        if not self.cuda:
            return {"peak_gpu_bytes": None, "peak_train_gpu_bytes": None, "peak_eval_gpu_bytes": None}
        evaluation = self._take()
        return {"peak_gpu_bytes": self.overall, "peak_train_gpu_bytes": self.train, "peak_eval_gpu_bytes": evaluation}


def time_to_psnr(cfg, scene, budgets: list[float], eval_views: int = 0, progress=None, with_ssim: bool = False,
                 on_step=None) -> dict:
    """Train one run and evaluate test PSNR (with_ssim: and SSIM) when its training clock reaches each budget
    (seconds). Each point also holds the training samples/s and rays/s so far (progress.SampleCounter:
    summed on the device each step, read at the budget points). on_step(trainer): after each step."""
    from .progress import SampleCounter
    from .train import Trainer

    trainer = Trainer(cfg, scene)
    # Compile every kernel once before the clock starts (reported apart, as the protocol asks).
    _sync(trainer.device)
    t0 = time.perf_counter()
    warm = Trainer(cfg, scene)
    warm.train(steps=2)
    warm.evaluate("test", max_views=1, with_ssim=False)
    del warm
    _sync(trainer.device)
    compile_seconds = time.perf_counter() - t0
    peaks = PhasePeaks(trainer.device)
    points = []
    samples, rays = SampleCounter(trainer), [0]

    def count(tr, loss):
        samples.step()
        rays[0] += tr.budget.last_rays if tr.budget is not None else cfg.train.batch_rays
        if on_step is not None:
            on_step(tr)

    for budget in budgets:
        remaining = budget - trainer.train_seconds
        if remaining > 0:
            trainer.train(steps=cfg.train.steps, max_seconds=remaining, callback=count)
        if points and trainer.global_step == points[-1]["steps"]:
            # no step since the last point (its schedule ended): the same field, so the same figures, without
            # evaluating the test views again (a 200-view evaluation of NeRF or the dense grid takes minutes)
            points.append({**points[-1], "budget": budget})
            if progress:
                progress(points[-1])
            continue
        seconds = max(trainer.train_seconds, 1e-9)
        train_samples = samples.read()  # a host read, outside the training clock
        peaks.end_training()
        result = trainer.evaluate("test", max_views=eval_views, with_ssim=with_ssim)
        points.append({"budget": budget, "seconds": trainer.train_seconds, "steps": trainer.global_step,
                       "psnr": result.psnr, **({"ssim": result.ssim} if with_ssim else {}),
                       "steps_per_second": trainer.global_step / seconds,
                       "samples_per_second": train_samples / seconds, "rays_per_second": rays[0] / seconds,
                       "samples_per_ray_eval": result.samples_per_ray,
                       **peaks.end_evaluation(),
                       "step_graph": trainer.step_graph.summary() if trainer.step_graph else None})
        if progress:
            progress(points[-1])
    samples.close()
    return {"points": points, "compile_seconds": compile_seconds, "trainer": trainer}


def plot(bench: dict, path: Path) -> None:
    """PSNR against seconds: training curves (time-to-PSNR) and the two renderers' test-set times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {k: v for k, v in bench.get("time_to_psnr", {}).items() if v}
    renders = [name for name in ("dense", "accelerated") if name in bench]
    panels = (["time"] if curves else []) + (["render"] if renders else [])  # only the panels with data
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False)
    axes = dict(zip(panels, axes[0]))
    if "time" in axes:
        for name, curve in curves.items():
            axes["time"].plot([p["seconds"] for p in curve], [p["psnr"] for p in curve], "o-", label=name)
        axes["time"].set(xlabel="training seconds", ylabel="test PSNR (dB)", title="time to PSNR")
    if "render" in axes:
        for name in renders:
            axes["render"].plot(bench[name]["seconds"], bench[name]["psnr"], "o", markersize=9, label=name)
        axes["render"].set(xscale="log", xlabel="render seconds (test views)", ylabel="PSNR (dB)", title="render")
    for ax in axes.values():
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"gridnerf bench — {bench.get('card', '')}")
    fig.tight_layout()
    atomic_write(Path(path), lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def _train_curve(name, cfg, scene, budgets, eval_views, bench, save, log):
    """Time-to-PSNR of one variant into bench["time_to_psnr"][name], saved at every budget point (a run
    cut off keeps the points it reached); returns its trainer."""
    curve = bench.setdefault("time_to_psnr", {})[name] = []

    def point(p):
        curve.append(p)
        save()
        log(f"  {name}: {p}")

    res = time_to_psnr(cfg, scene, budgets, eval_views, progress=point)
    bench["time_to_psnr"][name] = res["points"]
    bench[f"compile_seconds_{name}"] = res["compile_seconds"]
    save()
    return res["trainer"]


def run_bench(cfg, scene, out: Path, budgets: list[float], compare_dense: bool, render_views: int,
              eval_views: int, trainer=None, log=print, dense_views: int | None = None,
              compare_views: int = 2, no_skip_cfg=None, repeats: int = 1, render_dense: bool = False) -> dict:
    """The whole benchmark; writes out/bench.json (after every stage, so a cut-off run keeps what it
    measured), out/bench.png and out/compare_NNN.png (write_comparisons), and returns the dict.
    compare_dense: render with the dense reference too and train a run without skipping; render_dense: only
    the dense render. no_skip_cfg: the config of the run without skipping (default: cfg with the occupancy
    grid off). repeats: timed passes over the rendered views (the median pass is reported)."""
    out.mkdir(parents=True, exist_ok=True)
    bench = {"date": time.strftime("%Y-%m-%d %H:%M"), "scene": scene.name}

    def save():
        atomic_write_bytes(out / "bench.json", (json.dumps(bench, indent=2) + "\n").encode("utf-8"))

    pending = []  # variants trained after the renders: a run cut off by a time limit keeps those first
    if trainer is None:
        log(f"bench: training (skipping) for budgets {budgets} s")
        trainer = _train_curve("skipping", cfg, scene, budgets, eval_views, bench, save, log)
        if cfg.occupancy.enabled and compare_dense:
            if no_skip_cfg is None:
                no_skip_cfg = replace(cfg, occupancy=replace(cfg.occupancy, enabled=False))
            pending.append(("no_skipping", no_skip_cfg))
            from .configfile import config_diff

            bench["config_no_skipping"] = config_diff(cfg, no_skip_cfg)  # what the run without skipping changed
    bench["device"] = str(trainer.device)
    bench["card"] = device_name(trainer.device)
    bench["steps"] = trainer.global_step
    bench["train_seconds"] = trainer.train_seconds
    log("bench: rendering test views (accelerated)")
    bench["accelerated"] = time_render(trainer, "test", "accelerated", render_views, repeats)
    write_comparisons(trainer, out, compare_views)
    save()
    if trainer.estimator is not None and hasattr(trainer.estimator, "occupied_fraction"):
        bench["occupied_fraction"] = float(trainer.estimator.occupied_fraction())
    if compare_dense or render_dense:
        log("bench: rendering test views (dense reference)")
        bench["dense"] = time_render(trainer, "test", "dense", render_views if dense_views is None else dense_views,
                                     repeats)
        acc, dense = bench["accelerated"], bench["dense"]
        bench["speedup"] = dense["ms_per_view"] / acc["ms_per_view"]
        k = dense["views"]  # PSNR loss on the views both renderers drew
        bench["psnr_loss"] = (sum(dense["per_view_psnr"][:k]) - sum(acc["per_view_psnr"][:k])) / k
        bench["skipped_fraction"] = 1.0 - acc["samples_per_ray"] / max(dense["samples_per_ray"], 1e-9)
    save()
    del trainer  # free the first run's memory before the other variants train; its numbers are in `bench`
    gc.collect()  # its GPU memory, before the next run allocates (any reference cycle included)
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    for name, vcfg in pending:
        log(f"bench: training ({name}) for budgets {budgets} s")
        _train_curve(name, vcfg, scene, budgets, eval_views, bench, save, log)
    plot(bench, out / "bench.png")
    return bench
