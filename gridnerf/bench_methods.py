"""`gridnerf bench --methods a,b,...`: every named method trained on the same data, budgets and evaluation
views in one call -> DIR/bench.json (per method: time-to-PSNR and SSIM at each budget, training samples/s,
render ms a view, peak memory) and DIR/report.html (gridnerf.bench_report).

Each method is the bench's one base config (preset, --data/--scene, --set) with its own keys on top, then
its `--method-set METHOD:KEY=VALUE` overrides:
  grid           the hybrid grid with occupancy skipping (method.name = grid, occupancy.enabled = true)
  grid-dense     the same grid without skipping (occupancy.enabled = false; --no-skip-set applies here too)
  grid-multires  the grid on the multiresolution hash encoding (field.encoding = multires), with skipping
  nerf           the keys configs/nerf.toml itself sets (not its parent's, not [scene]): [method], no
                 occupancy grid, the paper's learning rate, batch and schedule
Peak memory: torch.cuda.max_memory_allocated from the first training step to the end of rendering (CUDA);
on the CPU the largest resident set size of the process sampled after every step and view (data included).
"""
from __future__ import annotations

import gc
import json
import os
import subprocess
import time
from pathlib import Path

import torch

from .bench import device_name, time_render, time_to_psnr
from .configfile import config_diff, find_preset, resolve_config, tomllib, valid_keys
from .errors import ConfigError
from .files import atomic_write_bytes
from .train import resolve_device

GRID = ("method.name=grid",)
METHODS: dict[str, tuple[str, ...]] = {
    "grid": GRID + ("occupancy.enabled=true",),
    "grid-dense": GRID + ("occupancy.enabled=false",),
    "grid-multires": GRID + ("occupancy.enabled=true", "field.encoding=multires", "field.initial_resolution=0",
                             "field.upsample_steps=[]", "train.tv_weight=0"),
    "nerf": (),  # + preset_keys("nerf")
}
PRESETS = {"nerf": "nerf"}  # methods whose keys come from a preset file's own tables


def preset_keys(name: str) -> dict:
    """The tables a preset file itself sets, without `parent` and [scene] (the bench's data stays)."""
    with open(find_preset(name), "rb") as f:
        raw = tomllib.load(f)
    return {k: v for k, v in raw.items() if k not in ("parent", "scene") and isinstance(v, dict)}


def parse_methods(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in METHODS]
    if not names or bad:
        raise ConfigError(f"--methods {text!r}: expected names from {', '.join(METHODS)} separated by commas")
    if len(set(names)) != len(names):
        raise ConfigError(f"--methods {text!r}: a method is named twice")
    if "grid-multires" in names and "field.encoding" not in valid_keys():
        raise ConfigError("--methods grid-multires: this gridnerf has no field.encoding")
    return names


def parse_method_sets(items: list[str], names: list[str]) -> dict[str, list[str]]:
    """['METHOD:KEY=VALUE', ...] -> {method: ['KEY=VALUE', ...]} (a method not benched is an error)."""
    out: dict[str, list[str]] = {n: [] for n in names}
    for item in items:
        method, sep, rest = item.partition(":")
        if not sep or method not in out:
            raise ConfigError(f"--method-set {item!r}: expected METHOD:KEY=VALUE with METHOD one of {', '.join(names)}")
        out[method].append(rest)
    return out


def method_configs(spec, sets: list[str], extra: dict, names: list[str], method_sets: dict[str, list[str]],
                   no_skip_sets: list[str] = ()) -> tuple[dict, object]:
    """({method: Config}, the base Config): the base is spec + extra + sets; each method adds its keys and
    overrides; the data ([scene]) must stay the base's."""
    base = resolve_config(spec, sets, extra)
    out = {}
    for name in names:
        raw = dict(extra or {})
        if name in PRESETS:
            raw.update(preset_keys(PRESETS[name]))
        own = list(METHODS[name]) + (list(no_skip_sets) if name == "grid-dense" else []) + method_sets.get(name, [])
        try:
            cfg = resolve_config(spec, list(sets) + own, raw)
        except ConfigError as e:
            raise ConfigError(f"--methods {name}: {e}") from None
        if cfg.scene != base.scene:
            raise ConfigError(f"--methods {name}: a method may not change [scene] (every method sees the same data)")
        out[name] = cfg
    return out, base


def source_commit() -> str:
    """The checkout's short commit, '+dirty' when tracked files differ from it; outside git (an installed
    copy, a source snapshot on a GPU machine) $GRIDNERF_COMMIT when set, else 'unknown'."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=30, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return os.environ.get("GRIDNERF_COMMIT", "").strip() or "unknown"
    return head + ("+dirty" if dirty else "")


def rss_bytes() -> int:
    """The process's resident set size now (Linux /proc), else its peak so far (getrusage)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class MemoryPeak:
    """Peak memory of one method: sample() after each step and view; the first sample on CUDA resets torch's
    peak (the warm-up run is not counted), read() -> (bytes, what was measured)."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.device, self.started, self.peak = device, False, 0

    def sample(self, *_):
        if self.cuda:
            if not self.started:
                torch.cuda.reset_peak_memory_stats(self.device)
        else:
            self.peak = max(self.peak, rss_bytes())
        self.started = True

    def read(self) -> tuple[int, str]:
        if self.cuda:
            return int(torch.cuda.max_memory_allocated(self.device)), "torch.cuda.max_memory_allocated"
        return self.peak, "process RSS (sampled)"


def equal_psnr(bench: dict, reference: str = "nerf") -> dict | None:
    """Where each other method first reaches the reference's final PSNR: {reference, psnr, seconds,
    methods: {name: seconds of its first budget point at or above, or None}}; None without the reference."""
    methods = bench["methods"]
    if reference not in methods or len(methods) < 2:
        return None
    last = methods[reference]["curve"][-1]
    reach = {name: next((p["seconds"] for p in m["curve"] if p["psnr"] >= last["psnr"]), None)
             for name, m in methods.items() if name != reference}
    return {"reference": reference, "psnr": last["psnr"], "seconds": last["seconds"], "methods": reach}


def save_views(images: dict, path: Path) -> None:
    """The report's test views {names, gt: [H, W, 3], methods: {name: [[H, W, 3], ...]}} as float16 arrays in
    one .npz (keys gt/I and NAME/I), so `gridnerf bench --merge` can rebuild a report from several bench folders."""
    import io

    import numpy as np

    arrays = {"names": np.array(images["names"])}
    arrays.update({f"gt/{i}": np.asarray(g, np.float16) for i, g in enumerate(images["gt"])})
    for name, views in images["methods"].items():
        arrays.update({f"{name}/{i}": np.asarray(v, np.float16) for i, v in enumerate(views)})
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_views(path: Path) -> dict:
    """save_views' file -> the images dict (float32 arrays)."""
    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        names = [str(n) for n in z["names"]]
        images = {"names": names, "gt": [z[f"gt/{i}"].astype(np.float32) for i in range(len(names))], "methods": {}}
        for key in z.files:
            name, _, i = key.rpartition("/")
            if name and name != "gt":
                images["methods"].setdefault(name, {})[int(i)] = z[key].astype(np.float32)
    images["methods"] = {n: [v[i] for i in sorted(v)] for n, v in images["methods"].items()}
    return images


def _free(device: torch.device) -> None:
    gc.collect()  # the last method's memory (reference cycles included) before the next allocates
    if device.type == "cuda":
        torch.cuda.empty_cache()


def run_methods_bench(cfgs: dict, base, scene, out: Path, budgets: list[float], eval_views: int = 0,
                      render_views: int = 0, repeats: int = 1, compare_views: int = 2, log=print) -> dict:
    """Train and measure each method of `cfgs` ({name: Config}) in turn on `scene`; writes out/bench.json
    after every budget point and out/views.npz (save_views) after every method, then out/report.html. A run
    cut off mid-method keeps what it measured: that method's entry has its points so far and "partial": true
    (no render figures), which `bench --merge` can join with another run's.
    `base`: the bench's config before the methods' keys (each method records what it changed)."""
    from .bench_report import write_report

    out.mkdir(parents=True, exist_ok=True)
    split = scene.test
    n_eval = len(split) if not eval_views else min(eval_views, len(split))
    bench = {"date": time.strftime("%Y-%m-%d %H:%M"), "scene": scene.name, "commit": source_commit(),
             "torch": torch.__version__, "budgets": budgets, "eval_views": n_eval,
             "render_views": len(split) if not render_views else min(render_views, len(split)), "repeats": repeats,
             "methods": {}, "time_to_psnr": {}}
    k = min(compare_views, len(split))
    images = {"names": [split.names[i] if split.names else str(i) for i in range(k)],
              "gt": [split.images[i].clamp(0, 1).cpu().numpy() for i in range(k)], "methods": {}}

    def save():
        atomic_write_bytes(out / "bench.json", (json.dumps(bench, indent=2) + "\n").encode("utf-8"))

    save_views(images, out / "views.npz")  # the ground truth now: a folder cut in its first method still merges
    for name, cfg in cfgs.items():
        log(f"bench: training {name} for budgets {budgets} s")
        device = resolve_device(cfg.train.device)  # the trainer's
        bench.setdefault("card", device_name(device))
        bench.setdefault("device", str(device))
        _free(device)
        mem = MemoryPeak(device)
        points = []

        def point(p, name=name, cfg=cfg, points=points, mem=mem):
            points.append(p)
            peak, kind = mem.read()
            bench["methods"][name] = {
                "config": config_diff(base, cfg), "curve": list(points), "partial": True, "steps": p["steps"],
                "train_seconds": p["seconds"], "psnr": p["psnr"], "ssim": p.get("ssim"),
                **{k_: p[k_] for k_ in ("samples_per_second", "rays_per_second", "steps_per_second")},
                "peak_memory_bytes": peak, "memory": kind}
            bench["time_to_psnr"][name] = list(points)
            bench["equal_psnr"] = equal_psnr(bench)
            save()
            log(f"  {name}: {p}")

        res = time_to_psnr(cfg, scene, budgets, eval_views, progress=point, with_ssim=True, on_step=mem.sample)
        trainer = res["trainer"]
        log(f"bench: rendering {name}")
        render = time_render(trainer, "test", "accelerated", render_views, repeats)
        images["methods"][name] = [trainer.render_view(split, i)[0].clamp(0, 1).cpu().numpy() for i in range(k)]
        mem.sample()
        peak, kind = mem.read()
        curve, last = res["points"], res["points"][-1]
        bench["methods"][name] = {
            "config": config_diff(base, cfg), "curve": curve, "compile_seconds": res["compile_seconds"],
            "steps": trainer.global_step, "train_seconds": trainer.train_seconds, "psnr": last["psnr"],
            "ssim": last["ssim"], "samples_per_second": last["samples_per_second"],
            "rays_per_second": last["rays_per_second"], "steps_per_second": last["steps_per_second"],
            "render": {k_: render[k_] for k_ in ("ms_per_view", "psnr", "views", "samples_per_ray", "seconds",
                                                 "repeat_seconds", "rays_per_second")},
            "peak_memory_bytes": peak, "memory": kind}
        bench["time_to_psnr"][name] = curve
        bench["equal_psnr"] = equal_psnr(bench)
        save()
        save_views(images, out / "views.npz")
        del trainer, res
    write_report(bench, images, out / "report.html")
    return bench
