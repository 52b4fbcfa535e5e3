"""field.encoding = "multires": VoxelField's decoder on a multiresolution hash grid (Instant-NGP), and
the one constructor of a configured field (`field_from_config`)."""
from __future__ import annotations

import torch
from torch import nn

from . import ops
from .config import FieldConfig
from .field import VoxelField, decoder_nets
from .types import as_resolution


class MultiresField(VoxelField):
    """A VoxelField whose features are a multiresolution grid encoding (ops.hashgrid_encode): `grid` is the
    flat table [S, F] of `levels` levels of F features, so trainers optimise it as they do a dense grid.
    Features [N, levels F] feed the same density and colour MLPs.

    The encoding spans the box the field was built with; fit_box keeps it there (a hash table has no
    resolution to concentrate) and only zeroes the density outside the new box. `resolution` is no storage
    here but the vertex lattice [3] the field is sampled on (exports, density snapshots, voxel_size);
    upsample moves that lattice only. table_dtype "float16": the encoding reads a float16 copy of the
    float32 table (ops.hashgrid_encode's read_dtype); the optimiser, checkpoints and gradients stay float32.
    """

    def __init__(self, aabb: torch.Tensor, resolution=128, levels: int = 16, features_per_level: int = 2,
                 log2_table_size: int = 19, base_resolution: int = 16, max_resolution: int = 2048,
                 hidden: int = 64, geo_feat_dim: int = 15, sh_degree: int = 3, density_shift: float = -4.0,
                 init_scale: float = 1e-4, table_dtype: str = "float32", density_act: str = "softplus"):
        nn.Module.__init__(self)  # not VoxelField.__init__: that builds a dense grid
        self.register_buffer("aabb", aabb.detach().clone().float())
        self.register_buffer("_fitted", torch.zeros(1, dtype=torch.bool))
        self.fitted = False
        self._extent = None
        self.sh_degree = sh_degree
        self.density_shift = density_shift
        self.density_act = density_act
        self.table_size = 1 << log2_table_size
        self.table_read_dtype = None if table_dtype == "float32" else getattr(torch, table_dtype)
        self.layout = ops.hashgrid_layout(levels, base_resolution, max_resolution, self.table_size)
        # the encoding's box [2, 3] (kept by fit_box) and the kernels' level table [L, 3], on the device
        self.register_buffer("encoding_box", aabb.detach().clone().float())
        self.register_buffer("_levels", ops.level_tensor(self.layout), persistent=False)
        self.register_buffer("_lattice", torch.tensor(as_resolution(resolution), dtype=torch.int64))
        self._lattice_shape = as_resolution(resolution)
        rows = sum(lv.size for lv in self.layout)
        self.grid = nn.Parameter(torch.empty(rows, features_per_level).uniform_(-init_scale, init_scale))
        self._set_voxel_scale()
        self.density_net, self.color_net = decoder_nets(levels * features_per_level, hidden, geo_feat_dim,
                                                        sh_degree)

    @property
    def resolution(self) -> tuple[int, int, int]:
        return self._lattice_shape

    def _set_lattice(self, res) -> None:
        self._lattice_shape = as_resolution(res)
        self._lattice.copy_(torch.tensor(self._lattice_shape))
        self._set_voxel_scale()

    def sync_host_state(self) -> None:
        self._lattice_shape = tuple(int(r) for r in self._lattice.tolist())
        super().sync_host_state()

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """World points [N, 3] -> encoding [N, levels F] in the table's dtype."""
        box = self.encoding_box.to(self.grid.dtype)
        unit = (x.to(self.grid.dtype) - box[0]) / (box[1] - box[0])
        read = self.table_read_dtype if self.grid.dtype == torch.float32 else None  # a float64 twin field reads itself
        return ops.hashgrid_encode(self.grid, unit.contiguous(), self._levels, self.table_size, read)

    @torch.no_grad()
    def upsample(self, resolution) -> None:
        """The table stays (the levels are the coarse-to-fine); only the sampling lattice changes."""
        self._set_lattice(resolution)

    @torch.no_grad()
    def fit_box(self, aabb: torch.Tensor, resolution: int) -> None:
        """Density is 0 outside `aabb` from now on; the lattice becomes shape_for(resolution) of that box.
        The table and the encoding's box stay, so every feature inside the box is kept exactly."""
        box = aabb.detach().to(self.aabb)
        self._extent = (box[1] - box[0]).tolist()
        self.aabb.copy_(box)
        self._fitted.fill_(True)
        self.fitted = True
        self._set_lattice(self.shape_for(resolution))


def field_from_config(fc: FieldConfig, aabb: torch.Tensor, resolution=None) -> VoxelField:
    """The field a [field] section describes over aabb: a dense VoxelField (encoding "dense") at
    `resolution` (default fc.resolution: trainers pass their schedule's first), or a MultiresField."""
    resolution = fc.resolution if resolution is None else resolution
    if fc.encoding == "multires":
        field = MultiresField(aabb, resolution, fc.levels, fc.features_per_level, fc.log2_table_size,
                              fc.base_resolution, fc.max_resolution, fc.hidden, fc.geo_feat_dim, fc.sh_degree,
                              fc.density_shift, fc.multires_init_scale, fc.table_dtype, fc.density_activation)
    else:
        field = VoxelField(aabb, resolution, fc.feat_dim, fc.hidden, fc.geo_feat_dim, fc.sh_degree,
                           fc.density_shift, fc.init_scale, fc.density_activation)
    field.set_fused_mlp(fc.fused_mlp)
    return field
