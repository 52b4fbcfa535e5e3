"""method.name = "nerf" (gridnerf/nerf.py): the paper's architecture, its sampling, its compositing against
ops.composite, config checks, exact checkpoint resume, the CLI, and that it learns a procedural scene."""
import math

import pytest
import torch
from helpers import assert_error, gridnerf

from gridnerf import ops
from gridnerf.config import MethodConfig
from gridnerf.configfile import resolve_config
from gridnerf.errors import ConfigError
from gridnerf.nerf import NerfField, NerfMethod, interval_weights, positional_encoding, sample_pdf

pytestmark = pytest.mark.usefixtures("one_cli_thread")

# a NeRF small enough for a CPU test (the architecture and sampling are the paper's, the sizes are not)
TINY = ["scene.source=sphere", "scene.resolution=24", "scene.n_train=12", "scene.n_test=2", "method.width=64",
        "method.depth=4", "method.skip=2", "method.color_width=32", "method.pos_freqs=6",
        "method.coarse_samples=32", "method.fine_samples=32", "train.batch_rays=256", "train.lr_mlp=5e-3",
        "train.device=cpu"]
MINI = TINY[:2] + ["scene.n_train=4", "scene.n_test=1", "method.width=16", "method.depth=3", "method.skip=2", "method.color_width=8",
                   "method.pos_freqs=3", "method.dir_freqs=2", "method.coarse_samples=8", "method.fine_samples=8",
                   "train.batch_rays=64", "train.device=cpu"]


def test_positional_encoding_is_x_then_sines_then_cosines():
    x = torch.rand(5, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    enc = positional_encoding(x, 10)
    assert enc.shape == (5, 63) and positional_encoding(x, 4).shape == (5, 27)
    assert torch.equal(enc[:, :3], x)
    for k in (0, 3, 9):
        for c in range(3):
            arg = 2.0 ** k * math.pi * x[:, c]
            assert torch.allclose(enc[:, 3 + 3 * k + c], torch.sin(arg), atol=1e-5)
            assert torch.allclose(enc[:, 33 + 3 * k + c], torch.cos(arg), atol=1e-5)


def test_the_network_is_the_papers():
    field = NerfField(torch.tensor([[-1.5] * 3, [1.5] * 3]), MethodConfig())
    for net in (field.coarse, field.fine):
        ins = [layer.in_features for layer in net.layers]
        assert ins == [63, 256, 256, 256, 256, 256 + 63, 256, 256]  # input rejoins after layer 5
        assert all(layer.out_features == 256 for layer in net.layers)
        assert (net.sigma_out.in_features, net.sigma_out.out_features) == (256, 1)
        assert [m.in_features for m in net.color if hasattr(m, "in_features")] == [256 + 27, 128]
        assert net.color[-1].out_features == 3
    x = torch.rand(64, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    d1 = torch.nn.functional.normalize(torch.randn(64, 3, generator=torch.Generator().manual_seed(2)), dim=-1)
    sigma1, rgb1 = field.query(x, d1)
    sigma2, rgb2 = field.query(x, -d1)
    assert torch.equal(sigma1, sigma2) and not torch.allclose(rgb1, rgb2)  # density from position only
    assert torch.equal(field.density(x), sigma1)
    assert ((rgb1 > 0) & (rgb1 < 1)).all() and (sigma1 >= 0).all()


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_evaluation_s_fused_linear_relu_equals_the_training_path(device):
    """Without autograd each Linear + ReLU is one GEMM with a ReLU epilogue (nerf.linear_relu); it must give
    what the autograd path gives: to float32 rounding, and under CUDA's bfloat16 autocast to its rounding."""
    gen = torch.Generator().manual_seed(3)
    field = NerfField(torch.tensor([[-1.5] * 3, [1.5] * 3]), MethodConfig()).to(device)
    for p in field.parameters():  # trained-looking weights, not the init: some units dead, some large
        p.data.add_(0.05 * torch.randn(p.shape, generator=gen).to(device))
    x = (torch.rand(4096, 3, generator=gen) * 3 - 1.5).to(device)
    d = torch.nn.functional.normalize(torch.randn(4096, 3, generator=gen), dim=-1).to(device)
    sigma_ref, rgb_ref = field.query(x, d)  # grad enabled: torch.relu(layer(h))
    with torch.no_grad():
        sigma, rgb = field.query(x, d)
    assert sigma.dtype == torch.float32 and (sigma_ref > 0).float().mean() > 0.2
    assert torch.allclose(sigma, sigma_ref, rtol=1e-4, atol=1e-4) and torch.allclose(rgb, rgb_ref, atol=1e-5)
    if device == "cuda":
        with torch.autocast("cuda", dtype=torch.bfloat16):
            sigma_ref, rgb_ref = field.query(x, d)
            with torch.no_grad():
                sigma, rgb = field.query(x, d)
        assert torch.allclose(sigma, sigma_ref, rtol=0.05, atol=0.05) and (rgb - rgb_ref).abs().mean() < 5e-3


def test_sample_pdf_puts_samples_where_the_weight_is():
    edges = torch.linspace(2.0, 6.0, 9).expand(3, 9).contiguous()  # 8 bins of 0.5
    weights = torch.zeros(3, 8)
    weights[0, 5] = 1.0             # all in bin 5 = [4.5, 5.0)
    weights[1] = 1.0                # uniform
    weights[2, 1] = weights[2, 6] = 1.0  # two bins, equal
    u = ((torch.arange(16) + 0.5) / 16).expand(3, 16).contiguous()
    t = sample_pdf(edges, weights, u)
    assert ((t[0] >= 4.5) & (t[0] <= 5.0)).all()
    assert torch.allclose(t[1], 2.0 + 4.0 * u[1], atol=1e-3)  # the inverse of a uniform cdf
    in1, in6 = ((t[2] >= 2.5) & (t[2] <= 3.0)).sum(), ((t[2] >= 5.0) & (t[2] <= 5.5)).sum()
    assert in1 == in6 == 8


def test_interval_weights_composite_like_ops_composite(device):
    g = torch.Generator().manual_seed(3)
    r, n = 6, 11
    sigma = (torch.rand(r, n, generator=g) * 8).to(device)
    rgb = torch.rand(r, n, 3, generator=g).to(device)
    t = torch.sort(torch.rand(r, n + 1, generator=g) * 4, -1).values.to(device)
    w = interval_weights(sigma, t[:, :-1], t[:, 1:])
    idx = torch.arange(r, device=device).repeat_interleave(n)
    with ops.poisoned_outputs():
        out_rgb, opacity, _ = ops.composite(sigma.reshape(-1), rgb.reshape(-1, 3), t[:, :-1].reshape(-1),
                                            t[:, 1:].reshape(-1), idx, r)
    assert torch.allclose((w[..., None] * rgb).sum(1), out_rgb, atol=1e-5)
    assert torch.allclose(w.sum(1), opacity, atol=1e-5)
    assert opacity.min() > 0.05  # a real render, not an empty one


def test_render_trains_both_networks_and_evaluates_in_chunks():
    cfg = resolve_config("nerf", MINI)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    torch.manual_seed(0)
    field = NerfField(aabb, cfg.method)
    g = torch.Generator().manual_seed(4)
    o = torch.tensor([[0.0, -3.0, 0.2]]).repeat(10, 1) + 0.1 * torch.randn(10, 3, generator=g)
    d = torch.tensor([[0.0, 1.0, 0.0]]) + 0.2 * torch.randn(10, 3, generator=g)
    d[-1] = torch.tensor([0.0, -1.0, 0.0])  # leaves the box behind it: the background
    bg = torch.tensor([1.0, 1.0, 1.0])
    out = NerfMethod(field, cfg.method, g, chunk=1024).render(o, d, bg, train=True)
    assert out.aux_rgb is not None and out.aux_rgb.requires_grad and out.rgb.requires_grad
    (out.rgb.sum() + out.aux_rgb.sum()).backward()
    assert field.coarse.layers[0].weight.grad.abs().sum() > 0 and field.fine.layers[0].weight.grad.abs().sum() > 0
    assert torch.allclose(out.rgb[-1].detach(), bg) and out.opacity[-1] == 0
    with torch.no_grad():
        whole = NerfMethod(field, cfg.method, g, chunk=1024).render(o, d, bg, train=False)
        parts = NerfMethod(field, cfg.method, g, chunk=3).render(o, d, bg, train=False)
    assert whole.aux_rgb is None and torch.allclose(whole.rgb, parts.rgb, atol=1e-6)
    assert torch.equal(whole.samples_per_ray, torch.full((10,), 8.0 + 8 + 8))


def test_config_checks_the_method():
    cfg = resolve_config("nerf")
    assert cfg.method.name == "nerf" and (cfg.method.coarse_samples, cfg.method.fine_samples) == (64, 128)
    assert resolve_config("default").method.name == "grid"
    for sets, needle in [(["occupancy.enabled=true"], "occupancy.enabled"), (["method.skip=8"], "method.skip"),
                         (["method.name=mlp"], "method.name"), (["method.train_dtype=float16"], "train_dtype"),
                         (["train.tv_weight=0.1"], "train.tv_weight")]:
        with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
            resolve_config("nerf", sets)


def test_checkpoint_resume_continues_exactly(tmp_path):
    from gridnerf.checkpoint import load_checkpoint, restore_trainer, save_checkpoint
    from gridnerf.train import Trainer

    cfg = resolve_config("nerf", MINI + ["train.steps=6"])
    straight = Trainer(cfg)
    straight.train(steps=6)
    first = Trainer(cfg, scene=straight.scene)
    first.train(steps=3)
    save_checkpoint(first, tmp_path / "c.pt")
    again = Trainer(cfg, scene=straight.scene)
    restore_trainer(again, load_checkpoint(tmp_path / "c.pt"), tmp_path / "c.pt", rng=True)
    assert again.global_step == 3
    again.train(steps=6)
    for (name, a), b in zip(straight.field.state_dict().items(), again.field.state_dict().values()):
        assert torch.equal(a, b), name
    assert not torch.equal(straight.field.state_dict()["fine.layers.0.weight"],
                           Trainer(cfg, scene=straight.scene).field.state_dict()["fine.layers.0.weight"])


@pytest.mark.slow
def test_cli_trains_resumes_evaluates_and_renders_nerf(tmp_path):
    run = tmp_path / "run"
    sets = [a for s in MINI for a in ("--set", s)]
    rc, out, err = gridnerf("train", "--config", "nerf", *sets, "--steps", "8", "--stop-at", "4", "--no-progress",
                            "--out", run)
    assert rc == 0, err
    rc, out, err = gridnerf("train", "--out", run, "--resume", "--no-progress")
    assert rc == 0, err
    assert "step 8/8" in out
    rc, out, err = gridnerf("eval", run)
    assert rc == 0 and "mean PSNR" in out, err
    rc, out, err = gridnerf("render", run, "--max-views", "1")
    assert rc == 0, err
    import imageio.v3 as iio

    img = iio.imread(run / "renders" / "test_000.png")
    assert img.shape == (24, 24, 3) and img.std() > 1
    assert_error(gridnerf("train", "--config", "nerf", "--set", "occupancy.enabled=true", "--out", tmp_path / "b"),
                 "occupancy.enabled")


@pytest.mark.slow
def test_nerf_learns_a_procedural_scene():
    from gridnerf.train import Trainer

    torch.manual_seed(0)
    trainer = Trainer(resolve_config("nerf", TINY + ["train.steps=80"]))
    before = trainer.evaluate("test", with_ssim=False).psnr
    trainer.train(steps=80)
    after = trainer.evaluate("test").psnr
    assert after > 20.0 and after > before + 6.0, (before, after)
