"""`gridnerf bench --methods`: the report opened in headless Chromium, the command's checks, and (slow) every
method trained on one tiny built-in scene into one bench.json and report.html."""
import base64
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from helpers import assert_error, gridnerf

from gridnerf.bench_methods import equal_psnr, load_views, save_views
from gridnerf.bench_report import write_report

pytestmark = pytest.mark.usefixtures("one_cli_thread")
CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
DATA_URI = re.compile(r"<img ([^>]*)src=['\"]data:image/png;base64,([^'\"]+)['\"]")


def fake_bench(methods=("nerf", "grid-dense", "grid")) -> tuple[dict, dict]:
    """A bench dict and view images as run_methods_bench makes them (figures made up, images smooth + noise)."""
    rng = np.random.default_rng(0)
    budgets = [1.0, 3.0, 10.0]
    bench = {"date": "2026-01-01 00:00", "scene": "spheres", "card": "CPU (test)", "device": "cpu",
             "commit": "abc1234+dirty", "torch": "2.x", "budgets": budgets, "eval_views": 2, "render_views": 2,
             "repeats": 3, "methods": {}}
    yy, xx = np.mgrid[0:32, 0:32] / 31.0
    gt = np.stack([xx, yy, 0.5 * (xx + yy)], -1)
    images = {"names": ["r_0", "r_1"], "gt": [gt, gt[::-1]], "methods": {}}
    for k, name in enumerate(methods):
        curve = [{"budget": b, "seconds": b * 0.98, "steps": int(10 * b), "psnr": 15 + 5 * k + 2 * np.log(b),
                  "ssim": 0.7 + 0.05 * k, "samples_per_second": 1e5 * (k + 1), "rays_per_second": 1e3 * (k + 1)}
                 for b in budgets]
        bench["methods"][name] = {
            "config": [] if name == "grid" else [f"method.name: 'grid' -> {name!r}"], "curve": curve,
            "compile_seconds": 0.5, "steps": curve[-1]["steps"], "train_seconds": curve[-1]["seconds"],
            "psnr": curve[-1]["psnr"], "ssim": curve[-1]["ssim"], "samples_per_second": 1e5 * (k + 1),
            "rays_per_second": 1e3 * (k + 1), "render": {"ms_per_view": 300.0 / (k + 1) ** 2, "samples_per_ray": 50.0},
            "peak_memory_bytes": (k + 1) * 2**28, "memory": "process RSS (sampled)"}
        images["methods"][name] = [np.clip(g + rng.normal(0, 0.1 / (k + 1), g.shape), 0, 1) for g in images["gt"]]
    bench["equal_psnr"] = equal_psnr(bench)
    return bench, images


def decoded_images(html: str) -> dict[str, np.ndarray]:
    import imageio.v3 as iio

    out = {}
    for attrs, data in DATA_URI.findall(html):
        alt = re.search(r"alt=['\"]([^'\"]*)['\"]", attrs).group(1)
        out[alt] = iio.imread(base64.b64decode(data))
    return out


def test_equal_psnr_names_where_each_method_reaches_the_reference():
    bench, _ = fake_bench()
    eq = bench["equal_psnr"]
    nerf_last = bench["methods"]["nerf"]["curve"][-1]
    assert eq["reference"] == "nerf" and eq["psnr"] == nerf_last["psnr"] and eq["seconds"] == nerf_last["seconds"]
    # grid-dense starts at 20 dB (> nerf's 19.6 at 10 s): its first point; grid likewise
    assert eq["methods"] == {"grid-dense": 0.98, "grid": 0.98}
    assert equal_psnr({"methods": {"grid": bench["methods"]["grid"]}}) is None


def test_views_file_keeps_every_method_s_views_to_half_precision(tmp_path):
    _, images = fake_bench()
    save_views(images, tmp_path / "views.npz")
    back = load_views(tmp_path / "views.npz")
    assert back["names"] == images["names"] and list(back["methods"]) == list(images["methods"])
    every = images["gt"] + sum(images["methods"].values(), [])
    for got, want in zip(back["gt"] + sum(back["methods"].values(), []), every):
        assert got.dtype == np.float32 and np.abs(got - want).max() < 1e-3


def test_report_is_self_contained_with_plots_table_and_views(tmp_path):
    bench, images = fake_bench()
    html = write_report(bench, images, tmp_path / "report.html").read_text()
    assert "<script" not in html and "http://" not in html and "https://" not in html and "<link" not in html
    imgs = decoded_images(html)
    assert len(imgs) == 2 + 2 * (1 + 2 * 3)  # two plots; each view: truth, and a render and an error a method
    for alt, img in imgs.items():
        assert img.ndim == 3 and img.shape[0] >= 32 and img[..., :3].std() > 2, alt  # a picture, not a blank
    assert imgs["PSNR against training seconds"].shape[1] > 400 and "render time against PSNR" in imgs
    for needle in ("abc1234+dirty", "CPU (test)", "grid-dense", "19.6", "SSIM", "peak memory", "4x |error|",
                   "reaches it by its 1.0 s point"):
        assert needle in html, needle


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt-get install -y chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    import imageio.v3 as iio

    bench, images = fake_bench()
    page = write_report(bench, images, tmp_path / "report.html")
    shot = tmp_path / "shot.png"
    proc = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                           f"--screenshot={shot}", "--window-size=1400,1800", page.as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert shot.exists() and shot.stat().st_size > 20_000, proc.stderr[-2000:]
    img = iio.imread(shot)[..., :3].astype(int)
    assert img.shape[:2] == (1800, 1400) and img.std() > 10
    # the plots' lines drew in the browser: matplotlib's first three colours (tab:blue, orange, green)
    for rgb in ((31, 119, 180), (255, 127, 14), (44, 160, 44)):
        assert (np.abs(img - rgb).sum(-1) < 30).sum() > 200, rgb


def test_bench_methods_rejects_bad_input(tmp_path):
    out = tmp_path / "b"
    base = ("bench", "--scene", "sphere", "--config", "tiny", "--device", "cpu", "--out", out)
    assert_error(gridnerf(*base, "--methods", "grid,nerv"), "--methods", "grid-multires")
    assert_error(gridnerf(*base, "--methods", "grid,grid"), "twice")
    assert_error(gridnerf(*base, "--methods", "grid", "--compare-dense"), "--methods")
    assert_error(gridnerf(*base, "--methods", "grid", "--method-set", "nerf:train.steps=3"), "--method-set")
    assert_error(gridnerf(*base, "--method-set", "grid:train.steps=3"), "--method-set", "--methods")
    assert_error(gridnerf(*base, "--methods", "nerf", "--method-set", "nerf:scene.resolution=16"), "[scene]")
    assert_error(gridnerf(*base, "--methods", "nerf", "--method-set", "nerf:occupancy.enabled=true"),
                 "nerf", "occupancy.enabled")
    assert not out.exists()


NERF_TINY = ("method.width=16", "method.depth=3", "method.skip=2", "method.color_width=8", "method.pos_freqs=3",
             "method.coarse_samples=8", "method.fine_samples=8", "train.batch_rays=64")


@pytest.mark.slow
def test_bench_methods_trains_every_method_into_one_bench_and_report(tmp_path):
    out = tmp_path / "bench"
    msets = [a for s in NERF_TINY for a in ("--method-set", f"nerf:{s}")]
    msets += ["--method-set", "grid-multires:field.log2_table_size=10", "--method-set", "grid-multires:field.levels=4"]
    rc, stdout, err = gridnerf("bench", "--scene", "sphere", "--config", "tiny", "--methods",
                               "nerf,grid-dense,grid,grid-multires", *msets, "--budgets", "0.5,1", "--eval-views", "1",
                               "--render-views", "1", "--repeats", "1", "--device", "cpu", "--out", out)
    assert rc == 0, err
    bench = json.loads((out / "bench.json").read_text())
    assert list(bench["methods"]) == ["nerf", "grid-dense", "grid", "grid-multires"]
    assert bench["eval_views"] == 1 and bench["budgets"] == [0.5, 1.0] and bench["commit"]
    for name, m in bench["methods"].items():
        assert [p["budget"] for p in m["curve"]] == [0.5, 1.0], name
        assert all(p["psnr"] > 5 and 0 < p["ssim"] <= 1 and p["steps"] > 0 for p in m["curve"]), name
        assert m["samples_per_second"] > m["rays_per_second"] > 0 and m["render"]["ms_per_view"] > 0, name
        assert m["peak_memory_bytes"] > 2**20 and m["memory"] == "process RSS (sampled)", name
        assert bench["time_to_psnr"][name] == m["curve"] and "partial" not in m
    changed = {n: sorted(line.split(":")[0] for line in m["config"]) for n, m in bench["methods"].items()}
    assert changed["grid"] == [] and changed["grid-dense"] == ["occupancy.enabled"]
    assert "field.encoding" in changed["grid-multires"] and "method.name" in changed["nerf"]
    nerf = bench["methods"]["nerf"]
    assert nerf["render"]["samples_per_ray"] == 8 + 8 + 8  # coarse samples twice, fine once, every ray
    html = (out / "report.html").read_text()
    assert len(decoded_images(html)) == 2 + 2 * (1 + 2 * 4)
    assert "grid-multires" in stdout and "report.html" in stdout
    views = load_views(out / "views.npz")  # what `bench --merge` rebuilds a report from
    assert list(views["methods"]) == list(bench["methods"]) and len(views["gt"]) == 2
    assert all(len(v) == 2 and v[0].shape == views["gt"][0].shape for v in views["methods"].values())


def test_source_commit_outside_git_reads_the_environment(monkeypatch):
    """A source snapshot on the GPU machine has no .git: bench.json's commit comes from $GRIDNERF_COMMIT
    (gpu_encodings.sh sets it from the snapshot's commit.txt), else 'unknown'."""
    import subprocess

    from gridnerf import bench_methods

    def no_git(*args, **kwargs):
        raise subprocess.CalledProcessError(128, args[0])

    monkeypatch.setattr(bench_methods.subprocess, "run", no_git)
    monkeypatch.delenv("GRIDNERF_COMMIT", raising=False)
    assert bench_methods.source_commit() == "unknown"
    monkeypatch.setenv("GRIDNERF_COMMIT", "4c6b23a\n")
    assert bench_methods.source_commit() == "4c6b23a"
