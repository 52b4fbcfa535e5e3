"""The relightable models (density + albedo + a per-light radiance branch): DensityRelightField (a
VoxelField, the baseline) and SdfRelightField (signed distance on a vertex grid), and render_batch,
the training render of both composites (albedo under the shaded loss, radiance under the NeRF one)."""
from __future__ import annotations

import torch
from torch import nn

from .. import ops
from ..density_grid import vertex_points
from ..field import VoxelField, grid_tv
from ..ops import composite
from ..rays import unit_directions
from ..render import packed_samples
from ..types import as_resolution


class DensityRelightField(nn.Module):
    """A VoxelField with sh_degree 0 (density + albedo) and an auxiliary radiance branch: one
    view-independent colour per training light, decoded from the same geometry features.

    The radiance branch is plain NeRF supervision (TensoIR's joint radiance field). Measured on the
    tabletop scene this geometry renders well (radiance PSNR > 30 dB) but stays a low-density fog whose
    gradient at the expected termination point is no surface normal (median error > 60 degrees): kept
    as the baseline model (`geometry = "density"`).
    query(x, d) -> (sigma [N], albedo [N, 3]); query_all(x) -> sigma, albedo, radiance [N, L, 3].
    """

    def __init__(self, aabb: torch.Tensor, n_lights: int, resolution=64, feat_dim: int = 16, hidden: int = 64,
                 geo_feat_dim: int = 15, density_shift: float = -4.0):
        super().__init__()
        self.field = VoxelField(aabb, resolution, feat_dim, hidden, geo_feat_dim, sh_degree=0,
                                density_shift=density_shift)
        self.n_lights = n_lights
        self.radiance_net = nn.Sequential(nn.Linear(geo_feat_dim, hidden), nn.ReLU(inplace=True),
                                          nn.Linear(hidden, 3 * n_lights))

    @property
    def aabb(self) -> torch.Tensor:
        return self.field.aabb

    @property
    def resolution(self):
        return self.field.resolution

    def voxel_size(self) -> torch.Tensor:
        return self.field.voxel_size()

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self.field.density(x)

    def query(self, x: torch.Tensor, d: torch.Tensor):
        return self.field.query(x, d)

    def query_all(self, x: torch.Tensor):
        f = self.field
        sigma, geo = f.decode_density(f.features(x), x)
        sh0 = geo.new_full((geo.shape[0], 1), 0.28209479177387814)  # sh_encode(d, 0): a constant
        albedo = torch.sigmoid(f.color_net(torch.cat([geo, sh0], -1)))
        radiance = torch.sigmoid(self.radiance_net(geo)).reshape(-1, self.n_lights, 3)
        return sigma, albedo, radiance

    def param_groups(self, cfg) -> list[dict]:
        rest = [p for name, p in self.named_parameters() if name != "field.grid"]
        return [{"params": [self.field.grid], "lr": cfg.lr_grid}, {"params": rest, "lr": cfg.lr_mlp}]

    def regularizer(self, cfg, generator) -> torch.Tensor | None:
        return cfg.tv_weight * grid_tv(self.field.grid, cfg.tv_voxels, generator) if cfg.tv_weight > 0 else None


def _init_sdf(pts: torch.Tensor, shape: str, size: float) -> torch.Tensor:
    """Signed distance [...] at points [..., 3] to a centred sphere of radius `size` or cube of half side `size`."""
    if shape == "sphere":
        return torch.linalg.norm(pts, dim=-1) - size
    if shape == "box":
        q = pts.abs() - size
        return torch.linalg.norm(q.clamp(min=0.0), dim=-1) + q.amax(-1).clamp(max=0.0)
    raise ValueError(f"init_shape must be 'box' or 'sphere', not {shape!r}")


class SdfRelightField(nn.Module):
    """Geometry as a signed distance s on a vertex grid [X, Y, Z, 1] (trilinear), density
    sigma = sigmoid(-s / beta) / beta (VolSDF / NeuS style; beta a buffer the trainer anneals), albedo and the
    auxiliary per-light radiance decoded by small MLPs from a latent grid [X, Y, Z, F].

    Why: the image model takes n = -grad sigma at the expected termination point, and a free density
    learnt from a few hundred steps is a fog there (see DensityRelightField). Here sigma is a monotone
    function of s, so -grad sigma is parallel to grad s, which the eikonal term keeps a distance
    gradient: matter is solid and the normal is the surface's. s starts as the distance to a centred box
    or sphere of size init_size; RelightTrainer.carve() overwrites it with the carved hull's.
    query(x, d) -> (sigma [N], albedo [N, 3]); query_all(x) -> sigma, albedo, radiance [N, L, 3].
    """

    def __init__(self, aabb: torch.Tensor, n_lights: int, resolution=48, feat_dim: int = 16, hidden: int = 64,
                 init_shape: str = "box", init_size: float = 0.9, beta: float = 0.1, init_scale: float = 0.1):
        super().__init__()
        self.register_buffer("aabb", aabb.detach().clone().float())
        res = as_resolution(resolution)
        self.sdf = nn.Parameter(_init_sdf(vertex_points(self.aabb, res), init_shape, init_size)[..., None])
        self.grid = nn.Parameter(torch.empty(*res, feat_dim, device=self.aabb.device).uniform_(-init_scale, init_scale))
        self._set_res()
        self.register_buffer("beta", torch.tensor(float(beta), device=self.aabb.device))
        self.n_lights = n_lights
        self.color_net = nn.Sequential(nn.Linear(feat_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 3))
        self.radiance_net = nn.Sequential(nn.Linear(feat_dim, hidden), nn.ReLU(inplace=True),
                                          nn.Linear(hidden, 3 * n_lights))

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(self.sdf.shape[:3])

    def _set_res(self) -> None:
        # the grid shape as a device buffer (as VoxelField._voxel_scale): torch.tensor(shape, device=cuda)
        # per query is a pageable host-to-device copy, which waits for the stream in every training step
        self.register_buffer("_res", torch.tensor(self.resolution, device=self.sdf.device), persistent=False)

    def voxel_size(self) -> torch.Tensor:
        return (self.aabb[1] - self.aabb[0]) / (self._res - 1)

    def _voxel(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.aabb[0], self.aabb[1]
        scale = (self._res - 1).to(x.dtype)
        return ((x - lo) / (hi - lo) * scale).contiguous()

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        return ops.trilinear(self.sdf, self._voxel(x.float()))[:, 0]

    def _sigma(self, s: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(-s / self.beta) / self.beta

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self._sigma(self.signed_distance(x)).to(x.dtype)

    def query_all(self, x: torch.Tensor):
        in_dtype = x.dtype
        x = x.float()
        v = self._voxel(x)
        sigma = self._sigma(ops.trilinear(self.sdf, v)[:, 0])
        feats = ops.trilinear(self.grid, v)
        albedo = torch.sigmoid(self.color_net(feats))
        radiance = torch.sigmoid(self.radiance_net(feats)).reshape(-1, self.n_lights, 3)
        return sigma.to(in_dtype), albedo.to(in_dtype), radiance.to(in_dtype)

    def query(self, x: torch.Tensor, d: torch.Tensor):
        sigma, albedo, _ = self.query_all(x)
        return sigma, albedo

    def param_groups(self, cfg) -> list[dict]:
        rest = [p for name, p in self.named_parameters() if name not in ("sdf", "grid")]
        return [{"params": [self.grid], "lr": cfg.lr_grid}, {"params": rest, "lr": cfg.lr_mlp},
                {"params": [self.sdf], "lr": cfg.lr_sdf}]

    @torch.no_grad()
    def upsample(self, resolution) -> None:
        """Resample both grids (vertex aligned, trilinear); they become new Parameters."""
        res = as_resolution(resolution)
        for name in ("sdf", "grid"):
            g = getattr(self, name)
            new = torch.nn.functional.interpolate(g.permute(3, 0, 1, 2)[None], size=res, mode="trilinear",
                                                  align_corners=True)[0].permute(1, 2, 3, 0)
            setattr(self, name, nn.Parameter(new.contiguous()))
        self._set_res()

    def eikonal(self, n: int, generator) -> torch.Tensor:
        """Mean (|grad s| - 1)^2 by forward differences at n random vertices (sync-free)."""
        s = self.sdf[..., 0]
        res = self._res
        i, j, k = (torch.rand(n, 3, device=s.device, generator=generator) * (res - 1)).long().unbind(-1)
        c = s[i, j, k]
        vox = self.voxel_size()
        g = torch.stack([(s[i + 1, j, k] - c) / vox[0], (s[i, j + 1, k] - c) / vox[1],
                         (s[i, j, k + 1] - c) / vox[2]], -1)
        return ((torch.linalg.norm(g, dim=-1) - 1.0) ** 2).mean()

    def laplacian(self, n: int, generator) -> torch.Tensor:
        """Mean (voxel * Laplacian s)^2 at n random interior vertices: a curvature penalty that keeps the
        normals of a noisy carve smooth (sync-free)."""
        s = self.sdf[..., 0]
        res = self._res
        i, j, k = (1 + torch.rand(n, 3, device=s.device, generator=generator) * (res - 2)).long().clamp(
            max=res - 2).unbind(-1)
        c = s[i, j, k]
        lap = (s[i + 1, j, k] + s[i - 1, j, k] + s[i, j + 1, k] + s[i, j - 1, k] + s[i, j, k + 1] + s[i, j, k - 1]
               - 6.0 * c) / self.voxel_size().min()
        return (lap ** 2).mean()

    def regularizer(self, cfg, generator) -> torch.Tensor | None:
        loss = cfg.eikonal_weight * self.eikonal(cfg.tv_voxels, generator)
        if cfg.smooth_weight > 0:
            loss = loss + cfg.smooth_weight * self.laplacian(cfg.tv_voxels, generator)
        if cfg.tv_weight > 0:
            loss = loss + cfg.tv_weight * grid_tv(self.grid, cfg.tv_voxels, generator)
        return loss


def render_batch(model, rays_o, rays_d, light_index, aabb, step: float, estimator=None,
                 albedo_density_grad: bool = True):
    """Training render of camera rays [R, 3] whose pixels were lit by light `light_index` [R] (long):
    -> albedo A [R, 3] and its opacity [R] and depth [R]; radiance of the ray's light [R, 3] and its
    opacity [R] (no background). One field query serves both composites; no host sync (see render_rays).
    albedo_density_grad=False composites A (its opacity, depth) with a stop-gradient density, so what is
    computed from them trains the albedo only; the radiance and its opacity keep the density's gradient."""
    rays_d = unit_directions(rays_d)
    n = rays_o.shape[0]
    rays_o, rays_d, idx, t0, t1 = packed_samples(model, rays_o, rays_d, aabb, step, estimator)
    if rays_o.shape[0] > n:  # the padding's dummy ray (see packed_samples)
        light_index = torch.cat([light_index, light_index.new_zeros(1)])
    mid = 0.5 * (t0 + t1)
    sigma, albedo, radiance = model.query_all(rays_o[idx] + mid[:, None] * rays_d[idx])
    rad = radiance[torch.arange(idx.shape[0], device=idx.device), light_index[idx]]
    a, opacity, depth = composite(sigma if albedo_density_grad else sigma.detach(), albedo, t0, t1, idx, n, None)
    r, r_opacity, _ = composite(sigma, rad, t0, t1, idx, n, None)
    return a, opacity, depth, r, r_opacity
