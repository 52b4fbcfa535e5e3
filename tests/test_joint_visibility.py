"""Joint distillation of the visibility head during Trainer training ([visibility] enabled = true):
stop-gradient (the field trains bit-identically with it on), the head learns, checkpoints resume it,
non-finite steps are skipped on device, and (on CUDA) a distillation step does not sync the host."""
from __future__ import annotations

import pytest
import torch

from helpers import cuda_syncs_raise
from gridnerf.checkpoint import load_checkpoint, restore_trainer, save_checkpoint
from gridnerf.configfile import resolve_config
from gridnerf.errors import CheckpointError

SMALL = ["scene.resolution=16", "scene.n_train=4", "scene.n_test=1", "train.batch_rays=256",
         "field.resolution=8", "occupancy.resolution=8", "occupancy.update_every=2", "occupancy.warmup_steps=2",
         "occupancy.max_samples=1024", "render.step_divisions=32", "train.steps=12"]
JOINT = ["visibility.enabled=true", "visibility.warmup_steps=2", "visibility.batch=256", "visibility.resolution=8",
         "visibility.hidden=32", "visibility.refresh_every=3"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def cfg(*extra):
    return resolve_config("tiny", SMALL + list(extra))


@pytest.fixture(scope="module")
def scene():
    from gridnerf.train import scene_from_config

    return scene_from_config(cfg(), torch.device("cpu"))


def trainer(config, scene):
    from gridnerf.train import Trainer

    return Trainer(config, scene=scene)


def tensors(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("variant", [[], ["field.initial_resolution=4", "field.upsample_steps=[5]"]],
                         ids=["fixed", "coarse-to-fine"])
def test_joint_distillation_leaves_field_training_bit_identical(scene, variant):
    """Same seed, joint distillation off vs on: field, optimiser, estimator and every random stream end
    bit-identical (the head's targets are stop-gradient and its randomness is its own)."""
    off = trainer(cfg(*variant), scene)
    on = trainer(cfg(*variant, *JOINT), scene)
    assert off.visibility is None and on.visibility is not None
    head0 = tensors(on.visibility.head)
    off.train(steps=12)
    on.train(steps=12)
    assert on.visibility.steps == 10  # field steps 2..11
    for k, v in tensors(off.field).items():
        assert torch.equal(v, on.field.state_dict()[k]), k
    so, sn = off.optimizer.state_dict()["state"], on.optimizer.state_dict()["state"]
    for i in so:
        for k in so[i]:
            assert torch.equal(torch.as_tensor(so[i][k]), torch.as_tensor(sn[i][k])), (i, k)
    for k, v in off.estimator.state_dict().items():
        assert torch.equal(v, on.estimator.state_dict()[k]), k
    assert torch.equal(off.generator.get_state(), on.generator.get_state())
    assert any(not torch.equal(v, on.visibility.head.state_dict()[k]) for k, v in head0.items())
    if variant:  # the snapshot followed the upsampled field (refresh at distillation steps 3, 6, 9)
        assert tuple(on.visibility.distiller.grid.density.shape) == on.field.resolution == (8, 8, 8)


def test_joint_distillation_leaves_global_rng_alone(scene):
    """Building and running the head draws nothing from torch's global CPU generator."""
    torch.manual_seed(123)
    off = trainer(cfg(), scene)
    off.train(steps=6)
    after_off = torch.get_rng_state()
    torch.manual_seed(123)
    on = trainer(cfg(*JOINT), scene)
    on.train(steps=6)
    assert on.visibility.steps == 4
    assert torch.equal(torch.get_rng_state(), after_off)


def test_joint_head_learns(scene):
    """After joint training the head is much closer to a march of the final density than it was at init,
    on held-out pairs near the surfaces the camera rays see (where it is trained, 75 % of its samples)."""
    from gridnerf.visibility import SEED_OFFSET, MarchGrid, seeded_head
    from gridnerf.cli.visibility import held_out_stats, surface_rays

    c = cfg("train.steps=60", *JOINT, "visibility.warmup_steps=20", "visibility.batch=1024",
            "visibility.refresh_every=4")
    tr = trainer(c, scene)
    init = seeded_head(c.visibility, tr.aabb, c.train.seed + SEED_OFFSET)  # the head's weights at init
    for k, v in init.state_dict().items():
        assert torch.equal(v, tr.visibility.head.state_dict()[k]), k
    tr.train(steps=60)
    assert tr.visibility.steps == 40
    grid = MarchGrid.from_field(tr.field)
    rays = surface_rays(tr, 2048)
    stats = lambda head: held_out_stats(head, grid, rays, 4000, 2 * grid.step, torch.Generator().manual_seed(3))
    before, after = stats(init), stats(tr.visibility.head)
    assert after["mean_abs_v"] < 0.7 * before["mean_abs_v"], (before, after)
    assert after["median_abs_d"] < 0.5 * before["median_abs_d"], (before, after)
    assert int(tr.visibility.distiller.non_finite) == 0


def test_resume_continues_the_head(tmp_path, scene):
    """Checkpoint at step 6, restore into a fresh Trainer, train on: the head, its optimiser and its
    density snapshot match an uninterrupted run."""
    c = cfg(*JOINT)
    straight = trainer(c, scene)
    straight.train(steps=12)
    first = trainer(c, scene)
    first.train(steps=6)
    save_checkpoint(first, tmp_path / "c.pt")
    state = load_checkpoint(tmp_path / "c.pt")
    assert state["visibility"]["distiller"]["steps"] == 4
    second = trainer(c, scene)
    restore_trainer(second, state, tmp_path / "c.pt")
    vis = second.visibility
    assert vis.steps == 4 and vis.distiller.field is second.field
    for k, v in first.visibility.head.state_dict().items():
        assert torch.equal(v, vis.head.state_dict()[k]), k
    assert torch.equal(first.visibility.generator.get_state(), vis.generator.get_state())
    assert torch.equal(first.visibility.distiller.grid.density, vis.distiller.grid.density)
    second.train(steps=12)
    assert vis.steps == straight.visibility.steps == 10
    for k, v in straight.visibility.head.state_dict().items():
        torch.testing.assert_close(vis.head.state_dict()[k], v, rtol=1e-4, atol=1e-5, msg=k)
    sa = straight.visibility.distiller.optimizer.state_dict()["state"]
    sb = vis.distiller.optimizer.state_dict()["state"]
    for i in sa:
        for k in sa[i]:
            torch.testing.assert_close(torch.as_tensor(sb[i][k]), torch.as_tensor(sa[i][k]), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(vis.distiller.grid.density, straight.visibility.distiller.grid.density,
                               rtol=1e-4, atol=1e-5)


def test_checkpoint_from_before_the_probe_resumes_without_one(tmp_path, scene):
    """A checkpoint whose head has no near-field probe (older runs: their config.toml has no
    probe_samples, so today's default 8 applies) restores its head as it was and trains on."""
    old = trainer(cfg(*JOINT, "visibility.probe_samples=0"), scene)
    old.train(steps=6)
    save_checkpoint(old, tmp_path / "c.pt")
    state = load_checkpoint(tmp_path / "c.pt")
    for k in [k for k in state["visibility"]["head"] if k.startswith("probe_")]:
        del state["visibility"]["head"][k]  # as written before the probe existed
    resumed = trainer(cfg(*JOINT), scene)
    assert resumed.visibility.cfg.probe_samples == 8
    restore_trainer(resumed, state, tmp_path / "c.pt")
    vis = resumed.visibility
    assert vis.cfg.probe_samples == 0 and vis.head.probe_samples == 0 and vis.distiller.head is vis.head
    for k, v in old.visibility.head.state_dict().items():
        if not k.startswith("probe_"):
            assert torch.equal(v, vis.head.state_dict()[k]), k
    resumed.train(steps=8)
    assert vis.steps == 6


def test_resume_refuses_a_checkpoint_without_the_head(tmp_path, scene):
    plain = trainer(cfg(), scene)
    plain.train(steps=3)
    save_checkpoint(plain, tmp_path / "c.pt")
    state = load_checkpoint(tmp_path / "c.pt")
    assert "visibility" not in state
    joint = trainer(cfg(*JOINT), scene)
    with pytest.raises(CheckpointError, match="visibility head"):
        restore_trainer(joint, state, tmp_path / "c.pt", rng=True)
    evaluation = trainer(cfg(*JOINT), scene)
    restore_trainer(evaluation, state, tmp_path / "c.pt", rng=False)  # eval/render need no head
    assert evaluation.global_step == 3 and evaluation.visibility.steps == 0


def test_non_finite_distillation_step_is_skipped_on_device():
    """A non-finite loss leaves the head and its Adam moments untouched and is counted on device; NaN
    camera-ray depths and opacities (a diverged render) are sampled around, not fed to multinomial."""
    from gridnerf.visibility import Distiller, MarchGrid, VisibilityHead

    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    grid = MarchGrid(torch.full((6, 6, 6), 2.0), torch.ones(3, 3, 3, dtype=torch.uint8), aabb, 0.1)
    torch.manual_seed(0)
    head = VisibilityHead(aabb, resolution=4, feat_dim=2, hidden=8)
    dist = Distiller(head, grid=grid, batch=64, refresh_every=0, generator=torch.Generator().manual_seed(0))
    o = torch.zeros(16, 3)
    d = torch.nn.functional.normalize(torch.randn(16, 3), dim=-1)
    nan = torch.full((16,), float("nan"))
    x, _ = dist.sample((o, d, nan, nan))
    assert torch.isfinite(x).all()
    assert torch.isfinite(dist.step((o, d, nan, nan)))
    assert int(dist.non_finite) == 0
    before = tensors(head)
    moments = {k: v.clone() for k, v in dist.optimizer.state[head.grid].items()}
    dist.weight = float("nan")  # stands in for any NaN in the loss or the gradients
    assert not torch.isfinite(dist.step())
    assert int(dist.non_finite) == 1
    for k, v in before.items():
        assert torch.equal(v, head.state_dict()[k]), k
    for k, v in moments.items():  # exp_avg, exp_avg_sq and the step count
        assert torch.equal(v, dist.optimizer.state[head.grid][k]), k
    dist.weight = 1.0
    dist.step()
    assert int(dist.non_finite) == 1 and not torch.equal(before["grid"], head.grid)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_distillation_step_does_not_sync_on_cuda():
    """torch's sync debug mode raises on any synchronising call (.item(), host<->device copies...)
    inside a joint distillation step (refresh steps aside)."""
    from types import SimpleNamespace

    from gridnerf.config import VisibilityConfig
    from gridnerf.field import VoxelField
    from gridnerf.visibility import JointDistillation

    dev = torch.device("cuda")
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3], device=dev)
    field = VoxelField(aabb, resolution=12, feat_dim=4, hidden=16, geo_feat_dim=3, sh_degree=1,
                       density_shift=1.0).to(dev)
    vc = VisibilityConfig(enabled=True, warmup_steps=0, batch=512, resolution=8, refresh_every=0)
    jd = JointDistillation(vc, field, aabb, seed=3)
    n = 256
    o = torch.zeros(n, 3, device=dev) + torch.tensor([0.0, 0.0, 3.0], device=dev)
    d = torch.nn.functional.normalize(torch.randn(n, 3, device=dev) * 0.1 + torch.tensor([0.0, 0.0, -1.0],
                                                                                         device=dev), dim=-1)
    out = SimpleNamespace(depth=torch.rand(n, device=dev) + 2.0, opacity=torch.rand(n, device=dev))
    tr = SimpleNamespace(global_step=0, field=field)
    jd.after_step(tr, o, d, out)  # builds the snapshot (syncs once) and loads the Warp modules
    torch.cuda.synchronize()
    with cuda_syncs_raise():
        for s in range(1, 4):
            tr.global_step = s
            jd.after_step(tr, o, d, out)
    torch.cuda.synchronize()
    assert jd.steps == 4 and torch.isfinite(jd.last_loss)
