"""`gridnerf bench --merge DIR DIR ... --out DIR`: several `--methods` bench folders -> one bench.json,
views.npz and report.html, as if one call had trained them all.

For measurements that do not fit one call (a GPU machine lent for 10 minutes a command): the same data,
evaluation views and card in every folder, each method's own config the same wherever it appears. A method in
several folders (e.g. NeRF's 10-60 s points from one run and its 300 s point from a longer one) gets the union
of its points, each marked with the folder it came from ("run"), and its other figures (render time, memory,
steps) from the folder holding its longest budget, a finished run before one cut off mid-method ("partial":
its points without render figures; the merged method stays partial only if every run of it was). A merged
folder may be merged again: its points keep the runs they name, and its own inputs stay in "merged_from".
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from .bench_methods import equal_psnr, load_views, save_views
from .errors import ConfigError
from .files import atomic_write_bytes

SAME = ("scene", "eval_views", "card")  # what every folder must share for the figures to compare


def read_bench(folder: Path) -> tuple[dict, dict]:
    """A `--methods` bench folder -> (bench.json's dict, its views: bench_methods.load_views)."""
    path = folder / "bench.json"
    try:
        bench = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--merge {folder}: no bench.json there") from None
    except (OSError, ValueError) as e:
        raise ConfigError(f"--merge {path}: not a readable bench.json ({e})") from None
    if not isinstance(bench, dict) or not isinstance(bench.get("methods"), dict) or not bench["methods"]:
        raise ConfigError(f"--merge {path}: not a `gridnerf bench --methods` result (no methods)")
    views = folder / "views.npz"
    if not views.is_file():
        raise ConfigError(f"--merge {folder}: no views.npz (`gridnerf bench --methods` writes one)")
    try:
        return bench, load_views(views)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"--merge {views}: unreadable ({e})") from None


def merge_benches(parts: list[tuple[str, dict, dict]]) -> tuple[dict, dict]:
    """[(label, bench, views)] -> (merged bench, merged views); ConfigError where the parts do not compare."""
    first_label, first, first_views = parts[0]
    for label, bench, views in parts[1:]:
        for key in SAME:
            if bench.get(key) != first.get(key):
                raise ConfigError(f"--merge: {label} has {key} {bench.get(key)!r}, {first_label} "
                                  f"{first.get(key)!r}: their figures do not compare")
        if views["names"] != first_views["names"]:
            raise ConfigError(f"--merge: {label} shows test views {views['names']}, {first_label} "
                              f"{first_views['names']}")
    runs: dict[str, list[tuple[str, dict]]] = {}
    for label, bench, _ in parts:
        for name, m in bench["methods"].items():
            runs.setdefault(name, []).append((label, m))
    methods, source = {}, {}
    for name, held in runs.items():
        (label0, m0), seen = held[0], {}
        for label, m in held:
            if m["config"] != m0["config"]:
                raise ConfigError(f"--merge: {name} in {label} is not the {name} of {label0} (its config differs)")
            for p in m["curve"]:
                if p["budget"] in seen:
                    raise ConfigError(f"--merge: {name}'s {p['budget']:g} s point is in both {seen[p['budget']]} "
                                      f"and {label}")
                seen[p["budget"]] = label
        curve = sorted(({"run": label, **p} for label, m in held for p in m["curve"]), key=lambda p: p["budget"])
        # the other figures from the run of the longest budget, a finished one before a cut one ("partial")
        label, last = max(held, key=lambda lm: (not lm[1].get("partial"), max(p["budget"] for p in lm[1]["curve"])))
        runs_of_points = list(dict.fromkeys(p["run"] for p in curve))
        methods[name] = {**last, "curve": curve, "runs": runs_of_points, "psnr": curve[-1]["psnr"],
                         "ssim": curve[-1].get("ssim", last.get("ssim"))}
        if all(m.get("partial") for _, m in held):
            methods[name]["partial"] = True
        else:
            methods[name].pop("partial", None)
        source[name] = label
    commits = list(dict.fromkeys(c for _, b, _ in parts for c in b.get("commit", "?").split(", ")))
    inputs = [name for label, b, _ in parts for name in b.get("merged_from", [label])]
    merged = {**{k: first.get(k) for k in ("scene", "card", "device", "torch", "eval_views", "render_views",
                                            "repeats")},
              "date": max(b.get("date", "") for _, b, _ in parts) or time.strftime("%Y-%m-%d %H:%M"),
              "commit": ", ".join(commits), "merged_from": list(dict.fromkeys(inputs)),
              "budgets": sorted({p["budget"] for m in methods.values() for p in m["curve"]}),
              "methods": methods, "time_to_psnr": {n: m["curve"] for n, m in methods.items()}}
    merged["equal_psnr"] = equal_psnr(merged)
    views_by_label = {label: views for label, _, views in parts}
    images = {"names": first_views["names"], "gt": first_views["gt"],
              "methods": {n: views_by_label[source[n]]["methods"][n] for n in methods
                          if n in views_by_label[source[n]]["methods"]}}
    return merged, images


def merge_folders(folders: list[Path], out: Path) -> dict:
    """Read, check and merge every folder (nothing written until all of it is), then write out/bench.json,
    out/views.npz and out/report.html; returns the merged bench."""
    from .bench_report import write_report

    if len(folders) < 2:
        raise ConfigError("--merge: name at least two bench folders")
    resolved = [f.resolve() for f in folders]
    if len(set(resolved)) != len(resolved):
        raise ConfigError("--merge: a folder is named twice")
    if out.resolve() in resolved:
        raise ConfigError(f"--merge: --out {out} is one of the merged folders (it would be overwritten)")
    parts = [(f.name or str(f), *read_bench(f)) for f in folders]
    if len({label for label, _, _ in parts}) != len(parts):
        parts = [(str(f), b, v) for f, (_, b, v) in zip(folders, parts)]
    merged, images = merge_benches(parts)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "bench.json", (json.dumps(merged, indent=2) + "\n").encode("utf-8"))
    save_views(images, out / "views.npz")
    write_report(merged, images, out / "report.html")
    return merged
