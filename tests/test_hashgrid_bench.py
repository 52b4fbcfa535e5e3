"""benchmarks/hashgrid_bench.py on a tiny batch (CPU): its JSON names every timing it promises, the backward
over each requested run included, for spread and packed samples."""
import io
import json
from contextlib import redirect_stdout

import pytest
import torch
from helpers import load_benchmark


@pytest.mark.parametrize("spacing", ["0", "0.0017"])
def test_hashgrid_bench_times_forward_backward_and_each_run(tmp_path, one_torch_thread, spacing):
    bench = load_benchmark("hashgrid_bench")
    out = tmp_path / "hashgrid.json"
    printed = io.StringIO()
    with redirect_stdout(printed):
        assert bench.main(["--rays", "8", "--per-ray", "5", "--repeats", "1", "--runs", "1,3", "--spacing", spacing,
                           "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["device"] == "cpu" and res["samples"] == 40 and res["levels"] == 16
    assert res["spacing"] == float(spacing) and res["default_run"] == 8
    for key in ("forward_ms", "backward_ms", "backward_run1_ms", "backward_run3_ms", "backward_padded_ms"):
        assert res[key] > 0, key
    assert "backward_run3_ms" in printed.getvalue()
    points = bench.ray_batch(8, 5, torch.device("cpu"), float(spacing))
    assert points.shape == (40, 3) and 0 <= float(points.min()) and float(points.max()) <= 1
    steps = (points.view(8, 5, 3)[:, 1:] - points.view(8, 5, 3)[:, :-1]).norm(dim=-1)
    if float(spacing) > 0:  # packed: consecutive samples of a ray `spacing` apart (inside the box)
        inside = ((points > 0) & (points < 1)).all(-1).view(8, 5)
        both = inside[:, 1:] & inside[:, :-1]
        assert both.any() and float((steps[both] - 0.0017).abs().max()) < 1e-6
