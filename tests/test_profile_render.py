"""benchmarks/profile_render.py on a tiny CPU run: its JSON names the time per view, the host syncs of one
view's render and the traced ops."""
import json
import math

import pytest

import gridnerf.bench
from helpers import cpu_synchronising_calls, load_benchmark, train_tiny


def test_profile_render_reports_time_and_trace(tmp_path, one_cli_thread, monkeypatch):
    # torch's sync debug mode only exists on CUDA: the CPU guard reports the syncs here instead
    monkeypatch.setattr(gridnerf.bench, "synchronising_calls", cpu_synchronising_calls)
    run = train_tiny(tmp_path / "run", 10)
    mod = load_benchmark("profile_render")
    out = tmp_path / "profile.json"
    assert mod.main(["--run", str(run), "--views", "1", "--chunk", "300", "--device", "cpu", "--out", str(out),
                     "--variant", "rounds:round_samples=2", "--variant", "half:mlp_dtype=bfloat16;chunk=200"]) == 0
    res = json.loads(out.read_text())
    for bad in ("half:mlp_dtype=fp16", "c:chunk=0", "r:round_samples=x"):  # refused before any rendering
        with pytest.raises(SystemExit):
            mod.main(["--run", str(run), "--device", "cpu", "--variant", bad])
    rows = res["variants"]
    assert set(rows) == {"as_run", "rounds", "half"}
    assert rows["rounds"]["kept_per_ray"] == rows["as_run"]["kept_per_ray"]  # rounds keep the same samples
    assert rows["rounds"]["marched_per_ray"] <= rows["as_run"]["marched_per_ray"]
    assert abs(rows["half"]["psnr"] - rows["as_run"]["psnr"]) < 0.05 and rows["half"]["ms_per_view"] > 0
    assert res["views"] == 1 and res["chunk"] == 300
    # the 32x32 view: planning its chunks by sample count reads the march's total and the cuts once
    # (render.plan_chunks), then 4 chunks of <= 300 rays each sync twice, for the march's sample count and
    # the gather of the kept samples (gridnerf/occupancy.py), and nothing else does
    plan = ["host sync: __int__", "host sync: tolist"]
    assert res["syncs"] == plan + ["host sync: __int__", "host sync: nonzero"] * 4 and res["syncs_per_view"] == 10
    assert math.isfinite(res["ms_per_view"]) and res["ms_per_view"] > 0
    assert "_Trilinear" in res["table"] and "_Composite" in res["table"]
