"""`gridnerf bench`: the bench.json contract of the occupancy issue, on a tiny built-in scene (CPU)."""
import json

import pytest
import torch
from helpers import assert_error, gridnerf

pytestmark = pytest.mark.usefixtures("one_cli_thread")


def test_bench_compare_dense_writes_the_contract(tmp_path):
    out = tmp_path / "bench"
    rc, stdout, err = gridnerf("bench", "--scene", "sphere", "--config", "tiny", "--compare-dense",
                               "--budgets", "1,2", "--render-views", "2", "--dense-views", "1",
                               "--eval-views", "1", "--repeats", "3", "--device", "cpu", "--out", out)
    assert rc == 0, err
    bench = json.loads((out / "bench.json").read_text())
    for name in ("dense", "accelerated"):
        entry = bench[name]
        for key in ("psnr", "seconds", "samples_per_ray", "rays_per_second"):
            assert entry[key] > 0, (name, key)
        assert len(entry["repeat_seconds"]) == 3 and entry["seconds"] == sorted(entry["repeat_seconds"])[1], name
    assert bench["dense"]["samples_per_ray"] > bench["accelerated"]["samples_per_ray"]
    assert 0 < bench["skipped_fraction"] < 1 and bench["speedup"] > 0
    acc = bench["accelerated"]  # where the accelerated samples go (counted on one view)
    assert acc["marched_per_ray"] > 0 and 0 <= acc["terminated_fraction"] < 1 and 0 < acc["box_skipped_fraction"] < 1
    assert set(bench["time_to_psnr"]) == {"skipping", "no_skipping"}
    for curve in bench["time_to_psnr"].values():
        assert [p["budget"] for p in curve] == [1.0, 2.0]
        assert all(p["seconds"] <= p["budget"] + 1.0 and p["steps"] > 0 for p in curve)
        assert all(p["samples_per_second"] > p["rays_per_second"] > 0 for p in curve)  # training throughput
    assert (out / "bench.png").stat().st_size > 1000
    import imageio.v3 as iio

    compare = iio.imread(out / "compare_000.png")  # ground truth | render | error, two views by default
    # labelled (a 22-pixel strip), each 32-pixel panel enlarged 5x to 160 so that its label fits
    assert compare.shape == (22 + 160, 480, 3) and compare[22:, :160].std() > 5 and (out / "compare_001.png").exists()
    assert "speedup" in stdout


def test_bench_rejects_bad_budgets(tmp_path):
    assert_error(gridnerf("bench", "--scene", "sphere", "--budgets", "10,x", "--out", tmp_path / "b"), "--budgets")
    assert_error(gridnerf("bench", "--scene", "sphere", "--repeats", "0", "--out", tmp_path / "b"), "--repeats")
    assert not (tmp_path / "b").exists()


def test_bench_no_skip_set_configures_only_the_run_without_skipping(tmp_path):
    out = tmp_path / "bench"
    rc, _, err = gridnerf("bench", "--scene", "sphere", "--config", "tiny", "--compare-dense", "--budgets", "1",
                          "--render-views", "1", "--eval-views", "1", "--device", "cpu",
                          "--no-skip-set", "train.batch_rays=64", "--out", out)
    assert rc == 0, err
    bench = json.loads((out / "bench.json").read_text())
    changed = sorted(line.split(":")[0] for line in bench["config_no_skipping"])
    assert changed == ["occupancy.enabled", "train.batch_rays"], bench["config_no_skipping"]
    assert set(bench["time_to_psnr"]) == {"skipping", "no_skipping"}


def test_bench_no_skip_set_needs_a_training_bench_with_compare_dense(tmp_path):
    assert_error(gridnerf("bench", "--scene", "sphere", "--no-skip-set", "train.batch_rays=64",
                          "--out", tmp_path / "b"), "--compare-dense")
    common = ("bench", "--scene", "sphere", "--config", "tiny", "--compare-dense", "--device", "cpu")
    assert_error(gridnerf(*common, "--no-skip-set", "occupancy.enabled=true", "--out", tmp_path / "b"),
                 "must not skip")
    assert_error(gridnerf(*common, "--set", "occupancy.enabled=false", "--no-skip-set", "train.batch_rays=64",
                          "--out", tmp_path / "b"), "does not skip")
    assert not (tmp_path / "b").exists()


def test_bench_render_dense_renders_the_reference_without_a_run_without_skipping(tmp_path):
    out = tmp_path / "bench"
    rc, stdout, err = gridnerf("bench", "--scene", "sphere", "--config", "tiny", "--render-dense", "--budgets", "1",
                               "--render-views", "1", "--eval-views", "1", "--repeats", "1", "--device", "cpu",
                               "--out", out)
    assert rc == 0, err
    bench = json.loads((out / "bench.json").read_text())
    assert set(bench["time_to_psnr"]) == {"skipping"}  # no second training run
    assert bench["dense"]["samples_per_ray"] > bench["accelerated"]["samples_per_ray"] > 0
    assert bench["speedup"] > 0 and "speedup" in stdout


def test_budgets_past_the_schedule_repeat_the_last_point_without_evaluating_again(monkeypatch):
    """A schedule that ends before a budget leaves the field as it was: that budget's point is the last one's
    (its budget changed), and the test views are not evaluated again."""
    from gridnerf.bench import time_to_psnr
    from gridnerf.configfile import resolve_config
    from gridnerf.train import Trainer, scene_from_config

    cfg = resolve_config("tiny", ["scene.source=sphere", "train.device=cpu", "train.steps=6"])
    scene = scene_from_config(cfg, torch.device("cpu"))
    calls = []
    evaluate = Trainer.evaluate
    monkeypatch.setattr(Trainer, "evaluate", lambda self, *a, **k: calls.append(k) or evaluate(self, *a, **k))
    res = time_to_psnr(cfg, scene, [30.0, 60.0, 90.0], eval_views=1)
    first, *rest = res["points"]
    assert first["steps"] == 6 and first["seconds"] < 30
    assert first["peak_gpu_bytes"] is first["peak_train_gpu_bytes"] is first["peak_eval_gpu_bytes"] is None  # CPU
    assert [p["budget"] for p in rest] == [60.0, 90.0]
    assert all(p == {**first, "budget": p["budget"]} for p in rest)
    assert len(calls) == 1 + 1  # the warm-up's one view, then the first point only


def test_a_bench_cut_during_training_keeps_the_points_it_reached(tmp_path, monkeypatch):
    """bench.json is written at every budget point: a run stopped after its first point (a device call's time
    limit) leaves that point on disk, with no half-written file."""
    import gridnerf.bench as bench_module

    real = bench_module.time_to_psnr

    def stop_after_first_point(cfg, scene, budgets, eval_views=0, progress=None, **kw):
        def stop(point):
            progress(point)
            raise KeyboardInterrupt
        return real(cfg, scene, budgets, eval_views, progress=stop, **kw)

    monkeypatch.setattr(bench_module, "time_to_psnr", stop_after_first_point)
    out = tmp_path / "bench"
    rc, _, err = gridnerf("bench", "--scene", "sphere", "--config", "tiny", "--budgets", "0.3,0.6", "--eval-views",
                          "1", "--render-views", "1", "--repeats", "1", "--device", "cpu", "--out", out)
    assert rc != 0 and "Traceback" not in err
    curve = json.loads((out / "bench.json").read_text())["time_to_psnr"]["skipping"]
    assert [p["budget"] for p in curve] == [0.3] and curve[0]["psnr"] > 5 and curve[0]["steps"] > 0
    assert not any(p.name.startswith(".") or p.suffix == ".tmp" for p in out.iterdir())


def test_phase_peaks_tell_training_from_evaluation(monkeypatch):
    """PhasePeaks on CUDA (a fake allocator here): torch's peak is reset at the clock's start, so the compile
    warm-up's allocations do not count; training's peak is the largest over its segments, each evaluation's
    its own, peak_gpu_bytes the largest of all so far. On a CPU every figure is None."""
    from gridnerf import bench

    class Allocator:
        def __init__(self):
            self.current, self.peak, self.resets = 0, 0, 0

        def use(self, nbytes):  # allocate, then free back to the resident amount
            self.peak = max(self.peak, self.current + nbytes)

        def max_memory_allocated(self, device):
            return self.peak

        def reset_peak_memory_stats(self, device):
            self.peak, self.resets = self.current, self.resets + 1

    fake = Allocator()
    fake.current, fake.peak = 100, 9000  # the warm-up trainer's peak, before the clock
    monkeypatch.setattr(bench.torch.cuda, "max_memory_allocated", fake.max_memory_allocated)
    monkeypatch.setattr(bench.torch.cuda, "reset_peak_memory_stats", fake.reset_peak_memory_stats)
    peaks = bench.PhasePeaks(torch.device("cuda"))
    assert fake.resets == 1
    fake.use(400)  # training to the first budget
    peaks.end_training()
    fake.use(2000)  # its evaluation
    first = peaks.end_evaluation()
    assert first == {"peak_gpu_bytes": 2100, "peak_train_gpu_bytes": 500, "peak_eval_gpu_bytes": 2100}
    fake.use(700)  # training on
    peaks.end_training()
    fake.use(300)
    second = peaks.end_evaluation()
    assert second == {"peak_gpu_bytes": 2100, "peak_train_gpu_bytes": 800, "peak_eval_gpu_bytes": 400}
    cpu = bench.PhasePeaks(torch.device("cpu"))
    cpu.end_training()
    assert set(cpu.end_evaluation().values()) == {None}
