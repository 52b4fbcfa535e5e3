"""gridnerf inspect / gridnerf.viz: numpy extraction (no pyvista), off-screen rendering of every --what
for a tiny trained run (really rendered: PNG of the requested size, not blank, the object's colour
present), --save matching `gridnerf export`, --html, downsampling notes and the missing-extra message."""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from gridnerf.errors import ConfigError, GridNerfError
from gridnerf.viz import MISSING_PYVISTA, require_pyvista
from gridnerf.viz import cameras, grids, sphere_map

W, H = 320, 240


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def trained():
    """The `tiny` preset (built-in sphere scene, 16^3 grid, occupancy grid on), 60 steps (~10 s on CPU)."""
    from gridnerf.cli.runs import quiet_warp
    from gridnerf.configfile import resolve_config
    from gridnerf.train import Trainer

    quiet_warp()
    cfg = resolve_config("tiny", ["train.steps=60", "occupancy.max_samples=16384", "train.device=cpu"])
    tr = Trainer(cfg)
    tr.train()
    return tr


@pytest.fixture(scope="module")
def level(trained):
    """A density level that the tiny run's density crosses (its default, ln 2 / voxel, may not be yet)."""
    vol = grids.density_volume(trained.field, max(trained.field.resolution), aabb=trained.aabb)
    return 0.5 * float(vol.values.max())


@pytest.fixture(scope="module")
def run_dir(trained, tmp_path_factory):
    """The trained tiny run saved as a run directory (config.toml + checkpoint.pt), for the CLI."""
    from gridnerf.checkpoint import save_checkpoint
    from gridnerf.rundir import RunDir

    rd = RunDir(tmp_path_factory.mktemp("runs") / "tiny").create(trained.cfg)
    save_checkpoint(trained, rd.checkpoint_path)
    return rd.path


@pytest.fixture
def no_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


# --------------------------------------------------------------------------- colour checks

def _hsv(img: np.ndarray) -> np.ndarray:
    from matplotlib.colors import rgb_to_hsv

    return rgb_to_hsv(img[..., :3].astype(np.float64) / 255.0)


def _hex_hue(colour: str) -> float:
    from matplotlib.colors import rgb_to_hsv, to_rgb

    return float(rgb_to_hsv(np.array(to_rgb(colour)))[0]) * 360.0


def _cmap_hues(name: str) -> np.ndarray:
    """Hues (degrees) of the saturated entries of a colormap."""
    from matplotlib import colormaps

    lut = colormaps[name](np.linspace(0, 1, 64))[:, :3]
    hsv = _hsv((lut * 255)[None])[0]
    return hsv[hsv[:, 1] > 0.25, 0] * 360.0


def colour_fraction(img: np.ndarray, hues, tol: float = 14.0, min_sat: float = 0.3, min_val: float = 0.15) -> float:
    """Fraction of pixels of a hue within tol degrees of one of `hues` (saturated, not too dark): shading
    scales a colour and blending with the white background or a white highlight desaturates it, but
    neither moves its hue."""
    hsv = _hsv(img).reshape(-1, 3)
    ok = (hsv[:, 1] >= min_sat) & (hsv[:, 2] >= min_val)
    h = hsv[ok, 0][:, None] * 360.0
    d = np.abs(h - np.asarray(hues, dtype=np.float64)[None])
    near = (np.minimum(d, 360.0 - d) <= tol).any(1)
    return float(near.sum()) / hsv.shape[0]


def read_png(path) -> np.ndarray:
    import imageio.v3 as iio

    return iio.imread(path)


def assert_rendered(path, hues, min_fraction=0.002, **kw):
    img = read_png(path)
    assert img.shape[:2] == (H, W), f"{path}: {img.shape[1]}x{img.shape[0]}, asked for {W}x{H}"
    rgb = img[..., :3].astype(np.float64)
    assert rgb.std() > 8.0, f"{path}: blank (pixel std {rgb.std():.2f})"
    frac = colour_fraction(img, hues, **kw)
    assert frac >= min_fraction, f"{path}: only {100 * frac:.3f}% pixels of the expected colour"
    return img


def test_colour_check_rejects_blank_and_foreign_images():
    white = np.full((H, W, 3), 255, np.uint8)
    assert colour_fraction(white, _cmap_hues("viridis")) == 0.0
    red = np.zeros((H, W, 3), np.uint8)
    red[..., 0] = 200
    assert colour_fraction(red, [_hex_hue("#1f77b4")]) == 0.0
    assert colour_fraction(red, [_hex_hue("#d62728")]) == 1.0


# --------------------------------------------------------------------------- grids (no pyvista)

def test_downsample_factor_and_modes():
    assert grids.downsample_factor((16, 16, 16), 4096) == 1
    assert grids.downsample_factor((16, 16, 16), 4095) == 2
    assert grids.downsample_factor((17, 16, 16), 512) == 3  # ceil(17/2) * 8 * 8 > 512
    occ = np.zeros((8, 8, 8), bool)
    occ[3, 4, 5] = True
    v = grids.Volume(occ, (0, 0, 0), (0.125,) * 3, "cell", "occupied")
    d = grids.downsample(v, 64, "max")
    assert d.factor == 2 and d.shape == (4, 4, 4) and d.values.sum() == 1 and d.values[1, 2, 2]
    np.testing.assert_allclose(d.bounds, v.bounds)
    pts = grids.Volume(np.arange(64, dtype=np.float32).reshape(4, 4, 4), (0, 0, 0), (1, 1, 1))
    m = grids.downsample(pts, 8, "mean")
    assert m.shape == (2, 2, 2) and m.factor == 2
    np.testing.assert_allclose(m.origin, [0.5, 0.5, 0.5])
    assert m.values[0, 0, 0] == pytest.approx(np.mean([0, 1, 4, 5, 16, 17, 20, 21]))
    note = grids.downsample_note(pts, m, "density", 8)
    assert "downsampled by 2" in note and "4x4x4" in note and "2x2x2" in note
    assert grids.downsample_note(pts, pts, "density", 8) is None


def test_voxel_mesh_counts_only_boundary_faces():
    occ = np.zeros((3, 3, 3), bool)
    occ[1, 1, 1] = True
    v = grids.Volume(occ, (0, 0, 0), (1.0, 1.0, 1.0), "cell", "occupied")
    m = grids.voxel_mesh(v)
    assert m.faces.shape == (12, 3)
    np.testing.assert_allclose(m.vertices.min(0), [1, 1, 1])
    np.testing.assert_allclose(m.vertices.max(0), [2, 2, 2])
    centre = np.array([1.5, 1.5, 1.5])
    f = m.faces
    tri_centre = m.vertices[f].mean(1)
    assert ((tri_centre - centre) * m.normals[f[:, 0]]).sum(1).min() > 0  # normals point outwards
    occ[1, 1, 2] = True
    assert grids.voxel_mesh(v).faces.shape == (20, 3)  # the shared face is gone from both cubes


def test_frusta_follow_the_opengl_convention():
    from gridnerf.data.types import Cameras

    c2w = torch.eye(4)[None]
    cams = Cameras(c2w, torch.tensor([[100.0, 100.0, 50.0, 40.0]]), 100, 80)
    fr = cameras.camera_frusta(cams, depth=2.0)
    tl, tr, br, bl = fr.corners[0]
    np.testing.assert_allclose(fr.forward[0], [0, 0, -1])
    assert np.allclose(fr.corners[0][:, 2], -2.0)
    np.testing.assert_allclose(tl, [-1.0, 0.8, -2.0])  # image top-left: -x, +y in an OpenGL camera
    np.testing.assert_allclose(br, [1.0, -0.8, -2.0])
    assert fr.up[0][:, 1].max() > tl[1]  # the up marker stands above the top edge


def test_frusta_of_procedural_cameras_look_at_the_box(trained):
    fr = cameras.camera_frusta(trained.scene.train.cameras, aabb=trained.aabb,
                             images=trained.scene.train.images, thumb_size=16)
    to_centre = -fr.centres / np.linalg.norm(fr.centres, axis=1, keepdims=True)
    assert (fr.forward * to_centre).sum(1).min() > 0.999
    assert fr.images.shape[1:] == (16, 16, 3) and fr.images.dtype == np.uint8
    assert fr.depth == pytest.approx(cameras.default_frustum_depth(fr.centres, trained.aabb))


def test_feature_pca_finds_the_dominant_direction():
    res, F = 8, 6
    x = np.linspace(-1, 1, res)
    grid = np.zeros((res, res, res, F), np.float32)
    grid[..., 2] = x[:, None, None]                       # varies along x only
    grid[..., 4] = 0.01 * np.random.default_rng(0).standard_normal((res, res, res))
    pca = grids.feature_pca(grid, aabb=np.array([[-1.0] * 3, [1.0] * 3]))
    assert pca.explained[0] > 0.99
    assert abs(pca.components[0, 2]) > 0.99
    r = pca.rgb.values[..., 0]
    assert r.shape == (res, res, res) and 0.0 <= r.min() and r.max() <= 1.0
    assert np.all(np.diff(r.mean((1, 2))) >= 0)           # monotone along x (sign fixed)


def test_occupancy_levels_of_the_occupancy_grid():
    from gridnerf.occupancy import OccupancyGrid

    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    est = OccupancyGrid(aabb, resolution=16, levels=3)
    g = torch.Generator().manual_seed(0)
    est.density = torch.rand(16, 16, 16, generator=g) ** 8 * 10
    est.threshold = torch.tensor([1.0])
    est._set_occupied(est.density > est.threshold)
    levels = grids.occupancy_levels(est)
    assert [lv.occupied.shape for lv in levels] == [(16, 16, 16), (8, 8, 8), (4, 4, 4)]
    fine = levels[0].occupied.values
    np.testing.assert_array_equal(fine, est.density.numpy() > 1.0)
    coarse = fine.reshape(8, 2, 8, 2, 8, 2).any(axis=(1, 3, 5))
    np.testing.assert_array_equal(levels[1].occupied.values, coarse)
    d4 = est.density.numpy().reshape(4, 4, 4, 4, 4, 4).max(axis=(1, 3, 5))
    np.testing.assert_allclose(levels[2].density.values, d4)
    for lv in levels:
        np.testing.assert_allclose(lv.occupied.bounds, aabb.numpy())


def test_unpack_bitfield_matches_the_twin():
    from gridnerf.twins import build_bitfield_torch

    d = torch.rand(6, 5, 7, generator=torch.Generator().manual_seed(1))
    bits = build_bitfield_torch(d, torch.tensor([0.7]), 3)
    shapes = grids.level_shapes((6, 5, 7), 3)
    assert shapes == [(6, 5, 7), (3, 3, 4), (2, 2, 2)]
    lv = grids.unpack_bitfield(bits, shapes)
    np.testing.assert_array_equal(lv[0], (d > 0.7).numpy())


def test_visibility_map_of_a_half_space():
    sm = sphere_map.visibility_map(lambda x, w: (w[:, 2] > 0).float(), (0, 0, 0), n_lat=9, n_lon=17)
    assert sm.values.shape == (9, 17)
    np.testing.assert_allclose(np.linalg.norm(sm.directions, axis=-1), 1.0)
    assert sm.values[:4].min() == 1.0 and sm.values[5:].max() == 0.0  # upper hemisphere visible


def test_isosurface_of_a_ball_and_missing_level():
    x = np.linspace(-1, 1, 33)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    vol = grids.Volume(10.0 * (X ** 2 + Y ** 2 + Z ** 2 < 0.25), (-1, -1, -1), (x[1] - x[0],) * 3)
    mesh = grids.isosurface(vol, 5.0)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(r.mean() - 0.5) < 0.05
    with pytest.raises(GridNerfError, match="--threshold"):
        grids.isosurface(vol, 50.0)


# --------------------------------------------------------------------------- off-screen rendering

def _scenes():
    require_pyvista()
    from gridnerf.viz import scenes

    return scenes


CASES = {
    "occupancy": ({}, lambda s: _cmap_hues(s.OCCUPANCY_CMAP)),
    "density": ({}, lambda s: _cmap_hues(s.DENSITY_CMAP)),
    "isosurface": ({"cameras": True}, lambda s: [_hex_hue(s.SURFACE_COLOUR)]),
    "features": ({}, lambda s: _cmap_hues(s.SLICE_CMAP)),
    "cameras": ({"thumbnails": True}, lambda s: [_hex_hue(s.FRUSTUM_COLOUR)]),
    "visibility": ({}, lambda s: _cmap_hues(s.VISIBILITY_CMAP)),
}


@pytest.mark.parametrize("what", list(CASES))
def test_render_each_view_off_screen(trained, level, tmp_path, what, no_display):
    from gridnerf.viz.command import inspect

    scenes = _scenes()
    kw, hues = CASES[what]
    png = tmp_path / f"{what}.png"
    res = inspect(trained, what, screenshot=png, window_size=(W, H), threshold=level, **kw, log=lambda s: None)
    assert res.screenshot == png and png.is_file()
    img = assert_rendered(png, hues(scenes), min_sat=0.2 if what == "density" else 0.3)
    assert res.image.shape[:2] == (H, W)
    if what in ("cameras", "isosurface"):  # the up markers of the frusta
        assert colour_fraction(img, [_hex_hue(scenes.UP_COLOUR)]) > 0.0005
    if what == "isosurface":
        assert colour_fraction(img, [_hex_hue(scenes.FRUSTUM_COLOUR)]) > 0.0005
    if what == "features":  # the PCA colours fill the left view
        left = _hsv(img[:, : W // 2]).reshape(-1, 3)
        assert (left[:, 1] > 0.15).mean() > 0.02


def test_visibility_view_shows_the_head_relight_uses(trained, tmp_path, monkeypatch):
    """RUN/visibility.pt (what `gridnerf relight` reads; `gridnerf distill` replaces it) wins over the
    checkpoint's joint head; without the file the joint head is shown."""
    from types import SimpleNamespace

    from gridnerf.config import VisibilityConfig
    from gridnerf.visibility import head_from_config, save_head
    from gridnerf.viz.views import visibility_head

    vc = VisibilityConfig(resolution=6, feat_dim=3, hidden=16, layers=2, probe_samples=0)
    torch.manual_seed(0)
    joint, distilled = head_from_config(vc, trained.aabb), head_from_config(vc, trained.aabb)
    monkeypatch.setattr(trained, "visibility", SimpleNamespace(head=joint), raising=False)
    head, source = visibility_head(trained, tmp_path)
    assert head is joint and source == "joint"
    save_head(distilled, vc, tmp_path / "visibility.pt")
    head, source = visibility_head(trained, tmp_path)
    assert source == "visibility.pt"
    x = torch.rand(20, 3) * 0.5
    w = torch.nn.functional.normalize(torch.randn(20, 3), dim=-1)
    assert torch.equal(head(x, w)[0], distilled(x, w)[0]) and not torch.equal(head(x, w)[0], joint(x, w)[0])


def test_visibility_shows_the_nerv_head_beside_the_march(trained, tmp_path, monkeypatch, no_display):
    from types import SimpleNamespace

    from gridnerf.visibility import VisibilityHead
    from gridnerf.viz.command import inspect

    scenes = _scenes()
    head = VisibilityHead(trained.aabb, resolution=8, feat_dim=4, hidden=16, layers=2)
    monkeypatch.setattr(trained, "visibility", SimpleNamespace(head=head), raising=False)
    png = tmp_path / "vis.png"
    res = inspect(trained, "visibility", point=(0.1, 0.0, 0.2), screenshot=png, window_size=(W, H),
                  log=lambda s: None)
    assert not any("no visibility head" in n for n in res.notes)
    img = assert_rendered(png, _cmap_hues(scenes.VISIBILITY_CMAP))
    third = _hsv(img[:, 2 * W // 3:]).reshape(-1, 3)
    assert (third[:, 1] > 0.2).mean() > 0.01  # the head's sphere fills the third view
    with pytest.raises(GridNerfError, match="outside the scene box"):
        inspect(trained, "visibility", point=(5.0, 0.0, 0.0), screenshot=png, log=lambda s: None)


def test_render_widgets_and_all_levels(trained, level, tmp_path, no_display):
    """The interactive window's widgets (sliders) build, here on an off-screen plotter."""
    from gridnerf.viz.command import inspect

    scenes = _scenes()
    for what in ("features", "isosurface"):
        png = tmp_path / f"{what}-widgets.png"
        inspect(trained, what, screenshot=png, window_size=(W, H), threshold=level, interactive=True,
                axis="z" if what == "features" else "all", log=lambda s: None)
        assert_rendered(png, _cmap_hues(scenes.SLICE_CMAP) if what == "features" else [_hex_hue(scenes.SURFACE_COLOUR)])
    png = tmp_path / "all.png"
    inspect(trained, "occupancy", level="all", screenshot=png, window_size=(W, H), log=lambda s: None)
    assert_rendered(png, _cmap_hues(scenes.OCCUPANCY_CMAP))


def _build(trained, what, **kw):
    from gridnerf.viz.command import DEFAULT_MAX_CELLS
    from gridnerf.viz.views import View

    opts = dict(off_screen=True, window_size=(W, H), level=None, threshold=None, save=None, cameras=False,
                thumbnails=False, split="train", slice_at=0.5, axis="all", point=None, colour="solid",
                widgets=True)
    opts.update(kw)
    view = View(trained, DEFAULT_MAX_CELLS, None, lambda s: None)
    return getattr(view, what)(_scenes(), **opts)


def test_sliders_move_the_slices_and_the_level(trained, level, no_display):
    for what, kw, event, value in (("features", {}, "InteractionEvent", 0.1),
                                   ("isosurface", {"threshold": level}, "EndInteractionEvent", None)):
        pl = _build(trained, what, **kw)
        try:
            before = pl.screenshot(return_img=True)
            sliders = getattr(getattr(pl, "widgets", None), "slider_widgets", None) or pl.slider_widgets
            assert sliders, f"{what}: no slider"
            for w in sliders:
                rep = w.GetRepresentation()
                rep.SetValue(value if value is not None else 0.5 * (rep.GetMinimumValue() + rep.GetValue()))
                w.InvokeEvent(event)
            after = pl.screenshot(return_img=True)
            assert np.abs(after.astype(int) - before.astype(int)).sum() > 0, f"{what}: sliders changed nothing"
        finally:
            pl.close()


def test_large_grids_are_downsampled_with_a_note(trained, tmp_path, capsys, no_display):
    from gridnerf.viz.command import inspect

    _scenes()
    n = max(trained.field.resolution)
    png = tmp_path / "d.png"
    res = inspect(trained, "density", screenshot=png, window_size=(W, H), max_cells=(n // 2) ** 3)
    err = capsys.readouterr().err
    assert any("downsampled by 2" in line for line in res.notes)
    assert "downsampled by 2" in err and f"{n}x{n}x{n}" in err
    assert read_png(png).shape[:2] == (H, W)


def test_bad_requests_say_what_is_wrong(trained, tmp_path, no_display):
    from gridnerf.viz.command import inspect

    _scenes()
    with pytest.raises(GridNerfError, match="has 1 level"):
        inspect(trained, "occupancy", level=3, screenshot=tmp_path / "x.png")
    with pytest.raises(ConfigError, match=r"\.vti"):
        inspect(trained, "density", save=tmp_path / "x.ply", screenshot=tmp_path / "x.png")
    with pytest.raises(ConfigError, match="nothing|no grid"):
        inspect(trained, "visibility", save=tmp_path / "x.vti", screenshot=tmp_path / "x.png")
    with pytest.raises(GridNerfError, match="never crosses"):
        inspect(trained, "isosurface", threshold=1e9, screenshot=tmp_path / "x.png")
    with pytest.raises(GridNerfError, match="--screenshot"):
        inspect(trained, "density")  # no display and nowhere to write


def test_html_export_or_a_clear_message(trained, tmp_path, no_display):
    from gridnerf.viz.command import inspect

    scenes = _scenes()
    pl = scenes.new_plotter(True, (W, H))
    supported = scenes.html_exporter(pl) is not None
    pl.close()
    out = tmp_path / "v.html"
    if supported:
        inspect(trained, "density", html=out, log=lambda s: None)
        assert out.is_file() and out.stat().st_size > 1000
    else:
        with pytest.raises(GridNerfError, match="pip install trame-pyvista"):
            inspect(trained, "density", html=out, log=lambda s: None)
        assert not out.exists()


def test_saves_match_gridnerf_export(trained, level, tmp_path, no_display):
    from gridnerf import export as ex
    from gridnerf.viz.command import inspect

    pv = _scenes().pv
    png = tmp_path / "x.png"
    ply = tmp_path / "inspect.ply"
    inspect(trained, "isosurface", threshold=level, save=ply, screenshot=png, log=lambda s: None)
    res = max(trained.field.resolution)
    grid = ex.sample_density(trained.field, trained.aabb, res)
    mesh = ex.marching_cubes(grid, level)
    ex.color_vertices(trained.field, mesh, trained.device)
    ex.write_ply(mesh, tmp_path / "export.ply")
    assert ply.read_bytes() == (tmp_path / "export.ply").read_bytes()

    vti = tmp_path / "density.vti"
    inspect(trained, "density", save=vti, screenshot=png, log=lambda s: None)
    occ = ex.occupancy_from_density(grid.density, trained.eval_step_size, trained.cfg.occupancy.threshold)
    ex.write_vti(tmp_path / "export.vti", grid, {"density": grid.density, "occupancy": occ})
    assert vti.read_bytes() == (tmp_path / "export.vti").read_bytes()

    ovti = tmp_path / "occ.vti"
    inspect(trained, "occupancy", save=ovti, screenshot=png, log=lambda s: None)
    img = pv.read(ovti)
    assert tuple(img.dimensions) == trained.estimator.resolution
    got = img.point_data["occupied"].reshape(img.dimensions, order="F").astype(bool)
    np.testing.assert_array_equal(got, trained.estimator.occupied(0).numpy())

    oply = tmp_path / "occ.ply"
    inspect(trained, "occupancy", save=oply, screenshot=png, log=lambda s: None)
    assert len(ex.read_ply(oply).faces) > 0

    fvti = tmp_path / "features.vti"
    inspect(trained, "features", save=fvti, screenshot=png, log=lambda s: None)
    img = pv.read(fvti)
    F = trained.field.grid.shape[3]
    assert {f"feature_{c:02d}" for c in range(F)} <= set(img.point_data.keys())
    np.testing.assert_allclose(img.point_data["feature_00"].reshape(img.dimensions, order="F"),
                               trained.field.grid[..., 0].detach().numpy())

    cply = tmp_path / "cams.ply"
    inspect(trained, "cameras", save=cply, screenshot=png, log=lambda s: None)
    assert len(ex.read_ply(cply).vertices) == 8 * len(trained.scene.train)


# --------------------------------------------------------------------------- the command line

def test_cli_inspect_writes_a_png_without_a_display(run_dir, level, tmp_path, capsys, no_display):
    from gridnerf.cli import main

    scenes = _scenes()
    rc = main(["inspect", str(run_dir), "--what", "isosurface", "--threshold", str(level),
               "--window-size", f"{W}x{H}"])
    err = capsys.readouterr().err
    assert rc == 0, err
    png = run_dir / "inspect" / "isosurface.png"
    assert "no display" in err and str(png) in err
    assert_rendered(png, [_hex_hue(scenes.SURFACE_COLOUR)])
    out = tmp_path / "occ.png"
    rc = main(["inspect", str(run_dir), "--what", "occupancy", "--level", "0", "--screenshot", str(out),
               "--window-size", f"{W}x{H}", "--save", str(tmp_path / "occ.vti")])
    assert rc == 0, capsys.readouterr().err
    assert_rendered(out, _cmap_hues(scenes.OCCUPANCY_CMAP))
    assert (tmp_path / "occ.vti").is_file()


def test_cli_inspect_usage_errors(run_dir, tmp_path, capsys, no_display):
    from gridnerf.cli import main

    assert main(["inspect", str(run_dir), "--what", "density", "--save", str(tmp_path / "d.ply")]) == 2
    assert ".vti" in capsys.readouterr().err
    assert main(["inspect", str(run_dir), "--window-size", "big"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    assert main(["inspect", str(tmp_path / "nope")]) == 2
    assert "not found" in capsys.readouterr().err


def test_no_opengl_is_a_clear_error_not_a_crash(tmp_path):
    """Without a display, EGL device or OSMesa, VTK would segfault; inspect says what to install."""
    import os
    import subprocess

    _scenes()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["__EGL_VENDOR_LIBRARY_FILENAMES"] = str(tmp_path / "no-vendor.json")  # glvnd finds no EGL driver
    code = ("from gridnerf.errors import GridNerfError\nfrom gridnerf.viz import scenes\n"
            "try:\n    scenes.check_offscreen_gl()\nexcept GridNerfError as e:\n    print('ERR', e)\n"
            "else:\n    print('OK')\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    if out.stdout.startswith("OK"):
        pytest.skip("an OpenGL stays usable here without glvnd's EGL vendor (OSMesa, or a non-glvnd EGL)")
    from gridnerf.viz.scenes import NO_OFFSCREEN_GL

    assert out.stdout.strip() == f"ERR {NO_OFFSCREEN_GL}"
    assert "libegl1 libegl-mesa0 libgl1-mesa-dri" in NO_OFFSCREEN_GL


def test_missing_viz_extra_names_it(run_dir, monkeypatch, capsys):
    from gridnerf.cli import main

    monkeypatch.setitem(sys.modules, "pyvista", None)  # `import pyvista` now raises ImportError
    with pytest.raises(GridNerfError) as e:
        require_pyvista()
    assert str(e.value) == MISSING_PYVISTA == "pyvista is not installed: pip install 'gridnerf[viz]'"
    assert main(["inspect", str(run_dir), "--what", "density"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"gridnerf: error: {MISSING_PYVISTA}"
    with pytest.raises(SystemExit) as ex:  # the help needs no pyvista
        from gridnerf.cli import build_parser

        build_parser().parse_args(["inspect", "--help"])
    assert ex.value.code == 0
    assert "--what" in capsys.readouterr().out
