"""benchmarks/sweep.py on a tiny Blender dataset (CPU): a time-to-PSNR point per variant and budget, the
settings it ran with, and --best naming the winner's overrides."""
import io
import json
from contextlib import redirect_stdout

from helpers import load_benchmark, make_blender


def test_sweep_records_each_variant_and_best_names_the_winner(tmp_path, one_torch_thread):
    data = make_blender(tmp_path / "data", n_train=3, n_test=2)
    sweep = load_benchmark("sweep")
    out = tmp_path / "sweep.json"
    with redirect_stdout(io.StringIO()):
        assert sweep.main(["--data", str(data), "--config", "tiny", "--budgets", "0.3,0.6", "--eval-views", "1",
                           "--variant", "base:", "--variant", "few:train.batch_rays=64;train.steps=5",
                           "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["config"] == "tiny" and res["budgets"] == [0.3, 0.6] and res["eval_views"] == 1
    assert set(res["variants"]) == {"base", "few"}
    assert res["variants"]["few"]["sets"] == ["train.batch_rays=64", "train.steps=5"]
    for entry in res["variants"].values():
        assert [p["budget"] for p in entry["points"]] == [0.3, 0.6]
        assert all(p["steps"] > 0 and p["samples_per_second"] > 0 for p in entry["points"])
    assert res["variants"]["few"]["points"][-1]["steps"] == 5  # its own schedule, not the preset's
    best = max(res["variants"].values(), key=lambda v: v["points"][-1]["psnr"])
    printed = io.StringIO()
    with redirect_stdout(printed):
        assert sweep.main(["--best", str(out)]) == 0
    assert printed.getvalue().split() == [w for s in best["sets"] for w in ("--set", s)]
