"""The fused MLP (kernels/mlp.py, ops.fused_mlp) against its twin: values and gradients of x, weights and
biases in float64, float32 and float16 compute, batches that are no multiple of a tile, poisoned outputs;
and the field's decoder through it (field.fused_mlp)."""
import pytest
import torch

from gridnerf import ops
from gridnerf.twins.mlp import fused_mlp_torch

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ops.fused_mlp_prepare((torch.float64, torch.float32, torch.float16))  # one build of the kernels for all

# [in, hidden..., out]: the density net (dense and multires inputs), the colour net, and narrow odd widths
NETS = {"density16": [16, 64, 16], "density32": [32, 64, 16], "color": [31, 64, 64, 3], "odd2": [5, 24, 7],
        "odd3": [9, 40, 17, 2]}


def random_net(widths, dtype, device, gen):
    """nn.Linear's initialisation (uniform +-1/sqrt(in)), biases too."""
    weights, biases = [], []
    for i, o in zip(widths[:-1], widths[1:]):
        bound = i ** -0.5
        weights.append(((torch.rand(o, i, generator=gen, dtype=torch.float64) * 2 - 1) * bound).to(dtype).to(device))
        biases.append(((torch.rand(o, generator=gen, dtype=torch.float64) * 2 - 1) * bound).to(dtype).to(device))
    return weights, biases


def random_inputs(n, width, dtype, device, gen, scale=0.5):
    """Latent features and SH values: of order 0.1 .. 1, both signs."""
    return (torch.randn(n, width, generator=gen, dtype=torch.float64) * scale).to(dtype).to(device)


def run(fn, x, weights, biases, dy, **kw):
    """(y, gradients of x, weights and biases) of fn's y against dy."""
    leaves = [t.detach().clone().requires_grad_() for t in (x, *weights, *biases)]
    n = len(weights)
    y = fn(leaves[0], leaves[1:1 + n], leaves[1 + n:], **kw)
    grads = torch.autograd.grad(y, leaves, dy)
    return y.detach(), grads


def rel_err(a, b):
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30))


@pytest.mark.parametrize("net", sorted(NETS))
@pytest.mark.parametrize("n", [1, 45, 200])
def test_float64_matches_twin(device, net, n):
    """Values and every gradient to round-off: padded widths, a last partial tile and several blocks."""
    gen = torch.Generator().manual_seed(n * 31 + len(net))
    widths = NETS[net]
    weights, biases = random_net(widths, torch.float64, device, gen)
    x = random_inputs(n, widths[0], torch.float64, device, gen)
    dy = random_inputs(n, widths[-1], torch.float64, device, gen, scale=1.0)
    with ops.poisoned_outputs():
        y, grads = run(ops.fused_mlp, x, weights, biases, dy)
    y_ref, grads_ref = run(fused_mlp_torch, x, weights, biases, dy)
    assert y.dtype == torch.float64 and y.shape == (n, widths[-1])
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    for g, g_ref in zip(grads, grads_ref):
        assert g.shape == g_ref.shape and g.dtype == g_ref.dtype
        torch.testing.assert_close(g, g_ref, rtol=1e-11, atol=1e-11)
    assert float(y_ref.abs().max()) > 0.01 and all(float(g.abs().max()) > 0 for g in grads_ref)


@pytest.mark.parametrize("net", ["density32", "color"])
def test_float32_matches_float64_twin(device, net):
    gen = torch.Generator().manual_seed(7)
    widths = NETS[net]
    w64, b64 = random_net(widths, torch.float64, device, gen)
    x = random_inputs(300, widths[0], torch.float32, device, gen)
    dy = random_inputs(300, widths[-1], torch.float32, device, gen, scale=1.0)
    with ops.poisoned_outputs():
        y, grads = run(ops.fused_mlp, x, [w.float() for w in w64], [b.float() for b in b64], dy)
    y_ref, grads_ref = run(fused_mlp_torch, x.double(), w64, b64, dy.double())
    assert y.dtype == torch.float32 and grads[0].dtype == torch.float32
    assert rel_err(y, y_ref) < 1e-5
    for g, g_ref in zip(grads, grads_ref):
        assert rel_err(g, g_ref) < 1e-5


@pytest.mark.parametrize("net", ["density16", "color"])
@pytest.mark.parametrize("grad_scale", [1.0, 1e-7])
def test_float16_compute(device, net, grad_scale):
    """Half-precision weights and activations, float32 sums: the values are the twin's (which rounds at the
    same points) to float16's resolution; the gradients too, even of a loss so small (1e-7 a sample, as a
    mean over rays gives) that its half-precision gradients would flush to zero without the kernels' scaling."""
    gen = torch.Generator().manual_seed(int(grad_scale * 100) + len(net))
    widths = NETS[net]
    weights, biases = random_net(widths, torch.float32, device, gen)
    x = random_inputs(257, widths[0], torch.float32, device, gen)
    dy = random_inputs(257, widths[-1], torch.float32, device, gen, scale=grad_scale)
    with ops.poisoned_outputs():
        y, grads = run(ops.fused_mlp, x, weights, biases, dy, dtype=torch.float16)
    y_ref, grads_ref = run(fused_mlp_torch, x, weights, biases, dy, dtype=torch.float16)
    y_full, _ = run(fused_mlp_torch, x, weights, biases, dy)
    assert y.dtype == torch.float32 and all(g.dtype == torch.float32 for g in grads)
    assert rel_err(y, y_ref) < 2e-3
    assert rel_err(y, y_full) > 1e-5  # it did compute in half precision
    for g, g_ref in zip(grads, grads_ref):
        assert rel_err(g, g_ref) < 1e-2


def test_weight_gradients_without_input_gradient(device):
    """x without requires_grad: the kernel skips dx and still returns every parameter's gradient."""
    gen = torch.Generator().manual_seed(3)
    weights, biases = random_net(NETS["color"], torch.float64, device, gen)
    params = [t.requires_grad_() for t in (*weights, *biases)]
    x = random_inputs(70, 31, torch.float64, device, gen)
    with ops.poisoned_outputs():
        y = ops.fused_mlp(x, params[:3], params[3:])
        grads = torch.autograd.grad(y.square().sum(), params)
    ref = torch.autograd.grad(fused_mlp_torch(x, params[:3], params[3:]).square().sum(), params)
    for g, g_ref in zip(grads, ref):
        torch.testing.assert_close(g, g_ref, rtol=1e-11, atol=1e-11)


def test_empty_batch(device):
    gen = torch.Generator().manual_seed(4)
    weights, biases = random_net(NETS["odd2"], torch.float64, device, gen)
    x = torch.zeros(0, 5, dtype=torch.float64, device=device)
    y, grads = run(ops.fused_mlp, x, weights, biases, torch.zeros(0, 7, dtype=torch.float64, device=device))
    assert y.shape == (0, 7) and all(float(g.abs().max()) == 0 for g in grads[1:])


def test_bad_nets_are_refused():
    gen = torch.Generator().manual_seed(5)
    x = torch.zeros(4, 16)
    for widths in ([16, 65, 16], [33, 64, 16], [16, 64, 17], [16, 8], [16, 8, 8, 8, 8]):
        weights, biases = random_net(widths, torch.float32, "cpu", gen)
        assert not ops.fused_mlp_fits(widths)
        with pytest.raises(ValueError):
            ops.fused_mlp(torch.zeros(4, widths[0]), weights, biases)
    weights, biases = random_net([16, 64, 16], torch.float32, "cpu", gen)
    with pytest.raises(ValueError):
        ops.fused_mlp(torch.zeros(4, 15), weights, biases)  # x does not match the first layer
    with pytest.raises(TypeError):
        ops.fused_mlp(x, weights, biases, dtype=torch.bfloat16)
    with pytest.raises(TypeError):
        ops.fused_mlp(x.double(), [w.double() for w in weights], [b.double() for b in biases], dtype=torch.float16)


def configured_field(device, mode, encoding="dense", seed=0):
    from gridnerf.config import FieldConfig
    from gridnerf.field_multires import field_from_config

    torch.manual_seed(seed)
    fc = FieldConfig(resolution=12, encoding=encoding, levels=4, base_resolution=2, max_resolution=24,
                     log2_table_size=10, density_shift=0.0, fused_mlp=mode)
    field = field_from_config(fc, torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])).to(device)
    with torch.no_grad():  # trained-looking latents, not the near-zero start
        field.grid.uniform_(-1.0, 1.0)
    return field


@pytest.mark.parametrize("encoding", ["dense", "multires"])
@pytest.mark.parametrize("mode", ["float32", "float16"])
def test_field_decoder_through_fused_mlp(device, encoding, mode):
    """field.fused_mlp: the same parameters give the PyTorch decoder's sigma, rgb and gradients (on CUDA
    through the kernels, to their precision; on the CPU the PyTorch nets run, exactly)."""
    fused, plain = configured_field(device, mode, encoding), configured_field(device, "off", encoding)
    plain.load_state_dict(fused.state_dict())
    assert fused.fused_dtype == {"float32": torch.float32, "float16": torch.float16}[mode]
    gen = torch.Generator().manual_seed(9)
    x = (torch.rand(300, 3, generator=gen) * 1.8 - 0.9).to(device)
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=gen), dim=-1).to(device)
    w = torch.rand(300, 4, generator=gen).to(device)
    results = []
    for field in (fused, plain):
        sigma, rgb = field.query(x, d)
        loss = (torch.cat([sigma[:, None], rgb], -1) * w).sum()
        params = [field.grid, *field.density_net.parameters(), *field.color_net.parameters()]
        results.append((sigma.detach(), rgb.detach(), torch.autograd.grad(loss, params)))
    (s1, c1, g1), (s0, c0, g0) = results
    tol = 0 if device.type == "cpu" else {"float32": 1e-4, "float16": 2e-2}[mode]
    assert s1.dtype == s0.dtype == torch.float32 and float(s0.max()) > 0.1
    assert rel_err(s1, s0) <= tol and rel_err(c1, c0) <= tol
    for a, b in zip(g1, g0):
        assert rel_err(a, b) <= 5 * tol


def test_fused_mlp_config_is_checked():
    from gridnerf.config import FieldConfig
    from gridnerf.configfile import loads
    from gridnerf.errors import ConfigError
    from gridnerf.field_multires import field_from_config

    assert loads('[field]\nfused_mlp = "float16"\n').field.fused_mlp == "float16"
    with pytest.raises(ConfigError, match="field.fused_mlp"):
        loads('[field]\nfused_mlp = "half"\n')
    with pytest.raises(ConfigError, match="fused_mlp.*density.*widths"):
        field_from_config(FieldConfig(resolution=4, hidden=128, fused_mlp="float32"), torch.ones(2, 3))
    with pytest.raises(ConfigError, match="density.*widths \\[16, 64, 17\\]"):
        field_from_config(FieldConfig(resolution=4, geo_feat_dim=16, fused_mlp="float16"), torch.ones(2, 3))
    assert field_from_config(FieldConfig(resolution=4, hidden=128), torch.ones(2, 3)).fused_dtype is None
