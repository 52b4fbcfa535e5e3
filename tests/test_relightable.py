"""Relightable procedural scenes (ground truth with true shadows) and relightable training end to end."""
import math

import pytest
import torch
from gridnerf.scenes.analytic import Primitive
from gridnerf.scenes.relightable import (AlbedoScene, GroundTruthSurface, make_relightable_scene, relightable_field,
                                       shade_true, true_surface, true_visibility)
from gridnerf.scenes.analytic import fibonacci_sphere, look_at
from gridnerf.metrics import psnr
from gridnerf.relight import (Light, RelightTrainConfig, RelightTrainer, SdfRelightField, ShadingDistiller,
                              density_normals, direct_light, directional_light, march_visibility, relight_view,
                              signed_distance_from_solid, train_relightable, view_surfaces, visibility_hull)
from gridnerf.twins import box_chord, constant_chord_closed_form, sphere_chord
from gridnerf.visibility import MarchGrid, VisibilityHead

AABB = torch.tensor([[-1.0] * 3, [1.0] * 3])


# One torch thread (the training tests are many small ops; two threads on a shared 2-core machine ran
# them ~3x slower).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_scene():
    return make_relightable_scene("pair", resolution=16, n_train=4, n_test=2)


def _down_rays(xy):
    o = torch.tensor([[x, y, 2.0] for x, y in xy])
    return o, torch.tensor([[0.0, 0.0, -1.0]]).expand_as(o).contiguous()


def test_cast_shadow_is_darker_than_the_same_surface_lit():
    """Two slab points seen from straight above, same normal and albedo: the one behind the sphere
    (towards -x of it, light from +x at 45 degrees) gets only the ambient term."""
    f = relightable_field("pair")
    step = 2.0 * math.sqrt(3.0) / 256
    o, d = _down_rays([(-0.5, 0.0), (0.5, 0.0)])
    surf = true_surface(f, o, d, AABB, step)
    assert float(surf.opacity.min()) > 0.99
    torch.testing.assert_close(surf.normal, torch.tensor([[0.0, 0.0, 1.0]] * 2), atol=1e-3, rtol=0)
    torch.testing.assert_close(surf.albedo[0], surf.albedo[1])
    light = directional_light(45.0, 0.0, 0.85)
    rgb = shade_true(surf, light, true_visibility(f, AABB, step), bias=0.1, ambient=0.15, background=torch.ones(3))
    shadow, lit = rgb[0], rgb[1]
    assert (shadow < 0.5 * lit).all(), (shadow, lit)
    torch.testing.assert_close(shadow, 0.15 * surf.albedo[0], atol=5e-3, rtol=0)  # V ~ 0: ambient only
    torch.testing.assert_close(lit, surf.albedo[1] * (0.15 + 0.85 * math.cos(math.radians(45.0))), atol=0.02, rtol=0)


@pytest.mark.parametrize("kind", ["sphere", "slab"])
def test_true_visibility_matches_closed_form(kind):
    """Nearly hard-edged constant density (edge 1e-3): V = exp(-sigma * chord) through a sphere or a slab;
    rays grazing the soft edge are bracketed by the closed forms of the primitive shrunk and grown by
    10 edge widths."""
    peak, grow = 3.0, 0.01
    if kind == "sphere":
        prim = Primitive("sphere", (0.1, -0.05, 0.0), (0.4,), (0.5, 0.5, 0.5))
    else:
        prim = Primitive("box", (0.0, 0.0, -0.2), (0.7, 0.7, 0.15), (0.5, 0.5, 0.5))
    f = AlbedoScene([prim], peak=peak, edge=1e-3)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(256, 3, generator=gen, dtype=torch.float64) * 1.6 - 0.8
    aim = torch.tensor(prim.centre, dtype=x.dtype) + 0.3 * torch.randn(256, 3, generator=gen, dtype=x.dtype)
    w = torch.nn.functional.normalize(aim - x, dim=-1)  # most rays cross the primitive, some graze it
    v, _ = true_visibility(f, AABB, 5e-4)(x, w)

    def closed(delta):
        if kind == "sphere":
            t_in, t_out = sphere_chord(x, w, prim.centre, prim.size[0] + delta)
        else:
            c, h = torch.tensor(prim.centre, dtype=x.dtype), torch.tensor(prim.size, dtype=x.dtype) + delta
            t_in, t_out = box_chord(x, w, torch.stack([c - h, c + h]))
        return constant_chord_closed_form(t_in, t_out, peak)[0], t_out - t_in

    (v_true, _), (v_small, len_small), (v_big, len_big) = closed(0.0), closed(-grow), closed(grow)
    assert float((v_true < 0.9).double().mean()) > 0.5  # most rays cross the primitive
    assert (v >= v_big - 2e-3).all() and (v <= v_small + 2e-3).all()
    clear = (len_small > 0.1) | (len_big <= 0)  # solid crossings and clean misses: the closed form itself
    assert float(clear.double().mean()) > 0.8
    torch.testing.assert_close(v[clear], v_true[clear], atol=4e-3, rtol=0)


def test_images_finite_in_range_deterministic_and_lights_differ(tiny_scene):
    s = tiny_scene
    assert s.images["train_a"].shape == (len(s.lights_a), 4, 16, 16, 3)
    assert s.images["test_a"].shape == (len(s.lights_a), 2, 16, 16, 3)
    assert s.images["test_b"].shape == (len(s.lights_b), 2, 16, 16, 3)
    for img in s.images.values():
        assert img.dtype == torch.float32 and torch.isfinite(img).all()
        assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0
    # every light group shows something lit, and the lights of A and B are different lights
    dirs = lambda ls: [tuple(lt.direction.tolist()) if lt.kind == "dir" else tuple(lt.position.tolist()) for lt in ls]
    assert not set(dirs(s.lights_a)) & set(dirs(s.lights_b))
    assert float((s.images["test_a"][0] - s.images["test_b"][0]).abs().mean()) > 0.01
    assert float((s.images["test_a"][0] - s.images["test_a"][1]).abs().mean()) > 0.01
    again = make_relightable_scene("pair", resolution=16, n_train=4, n_test=2)
    assert torch.equal(again.images["test_b"], s.images["test_b"])
    other = make_relightable_scene("pair", resolution=16, n_train=4, n_test=2, seed=1)
    assert not torch.equal(other.train.c2w, s.train.c2w)


def test_ground_truth_is_the_image_model_of_relight(tiny_scene):
    """gridnerf.relight's pipeline run on the analytic field (fine normals, a fine MarchGrid of the
    analytic density) reproduces the ground-truth images: both follow the same image model."""
    s = tiny_scene
    grid = MarchGrid.from_density_fn(s.field.density, s.aabb, 96)
    for li, light in enumerate(s.lights_b):
        img = relight_view(s.field, s.test.c2w[0], s.test.intrinsics[0], 16, 16, s.aabb, s.step, light,
                           march_visibility(grid), normal_h=2e-3, bias=s.bias, ambient=s.ambient,
                           background=s.background)
        assert float(psnr(img, s.images["test_b"][li, 0])) > 35.0


def test_shade_true_skips_empty_rays():
    surf = GroundTruthSurface(torch.zeros(2, 3), torch.zeros(2), torch.zeros(2, 3), torch.tensor([[0.0, 0, 1]] * 2))
    calls = []

    def vis(x, w, t_max=None):
        calls.append(x.shape[0])
        return torch.ones(x.shape[0]), torch.zeros(x.shape[0])

    rgb = shade_true(surf, directional_light(0.0, 0.0), vis, 0.1, 0.15, torch.ones(3))
    torch.testing.assert_close(rgb, torch.ones(2, 3))
    assert calls == []


# ----------------------------------------------------------------------------------------- training


def test_sdf_field_density_is_solid_and_its_normals_radial():
    f = SdfRelightField(AABB, n_lights=2, resolution=33, init_shape="sphere", init_size=0.5, beta=0.02)
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    with torch.no_grad():
        inside, surface, outside = f.density(0.3 * d), f.density(0.5 * d), f.density(0.8 * d)
        n = density_normals(f.density, 0.5 * d, 0.5 * float(f.voxel_size()[0]))  # the trainer's default h
        sigma, albedo, radiance = f.query_all(0.5 * d)
    assert (inside > 45.0).all() and (outside < 1e-3).all() and (surface > 10.0).all()
    # A few degrees from the trilinear grid (8 voxels per radius); h = 1 voxel would read the saturated
    # sigmoid and be off by up to ~9 degrees.
    err = torch.rad2deg(torch.arccos((n * d).sum(-1).clamp(max=1.0)))
    assert float(err.max()) < 4.0 and float(err.mean()) < 2.5, (float(err.max()), float(err.mean()))
    assert albedo.shape == (300, 3) and radiance.shape == (300, 2, 3)
    f.upsample(40)
    assert f.resolution == (40, 40, 40) and f.grid.shape[:3] == (40, 40, 40)


def test_visibility_hull_of_a_sphere_gives_its_signed_distance():
    """Carving a solid sphere seen by cameras all around: the hull is the sphere (up to a voxel)."""
    sphere = AlbedoScene([Primitive("sphere", (0.1, 0.0, -0.05), (0.45,), (0.5, 0.5, 0.5))], peak=60.0, edge=0.02)
    grid = MarchGrid.from_density_fn(sphere.density, AABB, 48)
    c2w = look_at(fibonacci_sphere(12, 3.2)).float()
    intr = torch.tensor([40.0, 40.0, 16.0, 16.0]).expand(12, 4)
    res = 25
    axes = torch.linspace(-1.0, 1.0, res)
    verts = torch.stack(torch.meshgrid(axes, axes, axes, indexing="ij"), -1).reshape(-1, 3)
    solid = visibility_hull(grid, verts, c2w, intr, 32, 32).reshape(res, res, res)
    voxel = torch.full((3,), 2.0 / (res - 1))
    sdf = signed_distance_from_solid(solid, voxel, blur=0.0)
    true = torch.linalg.norm(verts - torch.tensor([0.1, 0.0, -0.05]), dim=-1).reshape(res, res, res) - 0.45
    near = true.abs() < 0.3
    assert float((sdf - true)[near].abs().max()) < 1.5 * float(voxel[0])
    assert bool(solid[res // 2, res // 2, res // 2]) and not bool(solid[0, 0, 0])


def test_shading_distiller_samples_the_normal_hemisphere():
    grid = MarchGrid.from_density_fn(relightable_field("pair").density, AABB, 24)
    gen = torch.Generator().manual_seed(0)
    origins = torch.rand(500, 3, generator=gen) - 0.5
    normals = torch.nn.functional.normalize(torch.randn(500, 3, generator=gen), dim=-1)
    dist = ShadingDistiller(VisibilityHead(AABB, resolution=8), grid, origins, normals, torch.ones(500),
                            jitter=0.0, batch=400, uniform_fraction=0.25, generator=gen)
    x, w = dist.sample()
    assert x.shape == w.shape == (400, 3)
    torch.testing.assert_close(torch.linalg.norm(w, dim=-1), torch.ones(400))
    near = x[100:]  # the shading-origin share comes after the uniform one
    idx = torch.cdist(near, origins).argmin(-1)
    assert float((w[100:] * normals[idx]).sum(-1).min()) >= 0.0
    assert float(dist.step()) >= 0.0


def test_trainer_runs_both_stages_without_host_values_going_bad():
    """A few steps of each stage on a tiny scene: finite losses, the carve switches to the SDF model,
    and the shaded loss (with shadows from the stop-gradient march) comes on with it."""
    scene = make_relightable_scene("pair", resolution=12, n_train=6, n_test=1)
    cfg = RelightTrainConfig(steps=30, hull_steps=15, batch_rays=192, resolution=24, sdf_resolution=16,
                             sdf_upsample_step=25, occ_resolution=16, occ_warmup=4, shadow_every=5,
                             shadow_resolution=24)
    tr = RelightTrainer(scene, cfg)
    losses = []
    for _ in range(cfg.steps):
        losses.append(float(tr.step()))
        if tr.global_step == 10:
            assert tr.stage == "hull" and float(tr.last_mse[0]) == 0.0  # no shading before the carve
    assert tr.stage == "sdf" and isinstance(tr.model, SdfRelightField) and tr.model.resolution == (24,) * 3
    assert tr.grid is not None and float(tr.last_mse[0]) > 0.0
    assert all(math.isfinite(v) for v in losses)
    assert losses[14] < losses[0]  # the hull stage learns
    surf = view_surfaces(tr, scene.test)[0]
    assert torch.isfinite(surf.point).all() and torch.isfinite(surf.normal).all()


def test_density_geometry_baseline_trains_with_shading():
    scene = make_relightable_scene("pair", resolution=10, n_train=4, n_test=1)
    cfg = RelightTrainConfig(geometry="density", steps=8, shade_start=4, batch_rays=96, resolution=16,
                             occ_resolution=16, occ_warmup=2, shadow_every=2, shadow_resolution=16)
    tr = RelightTrainer(scene, cfg)
    losses = [float(tr.step()) for _ in range(cfg.steps)]
    assert tr.stage == "density" and all(math.isfinite(v) for v in losses)
    assert float(tr.last_mse[0]) > 0.0 and tr.grid is not None
    with pytest.raises(ValueError):
        RelightTrainer(scene, RelightTrainConfig(geometry="mesh"))


@pytest.mark.slow
def test_relighting_under_unseen_lights_end_to_end():
    """Train on lights A (sphere on a slab, 16 views of 24 px), relight under the held-out lights B.

    Bars (calibrated on this configuration: it reaches ~21 dB on test views and ~22 dB on the training
    views under B): an absolute PSNR that an unlit model or one without shadows does not reach, and
    margins over those broken variants computed from the same trained surfaces."""
    torch.manual_seed(0)
    scene = make_relightable_scene("pair", resolution=24, n_train=16, n_test=2,
                                   groups=("train_a", "train_b", "test_a", "test_b"))
    cfg = RelightTrainConfig(steps=700, hull_steps=120, batch_rays=768, resolution=32, sdf_resolution=32,
                             sdf_upsample_step=0, occ_resolution=32, occ_warmup=16, beta_steps=150,
                             distill_steps=100, distill_batch=1024, head_resolution=16)
    res = train_relightable(scene, cfg)
    m = res["metrics"]
    for key in ("train_b", "test_b"):
        for vis in ("head", "march"):
            assert math.isfinite(m[key][vis]["psnr"]) and 0.0 < m[key][vis]["ssim"] <= 1.0
    assert m["test_b"]["march"]["psnr"] > 20.0 and m["test_b"]["head"]["psnr"] > 20.0, m["test_b"]
    assert m["train_b"]["march"]["psnr"] > 21.0 and m["train_b"]["head"]["psnr"] > 21.0, m["train_b"]
    # Shadows matter: V = 1 on the same surfaces is worse, most of all under the training lights.
    assert m["train_a"]["march"]["psnr"] > m["train_a"]["none"]["psnr"] + 0.8, m["train_a"]
    assert m["train_b"]["march"]["psnr"] > m["train_b"]["none"]["psnr"] + 0.2, m["train_b"]
    # An unlit model (C = A + (1 - alpha) bg) and one lit from the wrong side fall far below.
    trainer = res["trainer"]
    surfs = view_surfaces(trainer, scene.train)
    vis = march_visibility(res["grid"])
    unlit, mirrored, lit = [], [], []
    for li, light in enumerate(scene.lights_b):
        flip = torch.tensor([-1.0, -1.0, 1.0])  # the same light, from the opposite azimuth
        wrong = Light(light.kind, None if light.direction is None else light.direction * flip,
                      None if light.position is None else light.position * flip, intensity=light.intensity)
        for k, s in enumerate(surfs):
            gt = scene.images["train_b"][li, k]
            bg = (1.0 - s.opacity)[:, None] * trainer.background
            shade = lambda lt: (s.albedo * (trainer.ambient + direct_light(lt, s.point, s.normal, vis, trainer.bias))
                                + bg).reshape(24, 24, 3)
            unlit.append(float(psnr((s.albedo + bg).reshape(24, 24, 3), gt)))
            mirrored.append(float(psnr(shade(wrong), gt)))
            lit.append(float(psnr(shade(light), gt)))
    mean = lambda v: sum(v) / len(v)
    assert abs(mean(lit) - m["train_b"]["march"]["psnr"]) < 1e-3
    print("relit / unlit / mirrored light:", mean(lit), mean(unlit), mean(mirrored))
    assert mean(unlit) < mean(lit) - 3.0 and mean(mirrored) < mean(lit) - 3.0, (mean(unlit), mean(mirrored), mean(lit))
