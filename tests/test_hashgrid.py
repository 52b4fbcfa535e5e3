"""The multiresolution grid encoding (kernels/hashgrid.py) against its twin, the hashing against plain Python
integers, exact trilinear reproduction, and the multires field (field.encoding = "multires")."""
import math

import pytest
import torch

from gridnerf import ops
from gridnerf.twins.hashgrid import hashgrid_encode_torch, hashgrid_index_torch, hashgrid_layout, level_tensor

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# small tables: levels 0-1 dense, 2-4 hashed (the finest ones with many collisions)
SMALL = dict(n_levels=5, base_resolution=2, max_resolution=20, table_size=96)


def layout(n_levels, base_resolution, max_resolution, table_size, device):
    lv = hashgrid_layout(n_levels, base_resolution, max_resolution, table_size)
    return lv, level_tensor(lv, device), sum(x.size for x in lv)


def random_table(rows, feats, dtype, device, gen):
    return (torch.rand(rows, feats, generator=gen, dtype=torch.float64) * 2 - 1).to(dtype).to(device)


def random_points(n, dtype, device, gen, margin=0.1):
    """Points over the unit cube and a little beyond it (clamping is part of the contract)."""
    return (torch.rand(n, 3, generator=gen, dtype=torch.float64) * (1 + 2 * margin) - margin).to(dtype).to(device)


def python_row(v, level, table_size):
    """The row of vertex v (ints) on a HashLevel, in plain Python integers (an oracle for both versions)."""
    x, y, z = v
    if level.hashed:
        h = x ^ ((y * 2654435761) % 2 ** 32) ^ ((z * 805459861) % 2 ** 32)
        return level.offset + h % table_size
    side = level.resolution + 1
    return level.offset + x + y * side + z * side * side


def test_layout_of_the_instant_ngp_defaults():
    lv = hashgrid_layout(16, 16, 2048, 1 << 19)
    assert [x.resolution for x in lv] == [16, 22, 30, 42, 58, 80, 111, 153, 212, 294, 406, 561, 776, 1072,
                                          1482, 2048]
    assert [x.hashed for x in lv] == [False] * 5 + [True] * 11  # 59^3 < 2^19 < 81^3
    assert lv[0].size == 17 ** 3 + 7 and lv[4].size == 59 ** 3 + 5 and all(x.size == 1 << 19 for x in lv[5:])
    assert all(x.offset % 8 == 0 and x.size % 8 == 0 for x in lv)
    assert [x.offset for x in lv[1:]] == [a.offset + a.size for a in lv[:-1]]
    assert [x.resolution for x in hashgrid_layout(1, 8, 8, 64)] == [8]
    with pytest.raises(ValueError):
        hashgrid_layout(4, 16, 8, 64)


@pytest.mark.parametrize("table_size", [96, 1 << 6, 1000003])
def test_hash_rows_match_python_and_collide_alike(device, table_size):
    """Kernel, twin and plain Python give every vertex the same row, on dense and hashed levels; a small
    table makes distinct vertices collide, the same way in both."""
    lv, levels, _ = layout(5, 2, 1500, table_size, device)
    assert any(x.hashed for x in lv) and not lv[0].hashed
    gen = torch.Generator().manual_seed(table_size)
    for li, level in enumerate(lv):
        verts = torch.randint(0, level.resolution + 1, (500, 3), generator=gen, dtype=torch.int32)
        r = level.resolution
        verts[:3] = torch.tensor([[0, 0, 0], [r, r, r], [r, 0, 1]], dtype=torch.int32)
        expected = torch.tensor([python_row(v, level, table_size) for v in verts.tolist()])
        with ops.poisoned_outputs():
            rows = ops.hashgrid_index(verts.to(device), levels, li, table_size)
        twin = hashgrid_index_torch(verts.to(device), levels[li], table_size)
        assert torch.equal(rows.cpu().long(), expected) and torch.equal(twin.cpu(), expected)
        assert torch.equal(ops.hashgrid_index(verts.to(device), levels, li, table_size), rows)  # deterministic
        assert int(expected.min()) >= level.offset and int(expected.max()) < level.offset + level.size
        if level.hashed and table_size < 500:
            assert len(set(expected.tolist())) < len(set(map(tuple, verts.tolist())))  # collisions happen


@pytest.mark.parametrize("n", [1, 7, 1000])
@pytest.mark.parametrize("feats", [1, 2, 4])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_encoding_matches_twin(device, n, feats, dtype):
    gen = torch.Generator().manual_seed(n * 7 + feats)
    lv, levels, rows = layout(**SMALL, device=device)
    assert [x.hashed for x in lv] == [False, False, True, True, True]
    table = random_table(rows, feats, dtype, device, gen).requires_grad_(True)
    points = random_points(n, dtype, device, gen)
    with ops.poisoned_outputs():
        out = ops.hashgrid_encode(table, points, levels, SMALL["table_size"])
    ref = hashgrid_encode_torch(table, points, levels, SMALL["table_size"])
    assert out.shape == (n, 5 * feats) and out.dtype == dtype and torch.isfinite(out).all()
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    torch.testing.assert_close(out, ref, atol=tol, rtol=tol)
    g_out = torch.randn(out.shape, generator=gen, dtype=torch.float64).to(dtype).to(device)
    with ops.poisoned_outputs():
        (g_k,) = torch.autograd.grad(out, table, g_out)
    (g_t,) = torch.autograd.grad(ref, table, g_out)
    assert g_k.abs().sum() > 0
    torch.testing.assert_close(g_k, g_t, atol=tol * 10, rtol=tol * 10)


def test_points_on_cell_boundaries_and_box_faces(device):
    """Points on lattice vertices and cell faces (binary fractions k / 32, so x N_l is exact), on the box
    faces 0 and 1, outside the box and not finite (NaN reads as 0): at a vertex of a level (of the clamped
    point) its feature is that vertex's table row itself; kernel and twin agree everywhere, values and
    gradients."""
    lv, levels, rows = layout(4, 4, 32, 800, device)  # N = 4, 8, 16, 32; the last two hashed
    assert [x.resolution for x in lv] == [4, 8, 16, 32] and [x.hashed for x in lv] == [False, False, True, True]
    gen = torch.Generator().manual_seed(11)
    table = random_table(rows, 2, torch.float64, device, gen).requires_grad_(True)
    k = torch.randint(0, 33, (300, 3), generator=gen)
    k[100:200] = 8 * torch.randint(0, 5, (100, 3), generator=gen)  # vertices of every level
    k[200:] = 4 * torch.randint(0, 9, (100, 3), generator=gen)     # ... of N >= 8, cell faces of N = 4
    k[:6] = torch.tensor([[0, 0, 0], [32, 32, 32], [0, 32, 0], [32, 0, 16], [8, 8, 8], [31, 1, 32]])
    points = k.double() / 32
    points[:4] = torch.tensor([[-0.5, 0.25, 1.0], [1.5, 1.0, 0.0], [0.0, -1e-9, 1 + 1e-9], [2.0, 2.0, -2.0]],
                              dtype=torch.float64)
    points[6:8] = torch.tensor([[math.nan, 0.5, 0.25], [0.75, math.inf, -math.inf]], dtype=torch.float64)
    points = points.to(device)
    with ops.poisoned_outputs():
        out = ops.hashgrid_encode(table, points, levels, 800)
    ref = hashgrid_encode_torch(table, points, levels, 800)
    torch.testing.assert_close(out, ref, atol=1e-14, rtol=0)
    clamped = points.clamp(0, 1).cpu()
    for li, level in enumerate(lv):
        verts = (clamped * level.resolution).round().long()
        on_vertex = ((clamped * level.resolution - verts).abs() < 1e-12).all(-1)
        assert int(on_vertex.sum()) >= (100, 200, 200, 290)[li]
        idx = torch.tensor([python_row(v, level, 800) for v in verts[on_vertex].tolist()], device=device)
        torch.testing.assert_close(out[on_vertex.to(device), 2 * li:2 * li + 2], table.detach()[idx], atol=1e-15,
                                   rtol=0)
    g_out = torch.randn(out.shape, generator=gen, dtype=torch.float64).to(device)
    (g_k,) = torch.autograd.grad(out, table, g_out)
    (g_t,) = torch.autograd.grad(ref, table, g_out)
    torch.testing.assert_close(g_k, g_t, atol=1e-12, rtol=1e-12)


def test_dense_level_reproduces_a_trilinear_function(device):
    """f = a + b x + c y + d z + e xyz over a dense level's vertices (vertex units) is reproduced exactly."""
    res = 5
    lv, levels, rows = layout(1, res, res, 1 << 10, device)
    assert not lv[0].hashed and rows == 6 ** 3
    a, b, c, d, e = 0.3, -1.2, 0.7, 2.1, 0.45
    z, y, x = torch.meshgrid(*[torch.arange(res + 1, dtype=torch.float64)] * 3, indexing="ij")  # row x + 6y + 36z
    table = (a + b * x + c * y + d * z + e * x * y * z).reshape(-1, 1).to(device)
    gen = torch.Generator().manual_seed(3)
    points = random_points(500, torch.float64, device, gen, margin=0.0)
    out = ops.hashgrid_encode(table, points, levels, 1 << 10)[:, 0]
    px, py, pz = (points * res).unbind(-1)
    torch.testing.assert_close(out, a + b * px + c * py + d * pz + e * px * py * pz, atol=1e-12, rtol=0)


def test_gradcheck_float64(device):
    gen = torch.Generator().manual_seed(5)
    lv, levels, rows = layout(3, 2, 6, 40, device)
    assert lv[-1].hashed
    table = random_table(rows, 2, torch.float64, device, gen).requires_grad_(True)
    points = random_points(5, torch.float64, device, gen)
    assert torch.autograd.gradcheck(lambda t: hashgrid_encode_torch(t, points, levels, 40), (table,))
    assert torch.autograd.gradcheck(lambda t: ops.hashgrid_encode(t, points, levels, 40), (table,))


def test_half_table_accumulates_in_float32(device):
    """float16 storage: read into float32, output float32; the gradient is summed in float32 (then stored
    as float16): the sum of 4000 small contributions to the coarsest level keeps float32 accuracy."""
    gen = torch.Generator().manual_seed(9)
    lv, levels, rows = layout(**SMALL, device=device)
    table = random_table(rows, 2, torch.float16, device, gen).requires_grad_(True)
    points = random_points(4000, torch.float32, device, gen)
    with ops.poisoned_outputs():
        out = ops.hashgrid_encode(table, points, levels, SMALL["table_size"])
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, hashgrid_encode_torch(table, points, levels, SMALL["table_size"]), atol=1e-6,
                               rtol=1e-6)
    ref = hashgrid_encode_torch(table.double(), points.double(), levels, SMALL["table_size"])
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)  # float32 weights
    g_out = torch.rand(out.shape, generator=gen).to(device) * 1e-3
    (g_k,) = torch.autograd.grad(out, table, g_out)
    assert g_k.dtype == torch.float16
    t64 = table.detach().double().requires_grad_(True)
    (g_t,) = torch.autograd.grad(hashgrid_encode_torch(t64, points.double(), levels, SMALL["table_size"]), t64,
                                 g_out.double())
    torch.testing.assert_close(g_k.double(), g_t, atol=1e-5, rtol=2e-3)  # float16's rounding of the sums


def test_zero_gradients_are_skipped_exactly(device):
    """The backward skips a (point, level) whose gradient is zero (the sample buffer's unused slots): many
    copies of one point with zero gradient, rows with a single zero feature (which must still scatter),
    and ordinary rows give the float64 twin's gradient."""
    gen = torch.Generator().manual_seed(13)
    lv, levels, rows = layout(**SMALL, device=device)
    points = torch.cat([random_points(300, torch.float64, device, gen),
                        torch.full((200, 3), 0.37, dtype=torch.float64, device=device)])
    g_out = (torch.rand(500, 10, generator=gen, dtype=torch.float64) * 2 - 1).to(device)
    g_out[300:] = 0.0       # the padding: one point, zero gradient
    g_out[:100, 0::2] = 0.0  # one of each level's two features zero: not skipped
    g_out[100:150, 4:6] = 0.0  # one level of these rows zero: that level skipped, the others not
    table = random_table(rows, 2, torch.float64, device, gen).requires_grad_(True)
    (g_t,) = torch.autograd.grad(hashgrid_encode_torch(table, points, levels, SMALL["table_size"]), table, g_out)
    g_k = ops.hashgrid_table_grad(g_out, points, levels, SMALL["table_size"], table.shape)
    torch.testing.assert_close(g_k, g_t, atol=1e-12, rtol=1e-12)
    assert int((g_k != 0).sum()) > rows  # not vacuous: most rows received something


def ray_ordered_points(n_rays, per_ray, dtype, device, gen):
    """Samples ray by ray, consecutive in memory as the marcher writes them: short steps, so runs of them
    share a cell on the coarse levels (and rays start and end mid-run), some outside the box (clamped)."""
    origin = torch.rand(n_rays, 1, 3, generator=gen, dtype=torch.float64) * 1.2 - 0.1
    direction = torch.nn.functional.normalize(torch.randn(n_rays, 1, 3, generator=gen, dtype=torch.float64), dim=-1)
    t = torch.arange(per_ray, dtype=torch.float64).view(1, -1, 1) * 0.013
    return (origin + t * direction).reshape(-1, 3).to(dtype).to(device)


@pytest.mark.parametrize("run", [1, 2, 3, 8, 64])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_backward_runs_sum_shared_cells_to_the_twin_s_gradient(device, run, dtype):
    """A backward thread over `run` consecutive points (one scatter a cell they share) gives the twin's
    gradient: ray-ordered samples (long same-cell runs on the coarse levels), random points (few), zero
    gradients between them (skipped), and a point count that is no multiple of the run."""
    gen = torch.Generator().manual_seed(run * 5 + (dtype == torch.float64))
    lv, levels, rows = layout(**SMALL, device=device)
    points = torch.cat([ray_ordered_points(37, 29, dtype, device, gen), random_points(210, dtype, device, gen)])
    n = points.shape[0]
    assert n % 8 and n % 3
    g_out = (torch.rand(n, 10, generator=gen, dtype=torch.float64) * 2 - 1)
    g_out[torch.rand(n, generator=gen) < 0.2] = 0.0  # unused slots amid the used ones
    g_out[5:40, 1::2] = 0.0  # one feature of each level zero
    g_out = g_out.to(dtype).to(device)
    table = random_table(rows, 2, dtype, device, gen).requires_grad_(True)
    (g_t,) = torch.autograd.grad(hashgrid_encode_torch(table, points, levels, SMALL["table_size"]), table, g_out)
    g_k = ops.hashgrid_table_grad(g_out, points, levels, SMALL["table_size"], table.shape, run=run)
    tol = 1e-12 if dtype == torch.float64 else 2e-5  # float32: cells' sums added in another order
    torch.testing.assert_close(g_k, g_t, atol=tol, rtol=tol)
    assert int((g_k != 0).sum()) > rows // 2


def test_backward_run_must_be_positive():
    _, levels, rows = layout(**SMALL, device=torch.device("cpu"))
    with pytest.raises(ValueError, match="run"):
        ops.hashgrid_table_grad(torch.ones(4, 10), torch.rand(4, 3), levels, SMALL["table_size"], (rows, 2), run=0)


def test_unused_sample_slots_get_zero_gradient(monkeypatch):
    """A training step with a sample buffer larger than its demand: the encoding's gradient is exactly zero
    on the slots past the demand (so the backward's zero skip takes them all) and not on the used ones."""
    from gridnerf.ops import hashgrid as hashgrid_ops
    from gridnerf.scenes.procedural import make_procedural_scene

    seen = []
    original = hashgrid_ops.hashgrid_table_grad
    monkeypatch.setattr(hashgrid_ops, "hashgrid_table_grad",
                        lambda grad_out, *a: seen.append(grad_out.clone()) or original(grad_out, *a))
    scene = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=2)
    cfg = multires_config()
    cfg.occupancy.enabled = True
    cfg.occupancy.warmup_steps = 0
    trainer = _trainer(cfg, scene)
    trainer.train(steps=3)
    est = trainer.estimator
    demand = int(est.demand)
    assert seen and seen[-1].shape[0] > demand > 0, (seen[-1].shape, demand)
    last = seen[-1]
    assert torch.all(last[demand:] == 0)
    assert int((last[:demand] != 0).any(1).sum()) > demand // 2


def test_empty_and_bad_inputs(device):
    lv, levels, rows = layout(**SMALL, device=device)
    table = torch.rand(rows, 2, dtype=torch.float64, device=device, requires_grad=True)
    out = ops.hashgrid_encode(table, torch.zeros(0, 3, dtype=torch.float64, device=device), levels, 96)
    assert out.shape == (0, 10)
    out.sum().backward()
    assert torch.equal(table.grad, torch.zeros_like(table))
    with pytest.raises(TypeError):
        ops.hashgrid_encode(table, torch.rand(4, 3, device=device), levels, 96)
    with pytest.raises(ValueError):
        ops.hashgrid_encode(table, torch.rand(4, 2, dtype=torch.float64, device=device), levels, 96)
    with pytest.raises(ValueError):
        ops.hashgrid_encode(table, torch.rand(4, 3, dtype=torch.float64, device=device), levels.long(), 96)


def test_torch_twins_switch(device):
    gen = torch.Generator().manual_seed(2)
    lv, levels, rows = layout(**SMALL, device=device)
    table = random_table(rows, 2, torch.float64, device, gen)
    points = random_points(50, torch.float64, device, gen)
    with ops.torch_twins():
        twin = ops.hashgrid_encode(table, points, levels, 96)
    torch.testing.assert_close(twin, ops.hashgrid_encode(table, points, levels, 96), atol=1e-13, rtol=0)
    assert math.isfinite(float(twin.sum()))


# --------------------------------------------------------------------------- the multires field

BOX = torch.tensor([[-1.0, -0.5, -1.5], [1.0, 1.5, 0.5]])


def multires_config(**field):
    from gridnerf.config import Config

    cfg = Config()
    cfg.field.encoding = "multires"
    cfg.field.resolution = 20
    cfg.field.levels, cfg.field.log2_table_size = 4, 10
    cfg.field.base_resolution, cfg.field.max_resolution = 4, 32
    cfg.render.step_divisions = 64
    cfg.train.batch_rays = 256
    cfg.train.device = "cpu"
    cfg.train.lr_grid = 0.2
    cfg.occupancy.enabled = False
    for k, v in field.items():
        setattr(cfg.field, k, v)
    return cfg


def multires_field(device, dtype=torch.float64, seed=0, **field):
    from gridnerf.field_multires import field_from_config

    torch.manual_seed(seed)
    f = field_from_config(multires_config(**field).field, BOX).to(device=device, dtype=dtype)
    with torch.no_grad():  # a trained-looking table, not the near-zero start
        f.grid.uniform_(-1.0, 1.0)
    return f


def test_multires_field_encodes_the_box(device):
    """features(x) is the encoding of x normalised to the box; at the box's low corner each level reads its
    vertex (0, 0, 0) row; query runs the same under torch_twins(); a dense config stays a VoxelField."""
    from gridnerf.config import FieldConfig
    from gridnerf.field import VoxelField
    from gridnerf.field_multires import MultiresField, field_from_config

    field = multires_field(device)
    assert isinstance(field, MultiresField) and field.grid.shape == (sum(x.size for x in field.layout), 2)
    assert [x.hashed for x in field.layout] == [False, False, True, True] and field.resolution == (20, 20, 20)
    gen = torch.Generator().manual_seed(4)
    lo, hi = BOX.double().to(device)
    x = lo + (hi - lo) * random_points(300, torch.float64, device, gen)
    feats = field.features(x)
    ref = hashgrid_encode_torch(field.grid, ((x - lo) / (hi - lo)), field._levels, 1 << 10)
    torch.testing.assert_close(feats, ref, atol=1e-13, rtol=0)
    corner = field.features(lo[None])[0]
    rows = [lv.offset for lv in field.layout]
    torch.testing.assert_close(corner, field.grid.detach()[rows].reshape(-1), atol=1e-15, rtol=0)
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=gen, dtype=torch.float64), dim=-1).to(device)
    sigma, rgb = field.query(x, d)
    with ops.torch_twins():
        sigma_t, rgb_t = field.query(x, d)
    torch.testing.assert_close(sigma, sigma_t, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(rgb, rgb_t, atol=1e-12, rtol=1e-12)
    assert sigma.shape == (300,) and float(sigma.detach().std()) > 0 and torch.equal(field.density(x), sigma)
    sigma.sum().backward()
    assert float(field.grid.grad.abs().sum()) > 0
    assert type(field_from_config(FieldConfig(resolution=8), BOX)) is VoxelField


def test_multires_fit_box_upsample_and_state_dict(device):
    """fit_box keeps every feature and zeroes density outside the new box; upsample moves only the
    lattice; a state dict restores table, box, fit and lattice into a freshly built field."""
    field = multires_field(device)
    gen = torch.Generator().manual_seed(6)
    lo, hi = BOX.double().to(device)
    x = lo + (hi - lo) * random_points(400, torch.float64, device, gen, margin=0.0)
    before = field.features(x)
    table = field.grid
    field.upsample(24)
    assert field.resolution == (24, 24, 24) and field.grid is table
    inner = torch.tensor([[-0.5, 0.0, -1.0], [0.5, 1.0, 0.0]], device=device)
    field.fit_box(inner, 24)
    assert field.fitted and field.resolution == (24, 24, 24) and field.grid is table
    torch.testing.assert_close(field.features(x), before, atol=0, rtol=0)
    inside = ((x >= inner[0]) & (x <= inner[1])).all(-1)
    sigma = field.density(x)
    assert 20 < int(inside.sum()) < 380 and torch.all(sigma[~inside] == 0) and torch.all(sigma[inside] > 0)
    torch.testing.assert_close(field.voxel_size(), ((inner[1] - inner[0]) / 23).double())
    fresh = multires_field(device, seed=1)
    fresh.load_state_dict(field.state_dict())
    assert fresh.fitted and fresh.resolution == (24, 24, 24)
    assert torch.equal(fresh.aabb, field.aabb) and torch.equal(fresh.encoding_box, field.encoding_box)
    torch.testing.assert_close(fresh.density(x), sigma, atol=0, rtol=0)


def _trainer(cfg, scene):
    from gridnerf.train import Trainer

    return Trainer(cfg, scene)


def test_multires_field_trains():
    from gridnerf.config_rules import validate
    from gridnerf.field_multires import MultiresField
    from gridnerf.scenes.procedural import make_procedural_scene

    scene = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=2)
    cfg = multires_config()
    validate(cfg)
    trainer = _trainer(cfg, scene)
    assert isinstance(trainer.field, MultiresField)
    start = trainer.evaluate(with_ssim=False).psnr
    trainer.train(steps=80)
    end = trainer.evaluate(with_ssim=False).psnr
    assert end > start + 4.0, (start, end)  # 12.5 -> ~18.5 dB


def test_multires_config_keys():
    from gridnerf.config_rules import validate
    from gridnerf.configfile import loads
    from gridnerf.errors import ConfigError

    cfg = loads('[field]\nencoding = "multires"\nlevels = 8\nfeatures_per_level = 4\nlog2_table_size = 14\n'
                'base_resolution = 8\nmax_resolution = 256\n', "inline")
    validate(cfg)
    fc = cfg.field
    assert (fc.encoding, fc.levels, fc.features_per_level, fc.log2_table_size, fc.base_resolution,
            fc.max_resolution) == ("multires", 8, 4, 14, 8, 256)
    bad = [("encoding", "hash", "'dense' or 'multires'"), ("max_resolution", 3, "must not be below"),
           ("upsample_steps", [10], "upsample_steps"), ("levels", 0, "in 1..64")]
    for key, value, message in bad:
        cfg = multires_config(**{key: value})
        with pytest.raises(ConfigError, match=message):
            validate(cfg)
    cfg = multires_config()
    cfg.train.tv_weight = 0.1
    with pytest.raises(ConfigError, match="tv_weight"):
        validate(cfg)


def test_multires_checkpoint_round_trip(tmp_path, monkeypatch):
    from gridnerf.checkpoint import load_checkpoint, restore_trainer, save_checkpoint
    from gridnerf.scenes.procedural import make_procedural_scene

    scene = make_procedural_scene("spheres", resolution=16, n_train=2, n_test=1)
    cfg = multires_config()
    trainer = _trainer(cfg, scene)
    trainer.train(steps=3)
    path = save_checkpoint(trainer, tmp_path / "ckpt.pt")
    other = _trainer(cfg, scene)
    restore_trainer(other, load_checkpoint(path), path)
    assert torch.equal(other.field.grid, trainer.field.grid) and other.global_step == 3
