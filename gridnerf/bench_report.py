"""DIR/report.html of `gridnerf bench --methods`: one self-contained page (plots and images inline as base64
PNG, made with matplotlib and imageio; no script, no network) that a person reads: PSNR against training
seconds per method (log time axis), render time against PSNR, the figures with the card and the commit,
and for the first test views the ground truth, each method's render and its error image side by side."""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np


def png_uri(image: np.ndarray) -> str:
    """An [H, W, 3] image (float in [0, 1] or uint8) as a data: URI of a PNG."""
    import imageio.v3 as iio

    if image.dtype != np.uint8:
        image = (np.clip(image, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    return "data:image/png;base64," + base64.b64encode(iio.imwrite("<bytes>", image, extension=".png")).decode()


def _figure_uri(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def psnr_time_plot(bench: dict) -> str:
    """PSNR at each budget against the training seconds reached, one line a method (log time axis)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, m in bench["methods"].items():
        ax.plot([max(p["seconds"], 1e-3) for p in m["curve"]], [p["psnr"] for p in m["curve"]], "o-", label=name)
    ax.set(xscale="log", xlabel="training seconds (log)", ylabel=f"test PSNR (dB, {bench['eval_views']} views)",
           title="time to PSNR")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return _figure_uri(fig)


def render_psnr_plot(bench: dict) -> str:
    """Each method's render time a view against its final test PSNR."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, m in bench["methods"].items():
        if "render" not in m:  # a run cut before its render timing
            continue
        ax.plot(m["render"]["ms_per_view"], m["psnr"], "o", markersize=10, label=name)
        ax.annotate(name, (m["render"]["ms_per_view"], m["psnr"]), textcoords="offset points", xytext=(8, 4))
    ax.set(xscale="log", xlabel="render ms a test view (log)", ylabel="test PSNR at the last budget (dB)",
           title="render time against PSNR")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return _figure_uri(fig)


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def _summary(bench: dict) -> str:
    eq = bench.get("equal_psnr")
    if not eq:
        return ""
    ref = html.escape(eq["reference"])
    items = []
    for name, sec in eq["methods"].items():
        if sec is None:
            items.append(f"<li>{html.escape(name)} does not reach it within its budgets</li>")
        else:
            ratio = eq["seconds"] / max(sec, 1e-9)
            items.append(f"<li><b>{html.escape(name)}</b> reaches it by its {sec:.1f} s point "
                         f"(<b>{ratio:.0f}x</b> sooner, at budget resolution)</li>")
    return (f"<p>{ref} reached <b>{eq['psnr']:.2f} dB</b> after {eq['seconds']:.1f} s of training.</p>"
            f"<ul>{''.join(items)}</ul>")


def _table(bench: dict) -> str:
    budgets = bench["budgets"]
    head = "".join(f"<th>{b:g} s</th>" for b in budgets)
    rows = []
    for name, m in bench["methods"].items():
        by_budget = {p["budget"]: p["psnr"] for p in m["curve"]}
        cells = "".join(f"<td>{_num(by_budget.get(b), '.2f')}</td>" for b in budgets)
        r = m.get("render", {})
        label = html.escape(name) + (" (cut)" if m.get("partial") else "")
        rows.append(f"<tr><td><b>{label}</b></td>{cells}<td>{_num(m.get('ssim'), '.4f')}</td><td>{m['steps']}</td>"
                    f"<td>{m['samples_per_second'] / 1e6:.3g}</td><td>{m['rays_per_second'] / 1e3:.3g}</td>"
                    f"<td>{_num(r.get('ms_per_view'), '.1f')}</td><td>{_num(r.get('samples_per_ray'), '.1f')}</td>"
                    f"<td>{m['peak_memory_bytes'] / 2**20:.0f}</td><td>{_num(m.get('compile_seconds'), '.1f')}</td></tr>")
    return (f"<table><tr><th>method</th>{head}<th>SSIM (last)</th><th>steps</th><th>train M samples/s</th>"
            f"<th>train k rays/s</th><th>render ms/view</th><th>samples/ray (render)</th>"
            f"<th>peak memory MiB</th><th>compile s</th></tr>{''.join(rows)}</table>")


def _images(images: dict) -> str:
    methods = list(images["methods"])
    blocks = []
    for i, view in enumerate(images["names"]):
        gt = images["gt"][i]
        top = [f"<td><img alt='ground truth {html.escape(view)}' src='{png_uri(gt)}'><br>ground truth</td>"]
        bottom = ["<td></td>"]
        for name in methods:
            img = images["methods"][name][i]
            err = np.clip(4.0 * np.abs(img - gt), 0.0, 1.0)
            label = html.escape(name)
            top.append(f"<td><img alt='{label} {html.escape(view)}' src='{png_uri(img)}'><br>{label}</td>")
            bottom.append(f"<td><img alt='{label} error {html.escape(view)}' src='{png_uri(err)}'><br>"
                          f"{label}: 4x |error|</td>")
        blocks.append(f"<h3>test view {html.escape(view)}</h3><table class='views'><tr>{''.join(top)}</tr>"
                      f"<tr>{''.join(bottom)}</tr></table>")
    return "".join(blocks)


STYLE = """body{font-family:sans-serif;margin:24px;color:#222}table{border-collapse:collapse;margin:8px 0}
td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}th{background:#f0f0f0}td:first-child{text-align:left}
table.views td{text-align:center;border:none}table.views img{width:200px;image-rendering:pixelated}
img.plot{max-width:48%;margin-right:1%}"""


def _runs(method: dict) -> str:
    """Where a merged method's points came from, when more than one run made them."""
    if len(method.get("runs", ())) < 2:
        return ""
    by_run: dict[str, list[str]] = {}
    for p in method["curve"]:
        by_run.setdefault(p["run"], []).append(f"{p['budget']:g} s")
    return " (" + "; ".join(f"{', '.join(b)} from {html.escape(r)}" for r, b in by_run.items()) + ")"


def _render_passes(repeats: int) -> str:
    return "of one timed pass" if repeats == 1 else f"the median of {repeats} timed passes"


def report_html(bench: dict, images: dict) -> str:
    """The page as a string (see the module docstring); images: {names, gt: [H, W, 3], methods: {name: [...]}}."""
    meta = [("scene", bench["scene"]), ("card", bench.get("card", "?")), ("device", bench.get("device", "?")),
            ("commit", bench.get("commit", "?")), ("date", bench["date"]), ("torch", bench.get("torch", "?")),
            ("budgets (s)", ", ".join(f"{b:g}" for b in bench["budgets"])),
            ("evaluation views", bench["eval_views"]), ("timed render views", bench.get("render_views", "?"))]
    if bench.get("merged_from"):  # gridnerf.bench_merge: several calls' folders joined
        meta.append(("merged from", ", ".join(bench["merged_from"])))
    meta_rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>" for k, v in meta)
    configs = "".join(f"<li><b>{html.escape(n)}</b>: {html.escape('; '.join(m['config']) or 'the base config')}"
                      f"{_runs(m)}</li>" for n, m in bench["methods"].items())
    memory = {m["memory"] for m in bench["methods"].values()}
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>gridnerf bench: {html.escape(bench['scene'])}</title>
<style>{STYLE}</style></head><body>
<h1>gridnerf bench: {html.escape(', '.join(bench['methods']))} on {html.escape(bench['scene'])}</h1>
<table>{meta_rows}</table>
{_summary(bench)}
<h2>Time to PSNR and render time</h2>
<img class="plot" id="psnr-time" alt="PSNR against training seconds" src="{psnr_time_plot(bench)}">
<img class="plot" id="render-psnr" alt="render time against PSNR" src="{render_psnr_plot(bench)}">
<h2>Figures</h2>
<p>Test PSNR (dB) when each method's training clock reached each budget (clock paused while evaluating),
SSIM at the last budget; render time {_render_passes(bench.get('repeats', 1))}; peak memory:
{html.escape(', '.join(sorted(memory)))}.</p>
{_table(bench)}
<h3>What each method changed in the base config</h3><ul>{configs}</ul>
<h2>Test views</h2>
{_images(images)}
</body></html>
"""


def write_report(bench: dict, images: dict, path: Path) -> Path:
    from .files import atomic_write_bytes

    atomic_write_bytes(Path(path), report_html(bench, images).encode("utf-8"))
    return Path(path)
