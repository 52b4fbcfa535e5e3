"""Half-precision table storage of the hash grid (field.table_dtype = "float16", ops.hashgrid_encode's
read_dtype): the forward reads a float16 copy of a float32 table, the gradient is the float32 table's."""
import pytest
import torch

from gridnerf import ops
from gridnerf.twins.hashgrid import hashgrid_encode_torch
from test_hashgrid import SMALL, layout, multires_config, random_points, random_table

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_forward_reads_the_rounded_table_and_the_gradient_is_the_float32_one(device):
    gen = torch.Generator().manual_seed(11)
    _, levels, rows = layout(**SMALL, device=device)
    table = (random_table(rows, 2, torch.float32, device, gen) * 0.37).requires_grad_(True)
    assert not torch.equal(table.detach().half().float(), table.detach())  # rounding changes it
    points = random_points(3000, torch.float32, device, gen)
    g_out = (torch.rand(3000, 2 * SMALL["n_levels"], generator=gen) - 0.5).to(device)
    with ops.poisoned_outputs():
        half = ops.hashgrid_encode(table, points, levels, SMALL["table_size"], torch.float16)
    assert half.dtype == torch.float32
    rounded = hashgrid_encode_torch(table.detach().half(), points, levels, SMALL["table_size"])
    torch.testing.assert_close(half, rounded, atol=1e-6, rtol=1e-6)
    full = ops.hashgrid_encode(table, points, levels, SMALL["table_size"])
    gap = float((half - full).detach().abs().max())
    assert 1e-5 < gap < 1e-3, gap  # float16's rounding of values ~0.37, and no more
    (g_half,) = torch.autograd.grad(half, table, g_out)
    (g_full,) = torch.autograd.grad(full, table, g_out)
    assert g_half.dtype == torch.float32
    # the same float32 terms; on CUDA the atomics add them in another order each launch
    torch.testing.assert_close(g_half, g_full, atol=5e-6, rtol=1e-5)
    with ops.torch_twins():
        twin = ops.hashgrid_encode(table, points, levels, SMALL["table_size"], torch.float16)
        (g_twin,) = torch.autograd.grad(twin, table, g_out)
    torch.testing.assert_close(twin, half, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(g_twin, g_full, atol=5e-6, rtol=1e-5)  # float32 sums in another order


def test_read_dtype_needs_a_float32_table(device):
    _, levels, rows = layout(**SMALL, device=device)
    gen = torch.Generator().manual_seed(1)
    table = random_table(rows, 2, torch.float64, device, gen)
    with pytest.raises(TypeError, match="read_dtype"):
        ops.hashgrid_encode(table, random_points(4, torch.float64, device, gen), levels, 96, torch.float16)


def test_a_float16_table_field_trains_and_keeps_float32_weights():
    from gridnerf.config_rules import validate
    from gridnerf.scenes.procedural import make_procedural_scene
    from gridnerf.train import Trainer

    scene = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=2)
    cfg = multires_config(table_dtype="float16")
    validate(cfg)
    trainer = Trainer(cfg, scene)
    assert trainer.field.grid.dtype == torch.float32 and trainer.field.table_read_dtype == torch.float16
    with torch.no_grad():
        trainer.field.grid.uniform_(-0.5, 0.5)
        x = torch.rand(64, 3) * 2 - 1
        half = trainer.field.features(x)
        trainer.field.table_read_dtype = None
        full = trainer.field.features(x)
        trainer.field.table_read_dtype = torch.float16
        trainer.field.grid.uniform_(-1e-4, 1e-4)
    assert 0 < float((half - full).abs().max()) < 1e-3
    start = trainer.evaluate(with_ssim=False).psnr
    trainer.train(steps=80)
    end = trainer.evaluate(with_ssim=False).psnr
    assert end > start + 4.0, (start, end)  # as the float32 table's test_multires_field_trains
    assert trainer.field.grid.dtype == torch.float32


def test_table_dtype_config_errors():
    from gridnerf.config import Config
    from gridnerf.config_rules import validate
    from gridnerf.errors import ConfigError

    cfg = Config()
    cfg.field.table_dtype = "float16"
    with pytest.raises(ConfigError, match="'field.table_dtype' = 'float16' needs 'field.encoding' = 'multires'"):
        validate(cfg)
    with pytest.raises(ConfigError, match="'float32' or 'float16'"):
        validate(multires_config(table_dtype="bfloat16"))
