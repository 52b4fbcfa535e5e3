"""Occupancy kernels against their twins, the grid's update rules, visibility, tightening, state dicts,
the sample budget, and training with occupancy (no host sync; accelerated vs dense on a trained field)."""
import io
import math

import pytest
import torch

from gridnerf import ops
from gridnerf.config import Config
from gridnerf.scenes.analytic import look_at
from gridnerf.scenes.procedural import make_procedural_scene
from gridnerf.rays import camera_rays
from gridnerf.metrics import psnr
from gridnerf.occupancy import OccupancyGrid, SampleBudget, UNSEEN
from gridnerf.ops import build_bitfield, coarsen_bits, decayed_max, level_table, march, pack_bits, scatter_max
from gridnerf.reference import render_rays_dense
from gridnerf.render import render_rays
from gridnerf.train import Trainer
from helpers import HostSyncGuard, cuda_syncs_raise
from gridnerf import twins

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def random_density(n, gen, unseen=0.1):
    """Densities [n] like a field's (heavy-tailed, >= 0) with a fraction of UNSEEN cells."""
    dens = torch.rand(n, generator=gen) ** 6 * 50
    dens[torch.rand(n, generator=gen) < unseen] = UNSEEN
    return dens


@pytest.mark.parametrize("n,n_cells", [(1, 1), (7, 5), (1000, 333), (5000, 4096)])
def test_scatter_max_matches_twin(device, n, n_cells):
    gen = torch.Generator().manual_seed(n)
    idx = torch.randint(0, n_cells, (n,), generator=gen, dtype=torch.int32).to(device)  # with duplicates
    vals = (torch.rand(n, generator=gen) * 10).to(device)
    out = scatter_max(idx, vals, n_cells)
    assert torch.equal(out, twins.scatter_max_torch(idx, vals, n_cells))
    assert (out == -1).any() or n >= n_cells


@pytest.mark.parametrize("n", [1, 7, 1000, 4099])
def test_decayed_max_matches_twin(device, n):
    gen = torch.Generator().manual_seed(n)
    dens = random_density(n, gen).to(device)
    fresh = torch.where(torch.rand(n, generator=gen) < 0.6, torch.rand(n, generator=gen) * 30, -1.0).to(device)
    with ops.poisoned_outputs():
        out = decayed_max(dens, fresh, 0.95)
    ref = twins.decayed_max_torch(dens, fresh, 0.95)
    assert torch.isfinite(out).all()
    assert torch.equal(out, ref)
    assert torch.equal(out[dens < 0], dens[dens < 0])  # unseen cells stay unseen


@pytest.mark.parametrize("n", [1, 7, 8, 1000, 4099])
def test_pack_bits_matches_twin(device, n):
    gen = torch.Generator().manual_seed(n)
    dens = random_density(n, gen).to(device)
    thr = torch.tensor([0.3], device=device)
    with ops.poisoned_outputs():
        bits = pack_bits(dens, thr)
    assert bits.shape == (math.ceil(n / 8),)
    assert torch.equal(bits, twins.pack_bits_torch(dens, thr))
    assert torch.equal(twins.unpack_bits_torch(bits, n), dens > thr)


@pytest.mark.parametrize("res", [(1, 1, 1), (2, 2, 2), (5, 7, 3), (16, 16, 16), (13, 9, 20)])
def test_coarsen_bits_matches_twin_and_any_child(device, res):
    gen = torch.Generator().manual_seed(sum(res))
    occ = torch.rand(res, generator=gen) < 0.05  # sparse: many coarse cells stay empty
    fine = twins.pack_bits_torch(occ.float().to(device), torch.tensor([0.5], device=device))
    with ops.poisoned_outputs():
        coarse = coarsen_bits(fine, res)
    assert torch.equal(coarse, twins.coarsen_bits_torch(fine, res))
    c = tuple(-(-r // 2) for r in res)
    expect = torch.nn.functional.max_pool3d(occ.float()[None, None], 2, ceil_mode=True)[0, 0] > 0
    assert torch.equal(twins.unpack_bits_torch(coarse, math.prod(c)).reshape(c).cpu(), expect)


@pytest.mark.parametrize("levels", [1, 3, 5])
def test_build_bitfield_matches_twin(device, levels):
    gen = torch.Generator().manual_seed(levels)
    res = (13, 9, 20)
    dens = random_density(math.prod(res), gen).reshape(res).to(device)
    thr = torch.tensor([2.0], device=device)
    with ops.poisoned_outputs():
        bits = build_bitfield(dens, thr, levels)
    assert bits.shape[0] == level_table(res, levels)[1]
    assert torch.equal(bits, twins.build_bitfield_torch(dens, thr, levels))


def sphere_density(x):
    """Density 40 inside a sphere of radius 0.4 around (0.2, 0, -0.1), 0 outside."""
    return 40.0 * ((x - x.new_tensor([0.2, 0.0, -0.1])).norm(dim=-1) < 0.4).float()


def test_update_warmup_then_the_sphere(device):
    grid = OccupancyGrid(AABB, resolution=(20, 24, 16), levels=3, warmup_steps=10, update_every=2).to(device)
    assert grid.occupied().all()  # before any update every cell counts as occupied
    assert not grid.update(3, sphere_density)  # not a multiple of update_every
    calls = []
    assert grid.update(0, lambda x: calls.append(x.shape[0]) or sphere_density(x))
    assert sum(calls) == 20 * 24 * 16  # warm-up evaluates every cell...
    assert grid.occupied().all()  # ...but skips nothing yet
    assert grid.update(10, sphere_density)  # the first update after warm-up applies the threshold
    occ = grid.occupied().cpu()
    centres = grid._cell_points(torch.arange(occ.numel(), device=device), None).cpu()
    dist = (centres - torch.tensor([0.2, 0.0, -0.1])).norm(dim=-1).reshape(occ.shape)
    half_diag = 0.5 * float(grid.cell_size().norm())
    assert occ[dist < 0.4 - half_diag].all()  # cells wholly inside
    assert not occ[dist > 0.4 + half_diag].any()  # cells wholly outside
    mean = float(grid.density.mean())
    assert float(grid.threshold) == pytest.approx(min(mean, -math.log1p(-0.01) / grid.step))  # occupancy_rule
    assert int(grid.n_updates) == 2


def test_update_after_warmup_samples_a_quarter_plus_the_occupied_cells(device):
    grid = OccupancyGrid(AABB, resolution=16, levels=2, warmup_steps=4, update_every=4, decay=0.5).to(device)
    grid.update(0, sphere_density)
    before = grid.density.clone()
    occupied_cells = (grid.density > grid.threshold).reshape(-1).nonzero()[:, 0]
    assert 0 < occupied_cells.shape[0] < 16 ** 3 // 4
    seen = []

    def zero_density(x):
        seen.append(x)
        return torch.zeros(x.shape[0], device=x.device)

    grid.update(4, zero_density)
    pts = torch.cat(seen)
    assert pts.shape[0] == 2 * (16 ** 3 // 4)
    cells = torch.floor((pts - grid.aabb[0]) / grid.cell_size()).long()
    lin = (cells[:, 0] * 16 + cells[:, 1]) * 16 + cells[:, 2]
    assert torch.isin(occupied_cells, lin).all()  # every occupied cell was re-evaluated
    sampled = torch.zeros(16 ** 3, dtype=torch.bool, device=device)
    sampled[lin] = True
    flat_before, flat_after = before.reshape(-1), grid.density.reshape(-1)
    # The decayed max: sampled cells halve (fresh density 0), the others keep their value.
    torch.testing.assert_close(flat_after[sampled], 0.5 * flat_before[sampled])
    assert torch.equal(flat_after[~sampled], flat_before[~sampled])


def test_update_keeps_thin_structures_through_the_decayed_max(device):
    """A one-cell-thin sheet stays occupied although jittered samples mostly miss it."""
    def sheet(x):  # x in [0, 1/16): half of the cells with x index 8
        return 500.0 * ((x[:, 0] - 1 / 32).abs() < 1 / 32).float()

    grid = OccupancyGrid(AABB, resolution=16, levels=3, warmup_steps=20, update_every=1).to(device)
    for s in range(21):
        grid.update(s, sheet)
    occ = grid.occupied().cpu()
    assert occ[8].all()  # each caught the sheet at least once, and a decayed max remembers it
    assert not occ[:8].any() and not occ[9:].any()


def test_mark_invisible(device):
    """One camera inside the box on +x looking at the origin: cells behind it or outside its view are
    unseen, unseen cells are never updated or occupied, and every cell it images stays."""
    grid = OccupancyGrid(AABB * 2, resolution=20, levels=3, warmup_steps=100, update_every=1).to(device)
    c2w = look_at(torch.tensor([[1.5, 0.0, 0.0]]))
    focal, size = 20.0, 16
    tan_half = 0.5 * size / focal
    intr = torch.tensor([[focal, focal, size / 2, size / 2]])
    grid.mark_invisible(c2w.to(device), intr.to(device), size, size)
    unseen = (grid.density < 0).cpu()
    centres = grid._cell_points(torch.arange(unseen.numel(), device=device), None).cpu().reshape(20, 20, 20, 3)
    radius = 0.5 * float(grid.cell_size().norm())
    depth = 1.5 - centres[..., 0]
    lateral = centres[..., 1:].abs().amax(-1)
    assert unseen[depth < -1.1 * radius].all()  # behind the camera
    assert not unseen[(depth > 0.3) & (lateral < 0.8 * tan_half * depth)].any()
    assert unseen[lateral > tan_half * depth.clamp(min=0) + 1.1 * radius].all()
    assert 0.2 < unseen.float().mean() < 0.95
    assert not grid.occupied().cpu()[unseen].any()
    grid.update(0, lambda x: torch.full((x.shape[0],), 1e3, device=x.device))
    assert (grid.density.cpu()[unseen] == UNSEEN).all() and not grid.occupied().cpu()[unseen].any()


def rays_towards_box(n, gen, device):
    o = torch.randn(n, 3, generator=gen)
    o = 3.0 * o / o.norm(dim=-1, keepdim=True)
    d = torch.rand(n, 3, generator=gen) * 1.6 - 0.8 - o
    return o.to(device), (d / d.norm(dim=-1, keepdim=True)).to(device)


def test_tighten_crops_to_the_occupied_cells_with_a_margin(device):
    grid = OccupancyGrid(AABB, resolution=(20, 24, 16), levels=3, warmup_steps=1, update_every=1).to(device)
    grid.update(0, sphere_density)
    grid.update(1, sphere_density)
    occ = grid.occupied().cpu()
    idx = occ.nonzero()
    lo_c, hi_c = idx.amin(0) - 1, idx.amax(0) + 2
    gen = torch.Generator().manual_seed(0)
    o, d = rays_towards_box(500, gen, device)
    step = 0.011
    before = march(o, d, grid.aabb, grid.bitfield, grid.levels, step)
    box = grid.tighten().cpu()
    cs = (AABB[1] - AABB[0]) / torch.tensor([20.0, 24.0, 16.0])
    torch.testing.assert_close(box, torch.stack([AABB[0] + lo_c * cs, AABB[0] + hi_c * cs]))
    assert grid.resolution == tuple((hi_c - lo_c).tolist())
    assert torch.equal(grid.occupied().cpu(), occ[lo_c[0]:hi_c[0], lo_c[1]:hi_c[1], lo_c[2]:hi_c[2]])
    assert occ.sum() == grid.occupied().sum()
    after = march(o, d, grid.aabb, grid.bitfield, grid.levels, step)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])  # the same samples


def test_tighten_box_in_update_and_state_dict_roundtrip(device):
    grid = OccupancyGrid(AABB, resolution=24, levels=4, warmup_steps=2, update_every=1, tighten_box=True)
    grid = grid.to(device)
    grid.update(0, sphere_density)
    assert grid.resolution == (24, 24, 24)
    grid.update(2, sphere_density)  # the first update after warm-up tightens
    assert not grid.occupied()[0].any() and not grid.occupied()[-1].any()  # the margin
    assert grid.resolution[0] < 24
    buf = io.BytesIO()
    torch.save(grid.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    assert set(state) == {"scene_aabb", "aabb", "density", "threshold", "n_updates", "bitfield", "tightened_flag"}
    fresh = OccupancyGrid(AABB, resolution=24, levels=4, tighten_box=True).to(device)
    fresh.load_state_dict(state)
    for name in state:
        assert torch.equal(getattr(fresh, name), getattr(grid, name)), name
    assert torch.equal(fresh.levels, grid.levels) and fresh._tightened
    gen = torch.Generator().manual_seed(1)
    o, d = rays_towards_box(100, gen, device)
    a = march(o, d, grid.aabb, grid.bitfield, grid.levels, 0.02)
    b = march(o, d, fresh.aabb, fresh.bitfield, fresh.levels, 0.02)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    fresh.update(3, sphere_density)
    assert fresh.resolution == grid.resolution  # not tightened twice
    # an older checkpoint (no flag) counts as tightened when its box was cropped
    old = {k: v for k, v in state.items() if k != "tightened_flag"}
    older = OccupancyGrid(AABB, resolution=24, levels=4, tighten_box=True).to(device)
    older.load_state_dict(old)
    assert older.tightened


def test_a_tightening_that_kept_the_whole_box_is_not_repeated_after_a_resume(device):
    """Cells occupied up to the box faces: the crop keeps the whole box, yet the grid counts as
    tightened, in its state too, so a resumed run does not tighten later at another point."""
    grid = OccupancyGrid(AABB, resolution=8, levels=2, warmup_steps=1, update_every=1, tighten_box=True).to(device)
    everywhere = lambda x: torch.full((x.shape[0],), 50.0, device=x.device)
    grid.update(0, everywhere)
    grid.update(1, everywhere)
    assert grid.tightened and torch.equal(grid.aabb, grid.scene_aabb)
    fresh = OccupancyGrid(AABB, resolution=8, levels=2, warmup_steps=1, update_every=1, tighten_box=True).to(device)
    fresh.load_state_dict(grid.state_dict())
    assert fresh.tightened  # (a flag derived from the box alone would say False here)
    with torch.no_grad():
        fresh.density.fill_(0.0)
        fresh.density[2:4, 2:4, 2:4] = 50.0  # a small occupied core: an untightened grid would now crop
    fresh.rebuild(2)
    fresh.update(2, lambda x: torch.zeros(x.shape[0], device=x.device))
    assert fresh.resolution == (8, 8, 8)


def test_sample_budget_plans_rays_and_capacity():
    budget = SampleBudget(max_samples=10000, max_rays=1000, fill=0.9, headroom=1.25, granule=100)
    assert budget.plan() == (1000, 10000)  # nothing recorded yet
    budget.record(torch.tensor(50000), 1000)  # 50 samples a ray: the budget binds
    assert budget.plan() == (180, 10000)
    budget.record(torch.tensor(900), 180)  # 5 samples a ray: the ray cap binds, the buffer shrinks
    assert budget.plan() == (1000, 6300)
    assert budget.plan() == (1000, 6300)  # no new record: unchanged


def small_config(**occupancy):
    cfg = Config()
    cfg.field.resolution = 24
    cfg.render.step_divisions = 96
    cfg.train.batch_rays = 512
    cfg.train.device = "auto"
    cfg.occupancy.resolution = 32
    cfg.occupancy.warmup_steps = 64
    cfg.occupancy.max_samples = 1 << 15
    for k, v in occupancy.items():
        setattr(cfg.occupancy, k, v)
    return cfg


@pytest.fixture(scope="module")
def tiny_scene():
    return make_procedural_scene("spheres", resolution=16, n_train=6, n_test=1)


def test_trainer_step_with_occupancy_has_no_host_sync(tiny_scene):
    cfg = small_config(update_every=4, warmup_steps=8)
    trainer = Trainer(cfg, tiny_scene)
    assert trainer.estimator is not None
    for _ in range(10):  # compile kernels, pass warm-up, let the budget adapt
        loss = trainer.step()
    assert torch.isfinite(loss) and int(trainer.estimator.n_updates) == 3
    assert trainer.estimator.occupied_fraction() < 1.0
    est = trainer.estimator
    o, d = trainer.sample_batch(256)[:2]
    # Everything occupancy adds to a training step, with every host read of a tensor refused:
    with HostSyncGuard():
        est.update(12, trainer.field.density)  # after warm-up: random quarter + occupied cells
        est.update(4, trainer.field.density)   # warm-up: all cells
        out = render_rays(trainer.field, o, d, trainer.aabb, trainer.train_step_size, trainer.background, est)
        out.rgb.sum().backward()
        trainer.budget.record(est.demand, 256)
    trainer.budget.plan()
    # And whole steps (sampling, loss, non-finite guard, fused Adam), with the budget's plan fixed: it reads
    # pinned host memory that a CUDA event says has landed, which the guard cannot tell from a sync.
    plan = trainer.budget.plan()
    trainer.budget.plan = lambda: plan
    with HostSyncGuard():
        for _ in range(3):
            loss = trainer.step()
    del trainer.budget.plan
    assert torch.isfinite(loss)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
        with cuda_syncs_raise():
            for _ in range(5):
                trainer.step()


def test_trained_field_accelerated_matches_dense():
    """Train with occupancy on a procedural scene, then render the test views both ways: accelerated vs
    dense >= 45 dB, and their PSNRs against ground truth within 0.1 dB.

    tau = 1e-3 rather than the default 0.01: a briefly trained field keeps a faint fog in the cells it
    skips (no ray trains them after warm-up), which the dense renderer integrates and the accelerated one
    leaves out; at 0.01 the accelerated image is the one closer to ground truth, by 1-3 dB here.
    """
    scene = make_procedural_scene("sphere", resolution=24, n_train=16, n_test=2)
    cfg = small_config(resolution=32, update_every=8, warmup_steps=48, max_samples=1 << 15, threshold=1e-3)
    cfg.render.step_divisions = 64
    cfg.train.lr_grid = 0.2
    cfg.train.steps = 150
    trainer = Trainer(cfg, scene)
    trainer.train()
    est = trainer.estimator
    est.reset_stats()
    cams = scene.test.cameras
    for i in range(len(scene.test)):
        fast, _ = trainer.render_view(scene.test, i)
        o, d = camera_rays(cams.c2w[i].to(trainer.device), cams.intrinsics[i].to(trainer.device), cams.width,
                           cams.height)
        with torch.no_grad():
            dense = render_rays_dense(trainer.field, o, d, trainer.aabb, trainer.eval_step_size, trainer.background)
        dense = dense.rgb.reshape(fast.shape)
        gt = scene.test.images[i].to(trainer.device)
        assert float(psnr(fast, dense)) >= 45.0
        assert abs(float(psnr(fast, gt)) - float(psnr(dense, gt))) <= 0.1
        assert float(psnr(dense, gt)) > 30.0  # the field did learn the scene
        for dtype, floor in (("float16", 45.0), ("bfloat16", 35.0)):  # render.mlp_dtype: MLPs under autocast
            trainer.cfg.render.mlp_dtype = dtype
            low, _ = trainer.render_view(scene.test, i)
            trainer.cfg.render.mlp_dtype = "float32"
            assert low.dtype == fast.dtype and float(psnr(low, fast)) >= floor, dtype
            assert abs(float(psnr(low, gt)) - float(psnr(fast, gt))) <= 0.01, dtype
    stats = est.sample_stats()
    assert stats["skipped_fraction"] > 0.25


@pytest.mark.parametrize("round_samples", [1, 2, 4])
def test_rendering_in_rounds_keeps_the_one_pass_samples(round_samples):
    """render.round_samples: marching in rounds keeps exactly the one-pass early-terminated samples (and so
    renders the same image), while marching fewer samples: opaque rays stop being marched."""
    scene = make_procedural_scene("spheres", resolution=24, n_train=12, n_test=2)
    cfg = small_config(resolution=32, update_every=8, warmup_steps=32, max_samples=1 << 15)
    cfg.render.step_divisions = 96
    cfg.train.steps = 120
    trainer = Trainer(cfg, scene)
    trainer.train()
    est = trainer.estimator
    trainer.field.density_shift += 6.0  # a briefly trained field is rarely opaque: make it so
    est.early_stop_eps = 1e-2
    cams = scene.test.cameras
    o, d = camera_rays(cams.c2w[0], cams.intrinsics[0], cams.width, cams.height)
    from gridnerf.rays import unit_directions

    d = unit_directions(d)
    counts = {}
    outs = {}
    for rounds in (0, round_samples):
        est.round_samples = rounds
        est.reset_stats()
        with torch.no_grad():
            outs[rounds] = est.sample_decoded(trainer.field, o, d, trainer.eval_step_size)
            counts[rounds] = est.sample_stats()
            image = render_rays(trainer.field, o, d, trainer.aabb, trainer.eval_step_size, trainer.background, est)
        outs[rounds] = outs[rounds] + (image.rgb,)
    one, rounds = outs[0], outs[round_samples]
    for a, b in zip(one[:3], rounds[:3]):  # ray indices, t_start, t_end: the same samples, in the same order
        assert torch.equal(a, b)
    for a, b in zip(one[3:], rounds[3:]):  # sigma, geometry features, image: up to batch-size rounding
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert counts[round_samples]["rendered_samples"] == counts[0]["rendered_samples"]
    assert counts[0]["terminated_fraction"] > 0.2  # the scene has opaque rays to stop
    assert counts[round_samples]["marched_samples"] < counts[0]["marched_samples"]
    with torch.no_grad():  # no rays at all: an empty image, as in one pass
        empty = render_rays(trainer.field, o[:0], d[:0], trainer.aabb, trainer.eval_step_size, trainer.background, est)
    assert empty.rgb.shape == (0, 3)
