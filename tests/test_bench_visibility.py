"""benchmarks/bench_visibility.py end to end on the analytic scene (tiny sizes): its JSON contract, and
that its two brute-force marches (baked grid, field) agree with each other."""
import json
import math

import pytest
from helpers import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_visibility")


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


def test_field_march_runs_no_colour_net(bench, device):
    """The brute-force field march decodes density once a sample (render_rays' decoded path for a
    VoxelField) and never runs the colour MLP; it equals a march through a field that has only density."""
    import torch

    from gridnerf.field import VoxelField
    from gridnerf.occupancy import OccupancyGrid

    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], device=device)
    field = VoxelField(aabb, 12, feat_dim=8, hidden=16, geo_feat_dim=7, density_shift=1.0, init_scale=1.0).to(device)
    grid = OccupancyGrid(aabb, resolution=8, levels=2, early_stop_eps=1e-4).to(device)
    calls, density_calls = [], []
    field.color_net.register_forward_hook(lambda *a: calls.append(1))
    field.density_net.register_forward_hook(lambda *a: density_calls.append(1))
    x = (torch.rand(500, 3, device=device) * 2 - 1) * 0.9
    w = torch.nn.functional.normalize(torch.randn(500, 3, device=device), dim=-1)

    class DensityField:  # no decode/color: render_rays' two-pass path
        def query(self, xs, d):
            sigma = field.density(xs)
            return sigma, sigma.new_zeros(sigma.shape[0], 3)

        density = staticmethod(field.density)

    with torch.no_grad():
        v, d = bench.field_march(field, aabb, 0.02, grid, 256)(x, w)
        once = len(density_calls)  # two chunks of 256 rays, one density pass each
        v2, d2 = bench.field_march(DensityField(), aabb, 0.02, grid, 256)(x, w)
    assert not calls
    assert once == 2 and len(density_calls) - once == 4  # the two-pass path: early-stop test, then query
    torch.testing.assert_close(v, v2, atol=1e-6, rtol=0)
    torch.testing.assert_close(d, d2, atol=1e-5, rtol=0)
    assert float(v.min()) < 0.5 < float(v.max())
