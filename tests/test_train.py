"""Training-loss terms: the sampled total-variation penalty (train.tv_weight) and random backgrounds."""
import torch

from helpers import tiny_config
from gridnerf.scenes.procedural import make_procedural_scene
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
        trainer = Trainer(tiny_config(tv_weight=weight), scene)
        trainer.train(steps=40)
        grids[weight] = trainer.field.grid.detach()
    assert full_tv(grids[1.0]) < 0.5 * full_tv(grids[0.0])


def test_random_background_recomposites_the_target():
    """Each ray gets its own colour b; its target becomes image + (b - scene background) (1 - alpha), which is
    what the RGBA pixel composited over b would have been."""
    scene = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=1)
    trainer = Trainer(tiny_config(random_background=True), scene)
    gen_state = trainer.generator.get_state()
    o, d, target, background = trainer.sample_batch(512)
    assert background.shape == (512, 3) and 0 <= float(background.min()) and float(background.max()) <= 1
    assert float(background.std(0).min()) > 0.2  # a colour per ray, not one per batch
    trainer.generator.set_state(gen_state)  # replay the draw to find the pixels
    n_img, h, w = scene.train.images.shape[:3]
    flat = torch.randint(0, n_img * h * w, (512,), generator=trainer.generator)
    img, row, col = flat // (h * w), (flat % (h * w)) // w, flat % w
    alpha = scene.train.alpha[img, row, col][:, None]
    premultiplied = scene.train.images[img, row, col] - (1.0 - alpha)  # the white background taken out
    torch.testing.assert_close(target, premultiplied + background * (1.0 - alpha))
    assert float(alpha.min()) < 0.01 and float(alpha.max()) > 0.99  # both sky and object pixels drawn

    plain = Trainer(tiny_config(), scene)
    o2, d2, target2, background2 = plain.sample_batch(512)
    assert background2.shape == (3,) and torch.equal(target2, scene.train.images[img, row, col])


def test_random_background_trains_and_needs_alpha():
    scene = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=2)
    trainer = Trainer(tiny_config(random_background=True, steps=400), scene)
    trainer.train()
    assert trainer.evaluate(with_ssim=False).psnr > 21.0  # over the white background: 22.7 dB (18.7 without)
    scene.train.alpha = None
    import pytest

    from gridnerf.errors import GridNerfError

    with pytest.raises(GridNerfError, match="random_background needs training images with an alpha"):
        Trainer(tiny_config(random_background=True), scene)


def test_train_jitter_moves_each_origin_back_by_a_fraction_of_a_step():
    """render.train_jitter: a step's rays are the sampled ones with origins moved back along the (unit)
    direction by u * step, u uniform in [0, 1) per ray; the renderer's samples then start off the grid of
    whole steps from the camera."""
    scene = make_procedural_scene("spheres", resolution=16, n_train=6, n_test=1)
    cfg = tiny_config()
    cfg.render.train_jitter = True
    trainer = Trainer(cfg, scene)
    state = trainer.generator.get_state()
    o0, d0 = trainer.sample_batch(400)[:2]
    trainer.generator.set_state(state)
    o, d, out, loss = trainer._device_step(400)
    torch.testing.assert_close(d, d0)
    back = ((o0 - o) * d0).sum(-1) / trainer.train_step_size  # in steps
    torch.testing.assert_close(o, o0 - back[:, None] * trainer.train_step_size * d0, atol=1e-6, rtol=0)
    assert 0 <= float(back.min()) and float(back.max()) < 1 and float(back.std()) > 0.2
    assert torch.isfinite(loss)
