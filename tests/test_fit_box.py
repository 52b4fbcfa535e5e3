"""field.fit_box: the latent grid moves onto the occupancy grid's tightened box, so its resolution is
spent on the occupied region only ("skip the wasted bounding box")."""
import pytest
import torch

from gridnerf.checkpoint import load_checkpoint, restore_trainer, save_checkpoint
from gridnerf.config import Config
from gridnerf.config_rules import validate
from gridnerf.scenes.procedural import make_procedural_scene
from gridnerf.rays import camera_rays
from gridnerf.errors import ConfigError
from gridnerf.field import VoxelField
from gridnerf.metrics import psnr
from gridnerf.reference import render_rays_dense
from gridnerf.train import Trainer

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def affine_field(device, res=(9, 8, 10)):
    """A field whose features are affine in world x (trilinear keeps them exactly), 3 features."""
    field = VoxelField(BOX.to(device), res, feat_dim=3, hidden=16, geo_feat_dim=4, sh_degree=1).to(device)
    axes = [torch.linspace(-1, 1, r, device=device) for r in res]
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    coef = torch.tensor([[0.5, -1.0, 2.0], [1.5, 0.3, -0.7], [-0.2, 0.9, 0.4]], device=device)
    with torch.no_grad():
        field.grid.copy_(x @ coef.T + torch.tensor([0.1, -0.3, 0.2], device=device))
    return field, coef


def test_fit_box_keeps_the_field_inside_and_empties_the_outside(device):
    field, coef = affine_field(device)
    inner = torch.tensor([[-0.3, -0.9, -0.5], [0.5, 0.7, 0.1]], device=device)
    x_in = inner[0] + torch.rand(500, 3, device=device) * (inner[1] - inner[0])
    before_f, before_sigma = field.features(x_in), field.density(x_in)
    field.fit_box(inner, 20)
    assert field.fitted and field.resolution == (10, 20, 8)  # longest side (y, 1.6) gets 20 vertices
    torch.testing.assert_close(field.aabb, inner)
    torch.testing.assert_close(field.features(x_in), before_f, atol=2e-5, rtol=0)
    torch.testing.assert_close(field.density(x_in), before_sigma, atol=2e-5, rtol=1e-5)
    outside = torch.tensor([[0.9, 0.0, 0.0], [0.0, -0.95, 0.0], [0.0, 0.0, 0.5]], device=device)
    assert (field.density(outside) == 0).all() and (field.decode(outside)[0] == 0).all()
    assert (field.density(x_in) > 0).all()
    assert field.shape_for(40) == (20, 40, 15)
    # the state dict carries the box and the flag: a fresh field loads it as fitted
    again = VoxelField(BOX.to(device), field.resolution, feat_dim=3, hidden=16, geo_feat_dim=4, sh_degree=1).to(device)
    again.load_state_dict(field.state_dict())
    assert again.fitted and again.shape_for(40) == (20, 40, 15)
    assert (again.density(outside) == 0).all()
    # a state dict from before fit_box (no _fitted) loads as unfitted
    old = {k: v for k, v in VoxelField(BOX.to(device), 4).state_dict().items() if k != "_fitted"}
    plain = VoxelField(BOX.to(device), 4).to(device)
    plain.load_state_dict(old)
    assert not plain.fitted and plain.shape_for(40) == (40, 40, 40)


def fit_config(fit=True):
    cfg = Config()
    cfg.field.resolution = 24
    cfg.field.initial_resolution = 12
    cfg.field.upsample_steps = [200]
    cfg.field.fit_box = fit
    cfg.render.step_divisions = 96
    cfg.train.batch_rays = 512
    cfg.train.steps = 260
    cfg.train.lr_grid = 0.2
    cfg.train.device = "cpu"
    cfg.occupancy.resolution = 32
    cfg.occupancy.warmup_steps = 48
    cfg.occupancy.update_every = 8
    cfg.occupancy.tighten_box = True
    cfg.occupancy.tighten_step = 120  # past the young field's floaters
    cfg.occupancy.max_samples = 1 << 15
    return cfg


def test_trainer_fits_the_grid_to_the_tightened_box_and_renders_like_the_reference(tmp_path):
    scene = make_procedural_scene("sphere", resolution=20, n_train=24, n_test=2)
    trainer = Trainer(fit_config(), scene)
    trainer.train(steps=119)
    assert not trainer.estimator.tightened and not trainer.field.fitted
    trainer.train(steps=130)  # the box tightened at step 120, the grid moved onto it
    est, field = trainer.estimator, trainer.field
    assert est.tightened and field.fitted
    torch.testing.assert_close(field.aabb, est.aabb)
    assert (field.aabb[1] - field.aabb[0] < 1.8).all()  # a real crop of the [-1, 1]^3 scene box
    assert max(field.resolution) == 12 and (field.voxel_size() < 2.0 / 11).all()  # finer voxels, same count
    assert trainer.optimizer.param_groups[0]["params"][0] is field.grid
    trainer.train()
    assert max(field.resolution) == 24 and field.resolution == field.shape_for(24)  # upsampled in shape
    cams = scene.test.cameras
    for i in range(len(scene.test)):
        fast, _ = trainer.render_view(scene.test, i)
        o, d = camera_rays(cams.c2w[i], cams.intrinsics[i], cams.width, cams.height)
        with torch.no_grad():
            dense = render_rays_dense(field, o, d, trainer.aabb, trainer.eval_step_size, trainer.background)
        assert float(psnr(fast, dense.rgb.reshape(fast.shape))) >= 40.0  # nothing of the field lies outside
        assert float(psnr(fast, scene.test.images[i])) > 20.0
    # a checkpoint brings the fitted grid back: same shape, box and renders
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(trainer, path)
    other = Trainer(fit_config(), scene)
    restore_trainer(other, load_checkpoint(path))
    assert other.field.fitted and other.field.resolution == field.resolution
    torch.testing.assert_close(other.field.aabb, field.aabb)
    torch.testing.assert_close(other.render_view(scene.test, 0)[0], trainer.render_view(scene.test, 0)[0])


def test_fit_box_needs_a_tightened_occupancy_box():
    cfg = fit_config()
    cfg.occupancy.tighten_box = False
    with pytest.raises(ConfigError, match="field.fit_box"):
        validate(cfg)
    validate(fit_config())


def test_a_fitted_fields_visibility_snapshot_covers_the_heads_box():
    """The head's probe reads its density snapshot as spanning the head's (scene) box: a Distiller of a
    fitted field must bake it over that box, not the field's smaller one, and never share the field's
    box tensor (fit_box writes into it)."""
    from gridnerf.config import VisibilityConfig
    from gridnerf.visibility import Distiller, MarchGrid, head_from_config

    field, _ = affine_field("cpu")
    baked = MarchGrid.from_field(field, 6)
    assert baked.aabb.data_ptr() != field.aabb.data_ptr()
    field.fit_box(torch.tensor([[-0.3, -0.9, -0.5], [0.5, 0.7, 0.1]]), 12)
    torch.testing.assert_close(baked.aabb, BOX)  # the earlier snapshot keeps its own box
    head = head_from_config(VisibilityConfig(resolution=4, probe_samples=2), BOX)
    dist = Distiller(head, field=field, grid_resolution=9)
    torch.testing.assert_close(dist.grid.aabb, BOX)
    outside = dist.grid.density[0]  # the x = -1 face lies outside the fitted box: density 0 there
    assert (outside == 0).all() and (dist.grid.density[3:6, 1:7, 2:5] > 0).all()  # vertices inside
    assert (dist.grid.density[:, 7] == 0).all()  # y = 0.75, past the fitted 0.7
    dist.refresh()
    torch.testing.assert_close(dist.grid.aabb, BOX)
