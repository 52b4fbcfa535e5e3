"""benchmarks/bench_visibility.py end to end on the analytic scene (tiny sizes): its JSON contract, and
that its two brute-force marches (baked grid, field) agree with each other."""
import importlib.util
import json
import math
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_visibility.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_visibility", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_visibility_reports_head_grid_and_field_marches(bench, tmp_path, one_torch_thread):
    out = tmp_path / "vis.json"
    res = bench.main(["--pairs", "400", "--steps", "30", "--batch", "512", "--views", "1", "--image", "12",
                      "--repeat", "1", "--grid-resolution", "40", "--head-resolution", "8", "--device", "cpu",
                      "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert res["pairs"] == 400 and res["distill_steps"] == 30
    for key in ("head_queries_per_s", "march_per_s", "field_march_per_s", "speedup", "speedup_vs_field_march"):
        assert math.isfinite(res[key]) and res[key] > 0, key
    # the baked 40^3 grid stands in for the analytic field: their visibilities nearly agree
    assert res["grid_vs_field_mean_abs_v"] < 0.05
    # a 30-step head is rough but not random
    assert 0 < res["mean_abs_v"] < 0.5 and 0 <= res["head_vs_field_mean_abs_v"] < 0.5
    assert len(res["relit_psnr_head_vs_march"]) == 1
