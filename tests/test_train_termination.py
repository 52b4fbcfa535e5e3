"""benchmarks/train_termination.py on a tiny CPU run: the share of training samples behind the cutoff and
the colour stage's time share."""
import json

from helpers import gridnerf, load_benchmark


def test_train_termination_reports_the_samples_behind_the_cutoff(tmp_path, one_cli_thread):
    run = tmp_path / "run"
    assert gridnerf("train", "--config", "tiny", "--steps", "40", "--no-progress", "--device", "cpu",
                    "--out", str(run))[0] == 0
    mod = load_benchmark("train_termination")
    out = tmp_path / "tt.json"
    assert mod.main(["--run", str(run), "--rays", "256", "--repeats", "2", "--device", "cpu", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["rays"] == 256 and res["marched_samples"] > 256 and res["card"].startswith("CPU")
    assert 0.0 <= res["behind_fraction"] <= 1.0 and 0 < res["colour_ms"] and 0 < res["colour_share"]
    assert abs(res["saving_bound"] - res["behind_fraction"] * res["colour_share"]) < 1e-12
    from gridnerf.cli import load_run
    from gridnerf.rundir import RunDir

    trainer = load_run(RunDir(run), "cpu")
    fractions = [mod.measure(trainer, 256, eps, 1)["behind_fraction"] for eps in (0.0, 0.5, 1.5)]
    assert fractions[0] == 0.0 and fractions[2] == 1.0  # T < 0 never, T < 1.5 always
    assert 0.0 <= fractions[1] <= 1.0
