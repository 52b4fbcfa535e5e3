"""`gridnerf bench --merge`: --methods bench folders from several calls joined into one bench.json, views.npz
and report.html; folders that do not compare are refused with one line and nothing written."""
import json

import pytest
from helpers import assert_error, gridnerf
from test_bench_methods import decoded_images, fake_bench

from gridnerf.bench_methods import load_views, save_views

pytestmark = pytest.mark.usefixtures("one_cli_thread")


def bench_folder(path, methods, budgets=None, **changes):
    """A folder as `bench --methods` leaves it (fake figures), methods' curves cut to `budgets`."""
    bench, images = fake_bench(methods)
    for m in bench["methods"].values():
        if budgets is not None:
            m["curve"] = [dict(p, budget=b, seconds=0.98 * b) for p, b in zip(m["curve"], budgets)]
    bench.update(changes)
    path.mkdir(parents=True)
    (path / "bench.json").write_text(json.dumps(bench))
    save_views(images, path / "views.npz")
    return path


def test_merge_joins_methods_and_one_method_s_points_from_two_runs(tmp_path):
    early = bench_folder(tmp_path / "nerf_early", ["nerf"], budgets=[10.0, 30.0, 60.0])
    late = bench_folder(tmp_path / "nerf_late", ["nerf"], budgets=[300.0])
    grids = bench_folder(tmp_path / "grids", ["nerf", "grid-dense", "grid"], commit="def5678")
    json_grids = json.loads((grids / "bench.json").read_text())
    json_grids["methods"].pop("nerf")
    (grids / "bench.json").write_text(json.dumps(json_grids))
    late_json = json.loads((late / "bench.json").read_text())
    late_json["methods"]["nerf"]["render"]["ms_per_view"] = 477.0  # the figures of the longest run win
    (late / "bench.json").write_text(json.dumps(late_json))
    out = tmp_path / "all"
    rc, stdout, err = gridnerf("bench", "--merge", early, late, grids, "--out", out)
    assert rc == 0, err
    bench = json.loads((out / "bench.json").read_text())
    assert list(bench["methods"]) == ["nerf", "grid-dense", "grid"]
    nerf = bench["methods"]["nerf"]
    assert [(p["budget"], p["run"]) for p in nerf["curve"]] == [(10, "nerf_early"), (30, "nerf_early"),
                                                                 (60, "nerf_early"), (300, "nerf_late")]
    assert nerf["runs"] == ["nerf_early", "nerf_late"] and nerf["render"]["ms_per_view"] == 477.0
    assert nerf["psnr"] == nerf["curve"][-1]["psnr"]
    assert bench["budgets"] == [1.0, 3.0, 10.0, 30.0, 60.0, 300.0]
    assert bench["commit"] == "abc1234+dirty, def5678" and bench["merged_from"] == ["nerf_early", "nerf_late", "grids"]
    assert bench["equal_psnr"]["seconds"] == nerf["curve"][-1]["seconds"]
    assert bench["time_to_psnr"]["grid"] == bench["methods"]["grid"]["curve"]
    html = (out / "report.html").read_text()
    assert len(decoded_images(html)) == 2 + 2 * (1 + 2 * 3)
    assert "merged from" in html and "300 s from nerf_late" in html
    assert list(load_views(out / "views.npz")["methods"]) == ["nerf", "grid-dense", "grid"]
    assert "nerf: 10 s" in stdout


def test_a_merged_folder_merges_again_keeping_the_runs_its_points_name(tmp_path):
    first = tmp_path / "first"
    early = bench_folder(tmp_path / "nerf_early", ["nerf"], budgets=[10.0, 30.0])
    late = bench_folder(tmp_path / "nerf_late", ["nerf"], budgets=[300.0], commit="def5678")
    assert gridnerf("bench", "--merge", early, late, "--out", first)[0] == 0
    grids = bench_folder(tmp_path / "grids", ["grid"], budgets=[2.0, 60.0], commit="0a1b2c3")
    out = tmp_path / "again"
    rc, _, err = gridnerf("bench", "--merge", first, grids, "--out", out)
    assert rc == 0, err
    bench = json.loads((out / "bench.json").read_text())
    nerf = bench["methods"]["nerf"]
    assert [(p["budget"], p["run"]) for p in nerf["curve"]] == [(10, "nerf_early"), (30, "nerf_early"),
                                                                 (300, "nerf_late")]
    assert nerf["runs"] == ["nerf_early", "nerf_late"]
    assert [p["run"] for p in bench["methods"]["grid"]["curve"]] == ["grids", "grids"]
    assert bench["merged_from"] == ["nerf_early", "nerf_late", "grids"]
    assert bench["commit"] == "abc1234+dirty, def5678, 0a1b2c3"
    assert bench["budgets"] == [2.0, 10.0, 30.0, 60.0, 300.0]


def test_a_run_cut_mid_method_keeps_its_points_and_merges_with_the_rest(tmp_path, monkeypatch):
    """A `--methods` run stopped during its second method (a device call's time limit) leaves bench.json with
    the first method whole and the second's points so far ("partial", no render figures) and views.npz; a
    later run of the second method's remaining budget merges with it into a finished method."""
    import gridnerf.bench_methods as bench_methods

    real = bench_methods.time_to_psnr

    def cut_in_multires(cfg, scene, budgets, eval_views=0, progress=None, **kw):
        def stop_after_first(point):
            progress(point)
            raise KeyboardInterrupt
        return real(cfg, scene, budgets, eval_views, progress=stop_after_first if cfg.field.encoding == "multires"
                    else progress, **kw)

    tiny = ["--scene", "sphere", "--config", "tiny", "--eval-views", "1", "--render-views", "1", "--repeats", "1",
            "--device", "cpu", "--method-set", "grid-multires:field.log2_table_size=10",
            "--method-set", "grid-multires:field.levels=4"]
    monkeypatch.setattr(bench_methods, "time_to_psnr", cut_in_multires)
    cut = tmp_path / "cut"
    rc, _, err = gridnerf("bench", "--methods", "grid,grid-multires", "--budgets", "0.3,0.6", *tiny, "--out", cut)
    assert rc != 0 and "Traceback" not in err
    monkeypatch.setattr(bench_methods, "time_to_psnr", real)
    bench = json.loads((cut / "bench.json").read_text())
    grid, multires = bench["methods"]["grid"], bench["methods"]["grid-multires"]
    assert "partial" not in grid and grid["render"]["ms_per_view"] > 0 and len(grid["curve"]) == 2
    assert multires["partial"] is True and "render" not in multires
    assert [p["budget"] for p in multires["curve"]] == [0.3] and multires["psnr"] == multires["curve"][0]["psnr"]
    assert bench["card"].startswith("CPU") and not (cut / "report.html").exists()
    assert list(load_views(cut / "views.npz")["methods"]) == ["grid"]
    rest = tmp_path / "rest"
    assert gridnerf("bench", "--methods", "grid-multires", "--budgets", "0.6", *tiny, "--out", rest)[0] == 0
    out = tmp_path / "all"
    rc, stdout, err = gridnerf("bench", "--merge", cut, rest, "--out", out)
    assert rc == 0, err
    merged = json.loads((out / "bench.json").read_text())["methods"]["grid-multires"]
    assert [(p["budget"], p["run"]) for p in merged["curve"]] == [(0.3, "cut"), (0.6, "rest")]
    assert "partial" not in merged and merged["render"]["ms_per_view"] > 0
    assert "grid-multires (cut)" not in (out / "report.html").read_text()
    # a cut method merged with nothing else stays cut, and the report says so
    other = tmp_path / "other"  # rest's run under another method's name
    other.mkdir()
    rest_json = json.loads((rest / "bench.json").read_text())
    rest_json["methods"] = {"grid-dense": rest_json["methods"]["grid-multires"]}
    (other / "bench.json").write_text(json.dumps(rest_json))
    views = load_views(rest / "views.npz")
    views["methods"] = {"grid-dense": views["methods"]["grid-multires"]}
    save_views(views, other / "views.npz")
    alone = tmp_path / "alone"
    assert gridnerf("bench", "--merge", cut, other, "--out", alone)[0] == 0
    assert json.loads((alone / "bench.json").read_text())["methods"]["grid-multires"]["partial"] is True
    assert "grid-multires (cut)" in (alone / "report.html").read_text()


def test_merge_refuses_folders_that_do_not_compare(tmp_path):
    a = bench_folder(tmp_path / "a", ["nerf", "grid"])
    out = tmp_path / "out"
    assert_error(gridnerf("bench", "--merge", a, bench_folder(tmp_path / "b", ["grid"], card="H200"), "--out", out),
                 "card", "do not compare")
    assert_error(gridnerf("bench", "--merge", a, bench_folder(tmp_path / "c", ["grid"], eval_views=200),
                          "--out", out), "eval_views")
    assert_error(gridnerf("bench", "--merge", a, bench_folder(tmp_path / "d", ["grid"]), "--out", out),
                 "grid's 1 s point", "both")
    e = bench_folder(tmp_path / "e", ["grid"], budgets=[100.0])
    ej = json.loads((e / "bench.json").read_text())
    ej["methods"]["grid"]["config"] = ["train.steps: 1 -> 2"]
    (e / "bench.json").write_text(json.dumps(ej))
    assert_error(gridnerf("bench", "--merge", a, e, "--out", out), "config differs")
    (tmp_path / "f").mkdir()
    assert_error(gridnerf("bench", "--merge", a, tmp_path / "f", "--out", out), "no bench.json")
    g = bench_folder(tmp_path / "g", ["grid"], budgets=[100.0])
    (g / "views.npz").unlink()
    assert_error(gridnerf("bench", "--merge", a, g, "--out", out), "views.npz")
    h = tmp_path / "h"
    h.mkdir()
    (h / "bench.json").write_text('{"scene": "x"}')
    assert_error(gridnerf("bench", "--merge", a, h, "--out", out), "--methods")
    assert_error(gridnerf("bench", "--merge", a, "--out", out), "at least two")
    assert_error(gridnerf("bench", "--merge", a, a, "--out", out), "twice")
    assert_error(gridnerf("bench", "--merge", a, g, "--out", a), "overwritten")
    assert_error(gridnerf("bench", "--merge", a, g, "--scene", "sphere", "--out", out), "--scene")
    assert not out.exists()
    assert json.loads((a / "bench.json").read_text())["methods"]["grid"]["curve"]  # inputs untouched
