"""benchmarks/train_termination.py on a tiny CPU run: the share of training samples behind the cutoff
(against a per-ray loop) and the colour stage's time share."""
import json
import math

import torch
from helpers import load_benchmark, train_tiny


def behind_by_loop(sigma, t0, t1, idx, eps):
    """Per sample: exp(-sum of sigma * dt over the ray's earlier samples) < eps, one ray at a time."""
    out = torch.zeros(sigma.shape[0], dtype=torch.bool)
    depth = {}
    for i in range(sigma.shape[0]):
        r = int(idx[i])
        out[i] = math.exp(-depth.get(r, 0.0)) < eps
        depth[r] = depth.get(r, 0.0) + float(sigma[i]) * float(t1[i] - t0[i])
    return out


def test_train_termination_reports_the_samples_behind_the_cutoff(tmp_path, one_cli_thread):
    run = train_tiny(tmp_path / "run", 60)
    mod = load_benchmark("train_termination")
    out = tmp_path / "tt.json"
    assert mod.main(["--run", str(run), "--repeats", "2", "--device", "cpu", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["step"] == 60 and res["marched_samples"] > res["rays"] > 0 and res["card"].startswith("CPU")
    assert 0.0 <= res["behind_fraction"] <= 1.0 and 0 < res["colour_ms"] and 0 < res["colour_share"] < 1
    assert abs(res["saving_bound"] - res["behind_fraction"] * res["colour_share"]) < 1e-12

    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir

    trainer = load_run(RunDir(run), "cpu")
    o, d, _, _ = trainer.sample_batch(64)
    idx, t0, t1, sigma, _, _ = mod.training_samples(trainer, o, d)
    sigma = sigma * 50.0  # opaque enough that rays end inside the box at every threshold below
    counts = []
    for eps in (1e-4, 1e-2, 0.5):
        got = mod.behind_cutoff(sigma, t0, t1, idx, 64, eps)
        assert torch.equal(got, behind_by_loop(sigma, t0, t1, idx, eps)), eps
        counts.append(int(got.sum()))
    assert 0 < counts[0] < counts[1] < counts[2] < sigma.shape[0]  # a real cutoff, growing with eps
