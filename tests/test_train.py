"""Training-loss terms: the sampled total-variation penalty (train.tv_weight)."""
import torch

from gridnerf.config import Config
from gridnerf.data.procedural import make_procedural_scene
from gridnerf.field import grid_tv
from gridnerf.train import Trainer


def test_grid_tv_of_an_affine_grid_is_its_squared_slopes():
    """g = a x + b y + c z (+ per-feature offsets): every neighbour difference is exactly the slope."""
    res = (5, 7, 4)
    a, b, c = 0.3, -1.1, 2.0
    ii, jj, kk = torch.meshgrid(*[torch.arange(r, dtype=torch.float64) for r in res], indexing="ij")
    g = torch.stack([a * ii + b * jj + c * kk + off for off in (0.0, 5.0, -2.0)], -1).requires_grad_(True)
    tv = grid_tv(g, 1000, torch.Generator().manual_seed(0))
    torch.testing.assert_close(tv, torch.tensor(a * a + b * b + c * c, dtype=torch.float64))
    (grad,) = torch.autograd.grad(tv, g)
    assert grad.abs().sum() > 0
    flat = torch.zeros(3, 3, 3, 2, dtype=torch.float64)
    assert float(grid_tv(flat, 50)) == 0.0


def full_tv(grid):
    return sum(float((grid.diff(dim=a) ** 2).mean()) for a in range(3))


def test_tv_weight_smooths_the_trained_grid():
    scene = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=1)
    grids = {}
    for weight in (0.0, 1.0):
        cfg = Config()
        cfg.field.resolution = 20
        cfg.render.step_divisions = 64
        cfg.train.batch_rays = 256
        cfg.train.device = "cpu"
        cfg.train.tv_weight = weight
        cfg.occupancy.enabled = False
        trainer = Trainer(cfg, scene)
        trainer.train(steps=40)
        grids[weight] = trainer.field.grid.detach()
    assert full_tv(grids[1.0]) < 0.5 * full_tv(grids[0.0])
