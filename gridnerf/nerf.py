"""method.name = "nerf": the method of the NeRF paper (Mildenhall et al. 2020) in plain PyTorch, the baseline
that the grid accelerates. Positional encoding (L = 10 position, 4 direction), an 8x256 ReLU MLP whose input
rejoins after layer 5, density from position only, colour from a 128-wide branch fed the direction; a coarse
network on 64 stratified samples a ray and a fine one on those plus 128 importance samples drawn from the
coarse weights, both fitted with the photometric loss. Speed comes from batch size and autocast, not kernels.

The Trainer's seam (gridnerf.train): `NerfMethod.param_groups(train_cfg)` for the optimiser and
`NerfMethod.render(rays_o, rays_d, background, train)` -> RenderOutput; `NerfField` (both networks) is the
Trainer's `field`, so checkpoints, eval and render treat it as any field.

Samples are intervals inside the scene box (rays.ray_aabb_intersect; a ray that misses gets empty intervals
and shows the background), composited by ops.composite with the grid's optical-depth rule.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .config import MethodConfig
from .ops import composite
from .rays import ray_aabb_intersect, unit_directions
from .render import MLP_DTYPES
from .sampling import sanitize_optical_depth
from .types import RenderOutput, as_resolution


def positional_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """x [N, C] -> [N, C (1 + 2 L)]: x, sin(2^k pi x), cos(2^k pi x) for k < L (float32 whatever autocast)."""
    x = x.float()
    if n_freqs == 0:
        return x
    freqs = math.pi * 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)
    xb = (x[:, None, :] * freqs[None, :, None]).flatten(1)  # [N, L C]
    return torch.cat([x, torch.sin(xb), torch.cos(xb)], -1)


def linear_relu(layer: nn.Linear, h: torch.Tensor) -> torch.Tensor:
    """relu(layer(h)) [N, out]. Without autograd one fused GEMM whose epilogue adds the bias and clamps
    (cuBLASLt on CUDA): a separate ReLU reads and writes every activation again, and at NeRF's 256 widths
    that traffic, not the GEMM, bounds evaluation. Under autocast it runs at autocast's dtype."""
    if torch.is_grad_enabled():
        return torch.relu(layer(h))
    kind = h.device.type
    dt = torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else h.dtype
    return torch._addmm_activation(layer.bias.to(dt), h.to(dt), layer.weight.to(dt).t())


class NerfMLP(nn.Module):
    """One NeRF network: encoded position [N, P] -> `depth` ReLU layers of `width` (the input concatenated to
    layer `skip`'s activation) -> sigma [N] (ReLU) and a feature that, with the encoded direction [N, D],
    goes through `color_width` to rgb [N, 3] (sigmoid). Outputs are float32."""

    def __init__(self, pos_dim: int, dir_dim: int, depth: int = 8, width: int = 256, skip: int = 5,
                 color_width: int = 128):
        super().__init__()
        self.skip = skip
        self.layers = nn.ModuleList(
            nn.Linear(pos_dim if i == 0 else width + (pos_dim if skip and i == skip else 0), width)
            for i in range(depth))
        self.sigma_out = nn.Linear(width, 1)
        # ReLU density: a network whose every sample starts at sigma = 0 gets no gradient at all (a dead start,
        # seen with small widths); a slightly positive bias starts every network with some density
        nn.init.constant_(self.sigma_out.bias, 0.1)
        self.feature = nn.Linear(width, width)
        self.color = nn.Sequential(nn.Linear(width + dir_dim, color_width), nn.ReLU(), nn.Linear(color_width, 3))

    def trunk(self, pos: torch.Tensor) -> torch.Tensor:
        h = pos
        for i, layer in enumerate(self.layers):
            if self.skip and i == self.skip:
                h = torch.cat([pos.to(h.dtype), h], -1)
            h = linear_relu(layer, h)
        return h

    def sigma(self, h: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.sigma_out(h).float()[:, 0])

    def forward(self, pos: torch.Tensor, dirs: torch.Tensor):
        h = self.trunk(pos)
        c = linear_relu(self.color[0], torch.cat([self.feature(h), dirs.to(h.dtype)], -1))
        rgb = self.color[2](c)
        return self.sigma(h), torch.sigmoid(rgb.float())


class NerfField(nn.Module):
    """The coarse and the fine network over the box `aabb` [2, 3] (positions enter encoded in [-1, 1]^3).
    `resolution` is no storage: the vertex lattice [3] that exports and run metrics read."""

    def __init__(self, aabb: torch.Tensor, mc: MethodConfig, lattice=64):
        super().__init__()
        self.register_buffer("aabb", aabb.detach().clone().float())
        self.pos_freqs, self.dir_freqs = mc.pos_freqs, mc.dir_freqs
        pos_dim, dir_dim = 3 * (1 + 2 * mc.pos_freqs), 3 * (1 + 2 * mc.dir_freqs)
        self.coarse, self.fine = (NerfMLP(pos_dim, dir_dim, mc.depth, mc.width, mc.skip, mc.color_width)
                                  for _ in range(2))
        self._lattice = as_resolution(lattice)

    @property
    def resolution(self) -> tuple[int, int, int]:
        return self._lattice

    def encode_position(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.aabb[0], self.aabb[1]
        return positional_encoding(2.0 * (x.float() - lo) / (hi - lo) - 1.0, self.pos_freqs)

    def query(self, x: torch.Tensor, d: torch.Tensor, fine: bool = True):
        """Points x [N, 3], unit directions d [N, 3] -> sigma [N], rgb [N, 3] (float32) of one network."""
        net = self.fine if fine else self.coarse
        return net(self.encode_position(x), positional_encoding(d, self.dir_freqs))

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """sigma [N] of the fine network at points [N, 3] (density does not depend on the direction)."""
        return self.fine.sigma(self.fine.trunk(self.encode_position(x)))


def sample_pdf(edges: torch.Tensor, weights: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Inverse-transform samples of the piecewise-constant pdf of `weights` [R, N] over the bins between
    `edges` [R, N + 1]: u [R, M] in [0, 1) -> t [R, M] (unsorted; no host sync)."""
    w = weights + 1e-5  # every bin keeps some chance (a ray of zero weight samples uniformly)
    cdf = torch.cumsum(w / w.sum(-1, keepdim=True), -1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], -1)  # [R, N + 1]
    n = weights.shape[1]
    hi = torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True).clamp(1, n)
    lo = hi - 1
    c0, c1 = cdf.gather(1, lo), cdf.gather(1, hi)
    e0, e1 = edges.gather(1, lo), edges.gather(1, hi)
    frac = ((u - c0) / torch.where(c1 - c0 > 1e-8, c1 - c0, torch.ones_like(c0))).clamp(0, 1)
    return e0 + frac * (e1 - e0)


def interval_weights(sigma: torch.Tensor, t_start: torch.Tensor, t_end: torch.Tensor) -> torch.Tensor:
    """Compositing weights [R, N] of dense per-ray samples [R, N] by the composite's optical-depth rule."""
    tau = sanitize_optical_depth(sigma, t_end - t_start)
    before = torch.cumsum(tau, -1) - tau
    return torch.exp(-before) * -torch.expm1(-tau)


class NerfMethod:
    """NeRF as a Trainer method: the optimiser groups of both networks and the coarse-to-fine render.
    generator: the Trainer's (stratified jitter and importance samples; checkpoints keep its state)."""

    def __init__(self, field: NerfField, mc: MethodConfig, generator: torch.Generator, chunk: int,
                 eval_dtype: str = "float32"):
        self.field, self.mc, self.generator, self.chunk = field, mc, generator, chunk
        self.eval_dtype = MLP_DTYPES[eval_dtype]
        self.train_dtype = None if mc.train_dtype == "float32" else torch.bfloat16

    def param_groups(self, tc) -> list[dict]:
        """One group "mlp" at train.lr_mlp with the paper's Adam (beta2 0.999, eps 1e-7)."""
        return [{"params": list(self.field.parameters()), "lr": tc.lr_mlp, "name": "mlp",
                 "betas": (0.9, 0.999), "eps": 1e-7}]

    def samples_per_ray(self) -> int:
        """Network evaluations a ray: the coarse samples twice (coarse and fine network) and the fine ones."""
        return 2 * self.mc.coarse_samples + self.mc.fine_samples

    def render(self, rays_o: torch.Tensor, rays_d: torch.Tensor, background, train: bool) -> RenderOutput:
        """Rays [R, 3] (any direction length) -> RenderOutput of the fine network; train: one batch with
        stratified samples and random importance samples, autocast at method.train_dtype on CUDA, aux_rgb the
        coarse network's; else evaluation: chunks of `chunk` rays, deterministic samples, render.mlp_dtype."""
        rays_d = unit_directions(rays_d)
        cuda = rays_o.device.type == "cuda"
        if train:
            with torch.autocast(rays_o.device.type, dtype=self.train_dtype or torch.bfloat16,
                                enabled=cuda and self.train_dtype is not None):
                return self._render(rays_o, rays_d, background, True)
        parts = []
        for s in range(0, rays_o.shape[0], self.chunk):
            bg = background if background is None or background.dim() == 1 else background[s:s + self.chunk]
            with torch.autocast(rays_o.device.type, dtype=self.eval_dtype or torch.bfloat16,
                                enabled=cuda and self.eval_dtype is not None):
                out = self._render(rays_o[s:s + self.chunk], rays_d[s:s + self.chunk], bg, False)
            parts.append(out)
        return RenderOutput.cat(parts) if len(parts) != 1 else parts[0]

    def _uniform(self, n_rays: int, n: int, like: torch.Tensor, random: bool) -> torch.Tensor:
        """[R, n] in [0, 1): random (training) or each cell's centre (evaluation)."""
        if random:
            return torch.rand(n_rays, n, device=like.device, generator=self.generator, dtype=torch.float32)
        return ((torch.arange(n, device=like.device, dtype=torch.float32) + 0.5) / n).expand(n_rays, n)

    def _along(self, rays_o, rays_d, t: torch.Tensor, fine: bool):
        """Query one network at points t [R, N] along each ray -> sigma [R, N], rgb [R, N, 3]."""
        r, n = t.shape
        x = (rays_o.float()[:, None, :] + t[..., None] * rays_d.float()[:, None, :]).reshape(-1, 3)
        d = rays_d.float()[:, None, :].expand(r, n, 3).reshape(-1, 3)
        sigma, rgb = self.field.query(x, d, fine=fine)  # the instance's query: progress.SampleCounter counts it
        return sigma.reshape(r, n), rgb.reshape(r, n, 3)

    def _composite(self, sigma, rgb, t_start, t_end, background):
        r, n = sigma.shape
        idx = torch.arange(r, device=sigma.device).repeat_interleave(n)
        return composite(sigma.reshape(-1), rgb.reshape(-1, 3), t_start.reshape(-1), t_end.reshape(-1), idx, r,
                         background)

    def _render(self, rays_o, rays_d, background, train: bool) -> RenderOutput:
        mc, r = self.mc, rays_o.shape[0]
        near, far = ray_aabb_intersect(rays_o.float(), rays_d.float(), self.field.aabb)
        near, far = near[:, None], far[:, None]
        cells = torch.linspace(0.0, 1.0, mc.coarse_samples + 1, device=rays_o.device)
        edges = near + (far - near) * cells  # [R, Nc + 1]: the coarse bins, one sample in each
        t_coarse = edges[:, :-1] + self._uniform(r, mc.coarse_samples, rays_o, train) * (edges[:, 1:] - edges[:, :-1])
        sigma_c, rgb_c = self._along(rays_o, rays_d, t_coarse, fine=False)
        rgb_coarse = self._composite(sigma_c, rgb_c, edges[:, :-1], edges[:, 1:], background)[0] if train else None
        weights = interval_weights(sigma_c.detach(), edges[:, :-1], edges[:, 1:])
        t_imp = sample_pdf(edges, weights, self._uniform(r, mc.fine_samples, rays_o, train))
        t_fine = torch.sort(torch.cat([t_coarse, t_imp], -1), -1).values  # [R, Nc + Nf]
        mids = 0.5 * (t_fine[:, 1:] + t_fine[:, :-1])
        fine_edges = torch.cat([near, mids, far], -1)  # each fine sample owns the interval around it
        sigma_f, rgb_f = self._along(rays_o, rays_d, t_fine, fine=True)
        rgb, opacity, depth = self._composite(sigma_f, rgb_f, fine_edges[:, :-1], fine_edges[:, 1:], background)
        spr = torch.full((r,), float(self.samples_per_ray()), device=rays_o.device)
        return RenderOutput(rgb, opacity, depth, spr, aux_rgb=rgb_coarse)
