"""field.density_activation: softplus (the default) or Instant-NGP's truncated exp, on both encodings."""
import math

import pytest
import torch

from gridnerf.config import Config
from gridnerf.config_rules import validate
from gridnerf.configfile import resolve_config
from gridnerf.errors import ConfigError
from gridnerf.field import EXP_CLAMP, density_activation
from gridnerf.field_multires import field_from_config


def raw_inputs(dtype=torch.float64):
    """Raw densities over the range a trained field produces, and past the clamp."""
    g = torch.Generator().manual_seed(3)
    return torch.cat([torch.empty(200, dtype=dtype).uniform_(-12.0, 12.0, generator=g),
                      torch.tensor([EXP_CLAMP - 1e-3, EXP_CLAMP + 0.5, 40.0, 120.0, -80.0], dtype=dtype)])


def test_exp_values_and_clamp():
    x = raw_inputs()
    y = density_activation(x, "exp")
    assert torch.allclose(y, torch.exp(torch.clamp(x, max=EXP_CLAMP)), rtol=1e-15, atol=0)
    below = x < EXP_CLAMP
    assert torch.allclose(y[below], torch.exp(x[below]), rtol=1e-15, atol=0)
    assert torch.isfinite(y).all() and float(y.max()) == pytest.approx(math.exp(EXP_CLAMP), rel=1e-12)
    # float32: exp(120) would overflow to inf without the clamp
    y32 = density_activation(x.float(), "exp")
    assert torch.isfinite(y32).all()


def test_exp_gradient_is_its_value_even_past_the_clamp():
    x = raw_inputs().requires_grad_(True)
    y = density_activation(x, "exp")
    w = torch.linspace(0.5, 1.5, x.shape[0], dtype=x.dtype)
    (y * w).sum().backward()
    assert torch.allclose(x.grad, w * y.detach(), rtol=1e-14, atol=0)
    assert (x.grad[x.detach() > EXP_CLAMP] > 0).all()  # a clamped raw density is still pushed back down
    below = (torch.rand(16, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 10 - 5)
    assert torch.autograd.gradcheck(lambda t: density_activation(t, "exp"), (below.requires_grad_(True),))


def test_softplus_is_unchanged():
    x = raw_inputs()
    assert torch.equal(density_activation(x, "softplus"), torch.nn.functional.softplus(x))


def small_field_config(encoding: str, activation: str) -> Config:
    sets = [f"field.encoding={encoding}", f"field.density_activation={activation}", "field.hidden=16",
            "field.resolution=12", "field.initial_resolution=0", "field.upsample_steps=[]", "train.tv_weight=0",
            "field.levels=4", "field.log2_table_size=10", "field.max_resolution=64", "field.base_resolution=4"]
    return resolve_config("tiny", sets)


@pytest.mark.parametrize("encoding", ["dense", "multires"])
def test_fields_decode_with_the_configured_activation(encoding):
    """Both encodings' density is activation(raw + density_shift) of the density net's first output."""
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    fields = {}
    for act in ("softplus", "exp"):
        cfg = small_field_config(encoding, act)
        validate(cfg)
        torch.manual_seed(0)
        fields[act] = field_from_config(cfg.field, aabb).double()
    x = torch.rand(300, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5)) * 1.8 - 0.9
    raw = fields["exp"].density_net(fields["exp"].features(x))[:, 0] + fields["exp"].density_shift
    sigma_exp = fields["exp"].density(x)
    assert torch.allclose(sigma_exp, torch.exp(raw), rtol=1e-12, atol=0)
    sigma_softplus = fields["softplus"].density(x)  # the same parameters (same seed): only the activation differs
    assert torch.allclose(sigma_softplus, torch.nn.functional.softplus(raw), rtol=1e-12, atol=0)
    assert not torch.allclose(sigma_exp, sigma_softplus)


def test_unknown_activation_is_refused():
    with pytest.raises(ConfigError, match=r"field\.density_activation.*'softplus' or 'exp', not 'relu'"):
        resolve_config("tiny", ["field.density_activation=relu"])
