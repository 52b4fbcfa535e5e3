"""The radiance field: a dense latent voxel grid (Warp trilinear lookups) decoded by a tiny MLP."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from . import ops
from .errors import ConfigError
from .ops import sh_dim, sh_encode
from .types import as_resolution


# exp's argument is clamped here (e^15 ~ 3.3e6: opaque within any step) so that neither a value nor a
# gradient overflows; the gradient stays exp's own below the clamp.
EXP_CLAMP = 15.0


class _TruncExp(torch.autograd.Function):
    """exp(min(x, EXP_CLAMP)) with the gradient exp(min(x, EXP_CLAMP)) everywhere: a raw density far above
    the clamp still gets a gradient back down (Instant-NGP's truncated exponential)."""

    @staticmethod
    def forward(ctx, x):
        y = torch.exp(torch.clamp(x, max=EXP_CLAMP))
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return grad * y


def density_activation(raw: torch.Tensor, kind: str) -> torch.Tensor:
    """Raw density [N] (density_shift added) -> sigma [N] >= 0: "softplus", or "exp" (truncated)."""
    if kind == "exp":
        return _TruncExp.apply(raw)
    return F.softplus(raw)


def decoder_nets(feat_dim: int, hidden: int, geo_feat_dim: int, sh_degree: int):
    """The decoder MLPs (built in this order): density_net features [N, feat_dim] -> [N, 1 + geo_feat_dim]
    (raw density, geometry features), color_net [geometry, SH(d)] -> raw rgb [N, 3]."""
    density_net = nn.Sequential(nn.Linear(feat_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1 + geo_feat_dim))
    color_net = nn.Sequential(nn.Linear(geo_feat_dim + sh_dim(sh_degree), hidden), nn.ReLU(inplace=True),
                              nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 3))
    return density_net, color_net


class VoxelField(nn.Module):
    """Latent grid [X, Y, Z, F] over `aabb`, decoded into density (softplus or truncated exp of the raw
    density plus a shift: density_act) and view-dependent colour (MLP on geometry features + spherical harmonics of d).

    query(x [N,3], d [N,3]) -> (sigma [N], rgb [N,3]); density(x) -> sigma [N]. query is decode then
    color: decode(x) -> (sigma [N], geometry features [N, geo_feat_dim]), color(geo, d) -> rgb [N, 3], so a
    renderer that already decoded a sample's density (early termination) pays only for its colour.
    """

    fused_dtype = None  # set_fused_mlp: the fused decoder's compute dtype (None: PyTorch's nets)

    def __init__(self, aabb: torch.Tensor, resolution=128, feat_dim: int = 16, hidden: int = 64,
                 geo_feat_dim: int = 15, sh_degree: int = 3, density_shift: float = -4.0,
                 init_scale: float = 0.1, density_act: str = "softplus"):
        super().__init__()
        self.register_buffer("aabb", aabb.detach().clone().float())
        # [1] bool: the grid was fitted to a box inside the scene's (fit_box), so density is 0 outside it
        self.register_buffer("_fitted", torch.zeros(1, dtype=torch.bool))
        self.fitted = False  # host copy of _fitted (read in every query; no device read)
        self._extent = None  # host box extents [3] of a fitted grid, for shape_for()
        self.sh_degree = sh_degree
        self.density_shift = density_shift
        self.density_act = density_act
        res = as_resolution(resolution)
        self.grid = nn.Parameter(torch.empty(*res, feat_dim).uniform_(-init_scale, init_scale))
        self._set_voxel_scale()
        self.density_net, self.color_net = decoder_nets(feat_dim, hidden, geo_feat_dim, sh_degree)

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(self.grid.shape[:3])

    def _set_voxel_scale(self):
        # (res - 1) / box size [3] as a device buffer: building it per query from Python numbers would be a
        # host-to-device copy, which waits for the GPU stream inside every training step.
        res = torch.tensor(self.resolution, dtype=torch.float64, device=self.aabb.device)
        self.register_buffer("_voxel_scale", (res - 1) / (self.aabb[1] - self.aabb[0]).double(), persistent=False)
        self._scale_key = (self.resolution, self.grid.device)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        if prefix + "_fitted" not in state_dict:  # a checkpoint from before fit_box: an unfitted grid
            state_dict[prefix + "_fitted"] = torch.zeros(1, dtype=torch.bool)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.sync_host_state()

    def sync_host_state(self) -> None:
        """Re-derive the host mirrors (fitted, box extents, voxel scale) from the buffers, after they were
        loaded or written in place (a state dict, a broadcast). Reads the device."""
        self.fitted = bool(self._fitted)
        self._extent = (self.aabb[1] - self.aabb[0]).tolist() if self.fitted else None
        self._set_voxel_scale()  # the box or the grid may have changed

    @property
    def voxel_scale(self) -> torch.Tensor:
        """The voxel scale buffer [3] (float64, (res - 1) / box size) as last derived: a graph reads it by address."""
        return self._voxel_scale

    def _scale(self) -> torch.Tensor:
        """The voxel scale [3] (float64), re-derived when the grid was replaced (upsampled, moved)."""
        if self._scale_key != (self.resolution, self.grid.device):
            self._set_voxel_scale()
        return self._voxel_scale

    def to_voxel(self, x: torch.Tensor) -> torch.Tensor:
        """World points [N, 3] -> voxel coordinates [N, 3] (0 .. res-1 across the box)."""
        return (x - self.aabb[0].to(x)) * self._scale().to(x)

    def set_fused_mlp(self, mode: str) -> None:
        """field.fused_mlp: "off" (PyTorch), or "float32" / "float16", the compute precision of the decoder
        nets as fused Warp kernels on CUDA (the nn.Linear parameters stay the parameters)."""
        if mode != "off":
            for name, net in (("density", self.density_net), ("colour", self.color_net)):
                widths = [m.in_features for m in net if isinstance(m, nn.Linear)] + [net[-1].out_features]
                if not ops.fused_mlp_fits(widths):
                    raise ConfigError(f"'field.fused_mlp' = {mode!r}: the {name} MLP's widths {widths} do not fit "
                                      "the fused kernels (2 or 3 layers, in <= 32, hidden <= 64, out <= 16)")
        self.fused_dtype = {"off": None, "float32": torch.float32, "float16": torch.float16}[mode]

    def run_mlp(self, net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        """net(x) [N, out]; through ops.fused_mlp (float32 out) when set_fused_mlp chose it, x is on CUDA
        and the net is float32."""
        if self.fused_dtype is None or not x.is_cuda or net[0].weight.dtype != torch.float32:
            return net(x)
        layers = [m for m in net if isinstance(m, nn.Linear)]
        return ops.fused_mlp(x, [m.weight for m in layers], [m.bias for m in layers], self.fused_dtype)

    def decode_density(self, feats: torch.Tensor, x: torch.Tensor):
        h = self.run_mlp(self.density_net, feats)
        # density in float32 (float64 kept) when the MLP ran at lower precision under autocast
        h0 = h[:, 0] if h.dtype == torch.float64 else h[:, 0].float()
        sigma = density_activation(h0 + self.density_shift, self.density_act)
        if self.fitted:  # the grid covers only the occupied box (fit_box): nothing lies outside it
            inside = ((x >= self.aabb[0].to(x)) & (x <= self.aabb[1].to(x))).all(-1)
            sigma = torch.where(inside, sigma, torch.zeros_like(sigma))
        return sigma, h[:, 1:]

    def features(self, x: torch.Tensor) -> torch.Tensor:
        grid = self.grid if self.grid.dtype == x.dtype else self.grid.to(x.dtype)
        return ops.trilinear(grid, self.to_voxel(x).contiguous())

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode_density(self.features(x).to(self.grid.dtype), x)[0]

    def decode(self, x: torch.Tensor):
        """x [N, 3] -> (sigma [N], geometry features [N, geo_feat_dim]) in the grid's dtype."""
        x = x.to(self.grid.dtype)
        return self.decode_density(self.features(x), x)

    def color(self, geo: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """Geometry features [N, G] from decode() and unit view directions [N, 3] -> rgb [N, 3]."""
        inputs = torch.cat([geo, sh_encode(d.to(geo.dtype), self.sh_degree)], -1)
        return torch.sigmoid(self.run_mlp(self.color_net, inputs))

    def query(self, x: torch.Tensor, d: torch.Tensor):
        sigma, geo = self.decode(x)
        return sigma.to(x.dtype), self.color(geo, d).to(x.dtype)

    @torch.no_grad()
    def upsample(self, resolution) -> None:
        """Coarse-to-fine: resample the grid (vertex aligned, trilinear) to a new resolution.
        The grid becomes a new Parameter, so optimisers holding the old one must be rebuilt."""
        res = as_resolution(resolution)
        vol = self.grid.permute(3, 0, 1, 2)[None]
        new = F.interpolate(vol, size=res, mode="trilinear", align_corners=True)[0].permute(1, 2, 3, 0)
        self.grid = nn.Parameter(new.contiguous())  # to_voxel re-derives its scale for the new size

    @torch.no_grad()
    def fit_box(self, aabb: torch.Tensor, resolution: int) -> None:
        """Move the grid onto a smaller box inside the current one (the occupancy grid's tightened box):
        resample the field's features at the new vertices (its own trilinear lookup, so an affine field is
        kept exactly), shape_for(resolution) of the new box; density is then 0 outside the box. The grid
        becomes a new Parameter, as in upsample(). Rare (once a run): reads the box on the host."""
        box = aabb.detach().to(self.aabb)
        self._extent = (box[1] - box[0]).tolist()
        res = self.shape_for(resolution)
        axes = [torch.linspace(float(box[0, a]), float(box[1, a]), res[a], device=self.grid.device,
                               dtype=torch.float64) for a in range(3)]
        verts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).to(self.grid.dtype)
        feats = torch.cat([self.features(verts[s:s + (1 << 20)]) for s in range(0, verts.shape[0], 1 << 20)])
        self.grid = nn.Parameter(feats.reshape(*res, -1).contiguous())
        self.aabb.copy_(box)
        self._fitted.fill_(True)
        self.fitted = True
        self._set_voxel_scale()

    def shape_for(self, resolution: int) -> tuple[int, int, int]:
        """Grid shape of a schedule resolution: (r, r, r), or for a fitted box near-cubic voxels with r
        vertices along its longest side (at least 2 along any)."""
        if self._extent is None:
            return (resolution,) * 3
        return tuple(max(2, round(resolution * e / max(self._extent))) for e in self._extent)

    def voxel_size(self) -> torch.Tensor:
        """[3] voxel side lengths, the inverse of the voxel scale (no host-to-device copy)."""
        return (1.0 / self._scale()).to(self.aabb.dtype)


def grid_tv(grid: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Total-variation penalty of a grid [X, Y, Z, F], sampled: the mean squared difference between n
    random vertices and their +x, +y, +z neighbours, summed over the three axes (no host sync)."""
    dev = grid.device
    ijk = [torch.randint(0, max(1, r - 1), (n,), device=dev, generator=generator) for r in grid.shape[:3]]
    c = grid[ijk[0], ijk[1], ijk[2]]
    total = grid.new_zeros(())
    for axis in range(3):
        if grid.shape[axis] > 1:
            nb = list(ijk)
            nb[axis] = nb[axis] + 1
            total = total + ((grid[nb[0], nb[1], nb[2]] - c) ** 2).mean()
    return total


def default_step(aabb: torch.Tensor, divisions: int = 1024) -> float:
    """instant-ngp's marching step: sqrt(3) * box size / divisions (largest box side)."""
    return math.sqrt(3.0) * float((aabb[1] - aabb[0]).max()) / divisions
