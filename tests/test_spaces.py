"""scene.space (gridnerf/spaces.py): NeRF's NDC map and its metric depth, contracted space's metric depth, the
accelerated renderer against the dense reference in both spaces (analytic worlds seen through each space's map),
short trainings (contract on the built-in "unbounded" scene, ndc on make_forward_scene), the presets, a contract
run resumed, evaluated and rendered, and the one-line config errors."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from helpers import assert_error, cuda_syncs_raise, gridnerf, tiny_config
from gridnerf.checkpoint import load_checkpoint
from gridnerf.config import Config
from gridnerf.config_rules import validate
from gridnerf.configfile import resolve_config
from gridnerf.contraction import Contraction
from gridnerf.metrics import psnr
from gridnerf.rays import camera_rays, ndc_rays
from gridnerf.reference import render_rays_dense
from gridnerf.occupancy import OccupancyGrid
from gridnerf.occupancy_rule import DEFAULT_THRESHOLD, density_threshold
from gridnerf.render import render_rays
from gridnerf.scenes.analytic import AnalyticScene, Primitive, UnboundedField, look_at, unbounded_field
from gridnerf.scenes.unbounded import ContractedField, forward_field, make_forward_scene, make_unbounded_scene
from gridnerf.spaces import NDC_NEAR_FACTOR, ContractSpace, NdcSpace, space_from_config
from gridnerf.train import Trainer
from gridnerf.types import RenderOutput

pytestmark = pytest.mark.usefixtures("one_torch_thread", "one_cli_thread")


@pytest.fixture(scope="module")
def forward_scene():
    return make_forward_scene()  # 13 training views of 43x32, near / far bounds (2.3, 31): ~3 s


@pytest.fixture(scope="module")
def unbounded_scene():
    return make_unbounded_scene(resolution=32, n_train=24, n_test=2)  # 24 ring views of 32x32: ~10 s


def space_of(name: str, scene):
    """The auto space `name` of a scene's training cameras (the default config otherwise)."""
    cfg = Config()
    cfg.scene.space = name
    return space_from_config(cfg, scene, torch.device("cpu"))


def sets(*pairs: str) -> list[str]:
    return [a for kv in pairs for a in ("--set", kv)]


# ------------------------------------------------------------------------------------------- ndc_rays

def forward_rays(n, gen):
    """World rays of forward-facing cameras: origins in [-0.5, 0.5]^3, unit directions down -z up to ~60
    degrees off the axis."""
    o = torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5
    d = torch.cat([torch.rand(n, 2, generator=gen, dtype=torch.float64) * 2.4 - 1.2, -torch.ones(n, 1).double()], 1)
    return o, d / d.norm(dim=-1, keepdim=True)


def ndc_point(p, fx, fy, w, h, near):
    """The NDC formula of world points [N, 3] (z < 0): (-2 fx / W x / z, -2 fy / H y / z, 1 + 2 near / z)."""
    x, y, z = p.unbind(-1)
    return torch.stack([-2 * fx / w * x / z, -2 * fy / h * y / z, 1 + 2 * near / z], -1)


def test_ndc_rays_start_on_the_near_plane_and_follow_the_formula():
    fx, fy, w, h, near = 40.0, 36.0, 64, 48, 1.7
    o, d = forward_rays(500, torch.Generator().manual_seed(0))
    o_ndc, d_ndc = ndc_rays(o, d, fx, fy, w, h, near)
    assert torch.allclose(o_ndc[:, 2], torch.full_like(o_ndc[:, 2], -1.0), atol=1e-12)  # the near plane z = -1
    # the origin is the world ray's point on z = -near, in NDC
    t_near = (-near - o[:, 2]) / d[:, 2]
    torch.testing.assert_close(o_ndc, ndc_point(o + t_near[:, None] * d, fx, fy, w, h, near), rtol=0, atol=1e-12)
    # the world point at z (from -near to -1e9) is the NDC ray's point at s = 1 - z_near / z: NDC z in [-1, 1)
    z = -torch.logspace(math.log10(near), 9, 40, dtype=torch.float64)
    for k in (0, 17, 333):
        p = o[k] + ((z - o[k, 2]) / d[k, 2])[:, None] * d[k]
        s = 1.0 - (-near) / z
        along = o_ndc[k] + s[:, None] * d_ndc[k]
        expect = ndc_point(p, fx, fy, w, h, near)
        torch.testing.assert_close(along, expect, rtol=0, atol=1e-9)
        assert (expect[:, 2] >= -1 - 1e-12).all() and (expect[:, 2] < 1).all()
        assert (expect[1:, 2] > expect[:-1, 2]).all()  # farther is deeper, all the way to 1e9
    # infinity is the NDC ray's point at s = 1, on the far plane z = +1
    torch.testing.assert_close((o_ndc + d_ndc)[:, 2], torch.ones(500, dtype=torch.float64), rtol=0, atol=1e-12)


def test_ndc_known_point_and_frustum_corners():
    fx = fy = 100.0
    w, h, near = 200, 100, 1.0
    # the world point (1, 0.5, -4) seen from the origin: NDC (-2*100/200 * 1/-4, -2*100/100 * 0.5/-4, 1 - 2/4)
    o = torch.zeros(1, 3, dtype=torch.float64)
    d = torch.tensor([[1.0, 0.5, -4.0]], dtype=torch.float64)
    o_ndc, d_ndc = ndc_rays(o, d / d.norm(), fx, fy, w, h, near)
    hit = o_ndc + 0.75 * d_ndc  # s = 1 - near / 4
    torch.testing.assert_close(hit, torch.tensor([[0.25, 0.25, 0.5]], dtype=torch.float64), rtol=0, atol=1e-12)
    # a camera at the origin looking down -z: its image corners are the NDC square's
    c2w = torch.eye(4, dtype=torch.float64)
    o, d = camera_rays(c2w, torch.tensor([fx, fy, w / 2, h / 2], dtype=torch.float64), w, h)
    o_ndc, d_ndc = ndc_rays(o, d, fx, fy, w, h, near)
    far = (o_ndc + d_ndc)[:, :2]
    edge_x, edge_y = 1 - 1 / w, 1 - 1 / h  # pixel centres lie half a pixel inside the image
    torch.testing.assert_close(far.abs().amax(0), torch.tensor([edge_x, edge_y], dtype=torch.float64))
    torch.testing.assert_close(o_ndc[:, :2], far)  # rays through the camera centre are parallel to z in NDC


def test_ndc_space_of_a_forward_capture(forward_scene):
    """space_from_config: near at 0.75 x the smallest near bound, the mean focal, a box holding every training
    pixel's NDC ray from the near to the far plane."""
    space = space_of("ndc", forward_scene)
    cams = forward_scene.train.cameras
    assert isinstance(space, NdcSpace)
    assert space.near == pytest.approx(NDC_NEAR_FACTOR * 2.3)
    assert space.fx == pytest.approx(float(cams.intrinsics[0, 0]))
    assert space.aabb[0, 2] < -1 and space.aabb[1, 2] > 1 and torch.equal(space.world_aabb, forward_scene.aabb)
    for i in (0, len(cams) - 1):
        o, d = camera_rays(cams.c2w[i], cams.intrinsics[i], cams.width, cams.height)
        mo, md = ndc_rays(o, d, space.fx, space.fy, space.width, space.height, space.near)
        for p in (mo, mo + md):
            assert (p >= space.aabb[0]).all() and (p <= space.aabb[1]).all()


def moved_capture(scene, rotation, shift):
    """The scene's world moved rigidly: p -> p @ rotation.T + shift, its cameras with it."""
    import dataclasses

    c2w = scene.train.cameras.c2w.double().clone()
    c2w[:, :3, :3] = rotation @ c2w[:, :3, :3]
    c2w[:, :3, 3] = c2w[:, :3, 3] @ rotation.T + shift
    cams = dataclasses.replace(scene.train.cameras, c2w=c2w.float())
    return dataclasses.replace(scene, train=dataclasses.replace(scene.train, cameras=cams))


def test_ndc_maps_a_capture_in_any_world_frame(forward_scene):
    """The same capture in another world frame (a random rotation and shift, here one whose cameras look
    along +z and sideways, as COLMAP's do) gets the same NDC box and the same NDC rays: the map goes through
    the cameras' average frame."""
    gen = torch.Generator().manual_seed(3)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    rotation = q * torch.sign(torch.linalg.det(q))
    shift = torch.tensor([4.0, -2.0, 7.5], dtype=torch.float64)
    moved = moved_capture(forward_scene, rotation, shift)
    assert float(moved.train.cameras.c2w[:, 2, 2].mean()) < 0.9  # no longer looking down -z as LLFF's do
    space, moved_space = space_of("ndc", forward_scene), space_of("ndc", moved)
    torch.testing.assert_close(moved_space.aabb, space.aabb, rtol=0, atol=1e-4)
    cams = forward_scene.train.cameras
    o, d = camera_rays(cams.c2w[2].double(), cams.intrinsics[2].double(), cams.width, cams.height)
    o = o + 0.05 * torch.randn(o.shape, generator=gen, dtype=torch.float64)
    ref_o, ref_d = space.map_rays(o, d)
    got_o, got_d = moved_space.map_rays(o @ rotation.T + shift, d @ rotation.T)
    torch.testing.assert_close(got_o, ref_o, rtol=0, atol=1e-4)
    torch.testing.assert_close(got_d, ref_d, rtol=0, atol=1e-4)
    assert float(ref_d.abs().sum(-1).min()) > 0  # every ray looks ahead: none is the zero-direction miss


# ------------------------------------------------------------------------------------------- metric depth

class NdcWall:
    """A field in NDC: opaque (sigma 1e5 per NDC unit), grey, where NDC z > z0; empty in front."""

    def __init__(self, z0: float):
        self.z0 = z0

    def query(self, x, d):
        return 1e5 * (x[:, 2] > self.z0).to(x.dtype), torch.full_like(x, 0.5)


def test_ndc_metric_depth_of_a_wall(forward_scene):
    """A wall at world z = -6 rendered in NDC by the dense reference: depth comes back as the metric distance
    along each world ray; premultiplied by opacity, 0 where nothing was hit."""
    space = space_of("ndc", forward_scene)
    cams = forward_scene.train.cameras
    wall = -6.0
    field = NdcWall(1.0 + 2.0 * space.near / wall)
    o, d = camera_rays(cams.c2w[3], cams.intrinsics[3], cams.width, cams.height)
    o = o + torch.tensor([0.1, -0.05, 0.3])  # off the z = 0 plane: the origins move to the near plane first
    def dense(o2, d2):
        return render_rays_dense(field, o2, d2, space.aabb, 5e-4, torch.zeros(3))

    with torch.no_grad():
        out = space.render(dense, o, d)
        scaled = space.render(dense, o[:50], 2.5 * d[:50])  # directions of any length
        away = space.render(dense, o[:50], d[:50] * torch.tensor([1.0, 1.0, -1.0]))  # turned away from -z
    truth = (wall - o[:, 2]) / d[:, 2]
    assert (out.opacity > 0.999).all()
    torch.testing.assert_close(out.depth / out.opacity, truth, rtol=3e-3, atol=0)
    assert float(truth.max() - truth.min()) > 0.3  # the rays' distances differ: not one number for all
    torch.testing.assert_close(scaled.depth, out.depth[:50], rtol=1e-5, atol=0)
    # what NDC cannot hold is a miss, not the mirror image of what lies behind the camera
    assert (away.opacity == 0).all() and (away.depth == 0).all() and (away.rgb == 0).all()
    # premultiplied: a ray half opaque at the same NDC point has half the metric depth; nothing hit is 0
    mo, md = space.map_rays(o[:2], d[:2])
    t_ndc = (field.z0 - mo[:, 2]) / md[:, 2]
    a = torch.tensor([0.5, 0.0])
    half = space.metric_depth(RenderOutput(torch.zeros(2, 3), a, a * t_ndc, torch.zeros(2)), o[:2], d[:2], mo, md)
    torch.testing.assert_close(half.depth, torch.tensor([0.5 * float(truth[0]), 0.0]), rtol=1e-5, atol=1e-6)


def test_contract_metric_depth_near_and_far():
    """Contracted space, center c, radius 2: a sphere near the camera (inside the unit ball) and a shell at
    world distance 30 from c (contracted to ~1.93): depth comes back in world units along the world ray."""
    c = torch.tensor([0.5, -1.0, 0.25])
    world = UnboundedField([Primitive("sphere", tuple(c.tolist()), (0.35,), (0.9, 0.4, 0.2)),
                            Primitive("shell", tuple(c.tolist()), (30.0,), (0.5, 0.5, 0.5))], peak=60.0,
                           edges=[0.01, 0.1])
    space = ContractSpace(c, 2.0, Contraction(t_lin=2.0, near=0.0, far=200.0))
    field = ContractedField(world, tuple(c.tolist()), 2.0)
    o = (c + torch.tensor([1.5, 0.0, 0.0])).expand(3, 3)
    d = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 3.0]])  # at the sphere, away, up (not unit)
    step = math.sqrt(3.0) * 2.0 / 1024
    with torch.no_grad():
        out = space.render(lambda o2, d2: render_rays_dense(field, o2, d2, space.aabb, step, None,
                                                            space=space.sampling), o, d)
    assert (out.opacity > 0.99).all()
    truth = torch.tensor([1.5 - 0.35, 30.0 - 1.5, math.sqrt(30.0 ** 2 - 1.5 ** 2)])
    torch.testing.assert_close(out.depth / out.opacity, truth, rtol=2e-2, atol=0)
    assert abs(float(out.depth[0] / out.opacity[0]) - 1.15) < 0.01  # near: the linear steps


# ------------------------------------------------------------------------------------------- accelerated vs dense

class NdcField:
    """A world field seen from NDC (the oracle of an ndc render of an analytic scene): query(x_ndc, d) ->
    the world field at the NDC point's world point, sigma per NDC unit (the world density times
    |dz_world / dz_ndc| = 2 near / (1 - z_ndc)^2, the stretch along depth); nothing at z_ndc >= 1."""

    def __init__(self, world, space: NdcSpace):
        self.world, self.space = world, space

    def _world(self, x):
        sp = self.space
        zn = x[:, 2].clamp(max=1.0 - 1e-6)
        z = 2.0 * sp.near / (zn - 1.0)
        p = torch.stack([-x[:, 0] * z * sp.width / (2 * sp.fx), -x[:, 1] * z * sp.height / (2 * sp.fy), z], -1)
        return p, torch.where(x[:, 2] < 1.0, 2.0 * sp.near / (1.0 - zn) ** 2, torch.zeros_like(zn))

    def density(self, x):
        p, stretch = self._world(x)
        return self.world.density(p) * stretch

    def query(self, x, d):
        p, stretch = self._world(x)
        sigma, rgb = self.world.query(p, d)
        return sigma * stretch, rgb


def occupancy_of(field, space, step, resolution=40, per_axis=4):
    """An occupancy grid over the space's box from the field's density: each cell's max over a per_axis^3
    lattice inside it, widened by one cell (an analytic field's thin shells and edges are sharper than a
    trained grid's, which random points a cell, as OccupancyGrid.update takes them, would miss); then the
    occupancy rule (default tau) as after warm-up."""
    grid = OccupancyGrid(space.aabb, resolution, levels=3, step=step, warmup_steps=0, marcher=space.marcher())
    lo, hi = space.aabb[0].double(), space.aabb[1].double()
    r = torch.arange(resolution, dtype=torch.float64)
    f = (torch.arange(per_axis, dtype=torch.float64) + 0.5) / per_axis
    ax = (r[:, None] + f[None]).reshape(-1) / resolution  # per_axis points a cell, cell-major
    pts = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        dens = torch.cat([field.density((lo + p * (hi - lo)).float()) for p in pts.split(1 << 18)])
    cells = dens.reshape(resolution, per_axis, resolution, per_axis, resolution, per_axis).amax((1, 3, 5))
    grid.density = torch.nn.functional.max_pool3d(cells[None, None], 3, 1, 1)[0, 0].float()
    grid.rebuild(step=1)
    return grid


def compare_views(field, space, grid, views, step, bg):
    """views: (split, i) pairs -> (PSNR of accelerated against dense per view, accelerated samples / dense
    samples, the smallest mean opacity of a view)."""
    scores, fast_n, dense_n, opacity = [], 0.0, 0.0, []
    for split, i in views:
        cams = split.cameras
        o, d = camera_rays(cams.c2w[i], cams.intrinsics[i], cams.width, cams.height)
        with torch.no_grad():
            fast = space.render(lambda o2, d2: render_rays(field, o2, d2, space.aabb, step, bg, grid,
                                                           space=space.sampling), o, d)
            ref = space.render(lambda o2, d2: render_rays_dense(field, o2, d2, space.aabb, step, bg,
                                                                space=space.sampling), o, d)
        scores.append(float(psnr(fast.rgb, ref.rgb)))
        hit = ref.opacity > 0.5
        rel = (fast.depth[hit] - ref.depth[hit]).abs() / ref.depth[hit]
        assert float(rel.median()) < 1e-3, i  # metric depth agrees too
        fast_n += float(fast.samples_per_ray.sum())
        dense_n += float(ref.samples_per_ray.sum())
        opacity.append(float(ref.opacity.mean()))
    return scores, fast_n / dense_n, min(opacity)


def test_accelerated_matches_dense_reference_in_contracted_space(unbounded_scene):
    """The "unbounded" world in contracted space (center 0, radius 2, the auto space of its cameras), an
    occupancy grid filled from its density: the skipping march renders what the dense reference does."""
    space = space_of("contract", unbounded_scene)
    field = ContractedField(unbounded_field(), space.center.tolist(), space.radius)
    step = space.step(256)
    scene = unbounded_scene
    views = [(scene.test, 0), (scene.test, 1), (scene.train, 0), (scene.train, 13)]
    scores, kept, opacity = compare_views(field, space, occupancy_of(field, space, step), views, step, scene.background)
    # measured: 86.7-92.7 dB, 16% of the dense samples kept
    assert min(scores) >= 45.0 and kept < 0.5 and opacity > 0.9, (scores, kept, opacity)


def test_accelerated_matches_dense_reference_in_ndc(forward_scene):
    """make_forward_scene's world in NDC (the auto space of its cameras), an occupancy grid filled from its
    density: the skipping march renders what the dense reference does."""
    space = space_of("ndc", forward_scene)
    world = forward_field()  # its back wall 10 units deep (z -30..-50): the 2 units of its own are thinner
    wall = Primitive("box", (0.0, 0.0, -40.0), (30.0, 30.0, 10.0), world.primitives[0].colour)  # than a step in NDC
    field = NdcField(AnalyticScene([wall] + world.primitives[1:], world.peak, world.edge, world.view_strength), space)
    step = space.step(256)
    scene = forward_scene
    views = [(scene.test, 0), (scene.test, 1), (scene.train, 0), (scene.train, 7)]
    scores, kept, opacity = compare_views(field, space, occupancy_of(field, space, step), views, step, scene.background)
    # measured: 64.6-65.9 dB, 17% of the dense samples kept
    assert min(scores) >= 45.0 and kept < 0.5 and opacity > 0.9, (scores, kept, opacity)


class FoggyCore:
    """A field over the contracted box: an opaque core (|c| < 0.25: whole cells of a 32^3 grid) and a uniform fog
    of `fog` everywhere else."""

    def __init__(self, fog: float):
        self.fog = fog

    def density(self, c):
        return torch.where(c.abs().amax(-1) < 0.25, torch.full_like(c[:, 0], 100.0), torch.full_like(c[:, 0], self.fog))

    def query(self, c, d):
        return self.density(c), torch.full_like(c, 0.5)


def test_a_skipped_sample_loses_at_most_tau_in_contracted_space():
    """occupancy_rule's promise (a skipped step loses at most tau of opacity) for contracted space's samples:
    a fog at half the density threshold of the base step is skipped everywhere."""
    space = ContractSpace(torch.zeros(3), 1.0, Contraction(t_lin=2.0, near=0.05, far=1000.0))
    step = space.step(128)
    field = FoggyCore(0.5 * density_threshold(DEFAULT_THRESHOLD, step))
    grid = OccupancyGrid(space.aabb, 32, levels=3, step=step, warmup_steps=1, update_every=1,
                         marcher=space.marcher())
    for k in range(4):  # as training fills it: warm-up, then the rule (the fog is uniform: no cell is missed)
        grid.update(k, field.density)
    gen = torch.Generator().manual_seed(5)
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=gen), dim=-1)
    o = torch.nn.functional.normalize(torch.randn(64, 3, generator=gen), dim=-1) * torch.rand(64, 1, generator=gen)
    # cameras in the unit ball (the auto radius puts them there)
    idx, t0, t1 = space.sampling.samples(o, d, step)
    k = space.sampling.samples_per_ray(step)
    m_idx, m_t0, _, _ = grid.marcher.march(o, d, grid.aabb, grid.bitfield, grid.levels, step)
    kept = torch.zeros(64, k, dtype=torch.bool)
    kept[m_idx.long(), torch.searchsorted(space.sampling.t_grid(step), m_t0)] = True
    sigma = field.density(space.sampling.points(o[idx], d[idx], 0.5 * (t0 + t1)))
    lost = (1 - torch.exp(-sigma * (t1 - t0))).reshape(64, k)
    assert 0 < int(kept.sum()) < kept.numel(), (int(kept.sum()), kept.numel())  # the core is marched, the fog skipped
    assert float(lost[~kept].max()) <= DEFAULT_THRESHOLD, (float(lost[~kept].max()), int(kept.sum()), kept.numel())


# ------------------------------------------------------------------------------------------- trainings

def small_training(space: str, steps: int, max_samples: int, threshold: float = DEFAULT_THRESHOLD, scene=None):
    """A Trainer of a 48^3 grid trained `steps` steps of at most 1024 rays (max_samples bounds them),
    occupancy skipping after 64 steps."""
    cfg = tiny_config(steps=steps, batch_rays=1024, lr_grid=0.2, lr_mlp=5e-3, occupancy__enabled=True,
                      scene__space=space, render__step_divisions=128, render__train_step_divisions=64)
    cfg.field.resolution, cfg.field.feat_dim, cfg.field.hidden = 48, 8, 32
    cfg.occupancy.resolution, cfg.occupancy.warmup_steps, cfg.occupancy.max_samples = 32, 64, max_samples
    cfg.occupancy.threshold = threshold
    tr = Trainer(cfg, scene=scene)
    tr.train(steps=steps)
    return tr


def test_contract_training_on_the_unbounded_scene(unbounded_scene):
    tr = small_training("contract", 250, 32768, scene=unbounded_scene)
    assert tr.space.name == "contract" and tr.space.radius == pytest.approx(math.hypot(2.0, 0.25), rel=1e-4)
    test = tr.evaluate("test", with_ssim=False).psnr
    train = tr.evaluate("train", max_views=4, with_ssim=False).psnr
    # measured (CPU, seed 0; ~12 s): test 22.59 dB, train 28.39 dB (the test views' mean colour scores 14.1 dB;
    # before the occupancy grid weighed contracted space's longer steps, test 16.84 dB)
    assert test > 20.0 and train > 26.0, (test, train)


def test_ndc_training_on_the_forward_scene(forward_scene):
    """NDC on a forward-facing capture, and ahead of the box (the content's world box) on the same budget."""
    tr = small_training("ndc", 250, 65536, scene=forward_scene)
    test = tr.evaluate("test", with_ssim=False).psnr
    train = tr.evaluate("train", max_views=4, with_ssim=False).psnr
    box = small_training("box", 250, 65536, scene=forward_scene).evaluate("test", with_ssim=False).psnr
    # measured (CPU, 1 torch thread, seed 0; ~13 s each): ndc test 29.14 dB, train 33.03 dB; box test 24.46 dB
    # (the test views' mean colour scores 16.1 dB)
    assert test > 27.0 and train > 31.0, (test, train)
    assert test > box + 2.5, (test, box)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs and host syncs are CUDA only")
@pytest.mark.parametrize("space", ["ndc", "contract"])
def test_space_training_steps_replay_as_a_graph_without_syncs(space, forward_scene, unbounded_scene):
    """map_rays runs inside the step: its tensors (NDC's frame, contract's centre) live on the device, so the
    step captures as a CUDA graph and replays with no host sync (a host-to-device copy would break both)."""
    cfg = tiny_config(steps=200, batch_rays=1024, occupancy__enabled=True, scene__space=space,
                      render__step_divisions=128, train__device="cuda", train__cuda_graph=True)
    cfg.field.resolution, cfg.field.initial_resolution, cfg.field.upsample_steps = 48, 0, []
    cfg.occupancy.resolution, cfg.occupancy.warmup_steps, cfg.occupancy.max_samples = 32, 16, 65536
    tr = Trainer(cfg, scene=forward_scene if space == "ndc" else unbounded_scene)
    assert tr.space.aabb.device.type == "cuda"
    tr.train(steps=60)
    sg = tr.step_graph
    assert sg.failure is None and sg.graph is not None, sg.summary()
    replays = sg.replays
    with cuda_syncs_raise():
        for _ in range(10):
            tr.step()
    assert sg.replays == replays + 10, sg.summary()


# ------------------------------------------------------------------------------------------- presets and runs

def test_presets_name_their_spaces():
    unbounded = resolve_config("unbounded")
    validate(unbounded)
    assert (unbounded.scene.space, unbounded.scene.source) == ("contract", "unbounded")
    assert resolve_config("llff", extra={"scene": {"source": "fern"}}).scene.space == "ndc"
    gpu = resolve_config("llff_gpu", extra={"scene": {"source": "fern"}})
    validate(gpu)
    assert (gpu.scene.space, gpu.scene.downscale, gpu.train.tv_weight, gpu.train.steps) == ("ndc", 8, 1e-3, 9000)


SMALL_UNBOUNDED = ["--config", "unbounded", "--no-progress", "--steps", "40", *sets(
    "scene.resolution=16", "scene.n_train=8", "scene.n_test=2", "field.resolution=24", "field.initial_resolution=0",
    "field.upsample_steps=[]", "occupancy.warmup_steps=8", "occupancy.update_every=8", "occupancy.max_samples=16384",
    "train.batch_rays=256")]


def test_a_contract_run_resumes_evaluates_and_renders(tmp_path):
    """configs/unbounded.toml cut down: a run stopped at step 20 and resumed equals the uninterrupted one (field
    and occupancy grid); eval reproduces its metrics; render --orbit and depth maps work."""
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    rc, _, err = gridnerf("train", *SMALL_UNBOUNDED, "--out", whole)
    assert rc == 0, err
    rc, _, err = gridnerf("train", *SMALL_UNBOUNDED, "--out", resumed, "--stop-at", "20")
    assert rc == 0, err
    rc, _, err = gridnerf("train", "--out", resumed, "--resume", "--no-progress")
    assert rc == 0, err
    a, b = load_checkpoint(whole / "checkpoint.pt"), load_checkpoint(resumed / "checkpoint.pt")
    assert a["global_step"] == b["global_step"] == 40
    for part in ("field", "estimator"):
        for k, v in a[part].items():
            torch.testing.assert_close(b[part][k], v, rtol=1e-5, atol=1e-6, msg=f"{part}.{k}")
    metrics = json.loads((resumed / "metrics.json").read_text())
    rc, _, err = gridnerf("eval", resumed, "--no-progress")
    assert rc == 0, err
    assert json.loads((resumed / "metrics.json").read_text())["psnr"] == pytest.approx(metrics["psnr"], abs=1e-4)
    assert math.isfinite(metrics["psnr"]) and metrics["steps"] == 40  # quality: the trainings above
    rc, out, err = gridnerf("render", resumed, "--orbit", "--frames", "3", "--no-progress")
    assert rc == 0, err
    assert len(list((resumed / "renders" / "orbit").glob("orbit_*.png"))) == 3
    rc, out, err = gridnerf("render", resumed, "--output", "depth", "--max-views", "1", "--no-progress")
    assert rc == 0, err
    assert (resumed / "renders" / "test_000_depth.png").is_file()


# ------------------------------------------------------------------------------------------- config errors

def write_sideways_llff(root, n=10, size=(8, 6)):
    """An LLFF folder (poses_bounds.npy, images/) of n cameras on a 170-degree arc around the origin, each
    looking at it: after the loader's recentring the outer views look sideways, some pixels toward +z."""
    import imageio.v3 as iio

    a = torch.linspace(-math.radians(85), math.radians(85), n, dtype=torch.float64)
    c2w = look_at(torch.stack([4 * torch.sin(a), 0.3 * torch.cos(3 * a), 4 * torch.cos(a)], -1)).numpy()
    w, h = size
    hwf = np.tile([[h], [w], [0.8 * w]], (n, 1, 1))
    llff = np.concatenate([-c2w[:, :3, 1:2], c2w[:, :3, 0:1], c2w[:, :3, 2:4], hwf], 2)  # [down, right, back, t, hwf]
    bounds = np.tile([2.0, 8.0], (n, 1))
    root.mkdir(parents=True)
    np.save(root / "poses_bounds.npy", np.concatenate([llff.reshape(n, 15), bounds], 1))
    (root / "images").mkdir()
    for i in range(n):
        iio.imwrite(root / "images" / f"img_{i:03d}.png", np.full((h, w, 3), 20 * i, np.uint8))
    return root


@pytest.mark.parametrize("case,pairs,needles", [
    ("ndc without near bounds", ["scene.space=ndc"], ["'scene.space' = 'ndc' needs the near bounds", "'sphere'"]),
    ("contract with nerf", ["scene.space=contract", "method.name=nerf", "occupancy.enabled=false"],
     ["'scene.space' = 'contract' needs 'method.name' = 'grid'"]),
    ("visibility in contract", ["scene.space=contract", "visibility.enabled=true"],
     ["'visibility.enabled' needs 'scene.space' = 'box'", "'contract'"]),
    ("visibility in ndc", ["scene.space=ndc", "visibility.enabled=true"],
     ["'visibility.enabled' needs 'scene.space' = 'box'", "'ndc'"]),
    ("far below near", ["scene.space=contract", "render.near=2", "render.far=1.5"],
     ["'render.far' (1.5) must be above 'render.near' (2)"]),
    ("far at near", ["render.near=0.5", "render.far=0.5"], ["'render.far' (0.5) must be above 'render.near' (0.5)"]),
    ("no sample between near and far", ["scene.space=contract", "render.far=0.06"],
     ["'render.near' = 0.05 to 'render.far' = 0.06 (normalised units) holds no sample", "render.step_divisions"]),
    ("unknown space", ["scene.space=sphere"], ["scene.space", "'box', 'ndc' or 'contract'"]),
])
def test_space_config_errors_are_one_line_exit_2(tmp_path, case, pairs, needles):
    run = tmp_path / "run"
    assert_error(gridnerf("train", "--config", "tiny", "--steps", "2", "--no-progress", "--out", run, *sets(*pairs)),
                 *needles)
    assert not run.exists()


def test_ndc_refuses_cameras_that_look_toward_plus_z(tmp_path):
    data = write_sideways_llff(tmp_path / "arc")
    run = tmp_path / "run"
    line = assert_error(gridnerf("train", "--config", "tiny", "--data", data, "--set", "scene.downscale=1",
                                 "--set", "scene.space=ndc", "--steps", "2", "--no-progress", "--out", run),
                        "'scene.space' = 'ndc' needs forward-facing cameras", "training view", "toward +z")
    assert "'box' or 'contract'" in line and not run.exists()
    # the same capture trains in a box
    rc, _, err = gridnerf("train", "--config", "tiny", "--data", data, "--set", "scene.downscale=1", "--steps", "2",
                          "--no-progress", "--no-eval", "--out", run)
    assert rc == 0, err


def test_visibility_commands_refuse_a_contract_run(tmp_path):
    run = tmp_path / "run"
    rc, _, err = gridnerf("train", "--config", "tiny", "--set", "scene.space=contract", "--steps", "2",
                          "--no-progress", "--no-eval", "--out", run)
    assert rc == 0, err
    assert_error(gridnerf("distill", run), "gridnerf distill needs a run with scene.space = 'box'", "'contract'")
    assert_error(gridnerf("relight", run, "--light", "dir:30,45", "--visibility", "march"),
                 "gridnerf relight needs a run with scene.space = 'box'", "'contract'")
    assert not (run / "visibility.pt").exists() and not (run / "renders").exists()
