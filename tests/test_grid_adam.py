"""train.grid_adam = "masked": the masked Adam kernel against its twin and against torch.optim.Adam, the
optimiser's state against torch's, and training with it (CPU; cuda when present)."""
import io

import pytest
import torch

from gridnerf.config import Config
from gridnerf.scenes.procedural import make_procedural_scene
from gridnerf.grid_adam import MaskedGridAdam
from gridnerf.ops import masked_adam
from gridnerf.twins import masked_adam_torch
from gridnerf.train import Trainer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def adam_inputs(n, gen, device, zero_fraction=0.5):
    """Parameter, gradient (a share of it exactly zero, as untouched grid elements) and moments [n]."""
    param = torch.randn(n, generator=gen)
    grad = torch.randn(n, generator=gen) * 0.3
    grad[torch.rand(n, generator=gen) < zero_fraction] = 0.0
    exp_avg = torch.randn(n, generator=gen) * 0.05
    exp_avg_sq = torch.rand(n, generator=gen) * 0.01
    return [t.to(device) for t in (param, grad, exp_avg, exp_avg_sq)]


@pytest.mark.parametrize("n", [1, 7, 1000, 4097])
@pytest.mark.parametrize("skipped", [False, True])
def test_masked_adam_matches_twin(device, n, skipped):
    gen = torch.Generator().manual_seed(n)
    kernel = adam_inputs(n, gen, device)
    twin = [t.clone() for t in kernel]
    before = [t.clone() for t in kernel]
    scalars = [torch.tensor([0.07], device=device), torch.tensor([5.0], device=device),
               torch.tensor([1.0 if skipped else 0.0], device=device)]
    masked_adam(*kernel, *scalars, 0.9, 0.99, 1e-15)
    masked_adam_torch(*twin, *scalars, 0.9, 0.99, 1e-15)
    for a, b in zip(kernel, twin):
        torch.testing.assert_close(a, b, rtol=2e-6, atol=1e-7)
    untouched = (before[1] == 0) | skipped
    for after, was in zip(kernel, before):  # untouched elements keep their parameter and moments
        assert torch.equal(after[untouched], was[untouched])
    assert skipped or n == 1 or not torch.equal(kernel[0], before[0])


def test_masked_adam_with_every_gradient_nonzero_is_torch_adam(device):
    """Where every element is touched every step, the masked update is Adam's, step for step."""
    gen = torch.Generator().manual_seed(3)
    start = torch.randn(6, 5, 4, 3, generator=gen).to(device)
    grads = [(torch.randn(6, 5, 4, 3, generator=gen) + 0.1).to(device) for _ in range(6)]
    params = {}
    for name, cls in (("masked", MaskedGridAdam), ("torch", torch.optim.Adam)):
        p = torch.nn.Parameter(start.clone())
        opt = cls([{"params": [p], "lr": 0.05, "name": "grid"}], betas=(0.9, 0.99), eps=1e-15)
        for g in grads:
            p.grad = g.clone()
            opt.step()
        params[name] = (p.detach(), opt.state[p])
    (pm, sm), (pt, st) = params["masked"], params["torch"]
    torch.testing.assert_close(pm, pt, rtol=1e-5, atol=1e-6)
    for key in ("exp_avg", "exp_avg_sq"):
        torch.testing.assert_close(sm[key], st[key], rtol=1e-5, atol=1e-7)  # torch lerps: other rounding
    assert float(sm["step"]) == float(st["step"]) == 6.0


def test_masked_optimizer_steps_mlp_groups_as_torch_and_skips_non_finite_steps():
    """The other groups get torch's fused Adam; found_inf skips the grid's update and its step count;
    the state dict is torch.optim.Adam's (loads both ways)."""
    gen = torch.Generator().manual_seed(5)
    grid = torch.nn.Parameter(torch.randn(4, 4, 4, 2, generator=gen))
    weight = torch.nn.Parameter(torch.randn(3, 3, generator=gen))
    twin_weight = torch.nn.Parameter(weight.detach().clone())
    groups = lambda g, w: [{"params": [g], "lr": 0.1, "name": "grid"}, {"params": [w], "lr": 0.01, "name": "mlp"}]
    opt = MaskedGridAdam(groups(grid, weight), betas=(0.9, 0.99), eps=1e-15, fused=True)
    ref = torch.optim.Adam([{"params": [twin_weight], "lr": 0.01}], betas=(0.9, 0.99), eps=1e-15, fused=True)
    for _ in range(3):
        g = torch.randn(3, 3, generator=gen)
        weight.grad, twin_weight.grad = g.clone(), g.clone()
        grid.grad = torch.randn(4, 4, 4, 2, generator=gen)
        opt.step()
        ref.step()
    assert torch.equal(weight, twin_weight)
    frozen = grid.detach().clone()
    opt.found_inf = torch.ones(())
    grid.grad = torch.randn(4, 4, 4, 2, generator=gen)
    opt.step()
    assert torch.equal(grid, frozen) and float(opt.state[grid]["step"]) == 3.0
    buf = io.BytesIO()
    torch.save(opt.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    plain = torch.optim.Adam(groups(torch.nn.Parameter(grid.detach().clone()),
                                    torch.nn.Parameter(weight.detach().clone())), betas=(0.9, 0.99), eps=1e-15)
    plain.load_state_dict(state)
    back = MaskedGridAdam(groups(torch.nn.Parameter(grid.detach().clone()),
                                 torch.nn.Parameter(weight.detach().clone())), betas=(0.9, 0.99), eps=1e-15)
    back.load_state_dict(plain.state_dict())
    assert torch.equal(back.state_dict()["state"][0]["exp_avg"], opt.state[grid]["exp_avg"])


def test_training_with_masked_grid_adam():
    """A procedural scene trains with the masked grid update (and its grid upsample rebuilds the optimiser)
    to a PSNR near the dense update's."""
    scene = make_procedural_scene("spheres", resolution=24, n_train=12, n_test=2)
    psnrs = {}
    for kind in ("dense", "masked"):
        cfg = Config()
        cfg.field.resolution = 32
        cfg.field.initial_resolution = 16
        cfg.field.upsample_steps = [150]
        cfg.render.step_divisions = 96
        cfg.occupancy.resolution = 32
        cfg.occupancy.warmup_steps = 64
        cfg.train.batch_rays = 512
        cfg.train.steps = 300
        cfg.train.lr_grid = 0.2
        cfg.train.device = "cpu"
        cfg.train.grid_adam = kind
        trainer = Trainer(cfg, scene)
        assert isinstance(trainer.optimizer, MaskedGridAdam) == (kind == "masked")
        trainer.train()
        psnrs[kind] = trainer.evaluate(with_ssim=False).psnr
    assert psnrs["masked"] > 24.0 and psnrs["masked"] > psnrs["dense"] - 2.0, psnrs
