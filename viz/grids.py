"""What `gridnerf inspect` shows, as plain numpy arrays: no pyvista here (tests and tools use these
without the `viz` extra).

- `Volume`: values on a regular lattice (point- or cell-centred) with its origin and spacing.
- `density_volume(field)`: the field's density sampled on a vertex lattice (gridnerf.export's sampler).
- `occupancy_levels(estimator | None, ...)`: per-level occupied cells and their density.
- `feature_pca(field)`: the latent grid's first principal components, as RGB in [0, 1].
- `downsample(volume, max_cells)`: block reduction for display, returning the factor used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..errors import GridNerfError

__all__ = ["Volume", "OccupancyLevel", "FeaturePCA", "density_volume", "occupancy_levels",
           "occupancy_levels_from_arrays", "occupancy_from_density", "unpack_bitfield", "level_shapes", "feature_pca",
           "downsample", "downsample_factor", "slice_index", "default_threshold", "isosurface", "as_numpy",
           "voxel_mesh", "downsample_note"]


def as_numpy(x) -> np.ndarray:
    if torch.is_tensor(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# --------------------------------------------------------------------------- volumes

@dataclass
class Volume:
    """values [X, Y, Z] or [X, Y, Z, C] on a regular lattice.

    centering "point": sample (i, j, k) sits at origin + (i, j, k) * spacing (a vertex lattice, like the
    field's latent grid); "cell": it is the cell [origin + ijk * spacing, origin + (ijk + 1) * spacing].
    factor: the display downsampling already applied (1 = full resolution).
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: np.ndarray
    centering: str = "point"
    name: str = "values"
    factor: int = 1

    def __post_init__(self):
        self.values = np.asarray(self.values)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        self.spacing = np.asarray(self.spacing, dtype=np.float64).reshape(3)
        if self.centering not in ("point", "cell"):
            raise ValueError(f"centering must be 'point' or 'cell', not {self.centering!r}")
        if self.values.ndim not in (3, 4):
            raise ValueError(f"values must be [X, Y, Z] or [X, Y, Z, C], got shape {self.values.shape}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.values.shape[:3])

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def bounds(self) -> np.ndarray:
        """[2, 3]: the box spanned by the samples (point) or covered by the cells (cell)."""
        n = np.asarray(self.shape, dtype=np.float64)
        span = (n - 1) if self.centering == "point" else n
        return np.stack([self.origin, self.origin + span * self.spacing])

    def centres(self) -> list[np.ndarray]:
        """World coordinates of the samples along each axis (cell centres for cell volumes)."""
        off = 0.0 if self.centering == "point" else 0.5
        return [self.origin[a] + (np.arange(self.shape[a]) + off) * self.spacing[a] for a in range(3)]

    def as_points(self) -> "Volume":
        """The same samples as a point lattice (cell centres become vertices)."""
        if self.centering == "point":
            return self
        return replace(self, origin=self.origin + 0.5 * self.spacing, centering="point")


def downsample_factor(shape, max_cells: int) -> int:
    """The smallest integer f with prod(ceil(n / f)) <= max_cells (1 when the grid already fits)."""
    if max_cells <= 0:
        raise GridNerfError(f"max cells must be positive, got {max_cells}")
    f = 1
    while int(np.prod([math.ceil(n / f) for n in shape])) > max_cells:
        f += 1
    return f


def _block_reduce(values: np.ndarray, f: int, how: str) -> np.ndarray:
    x, y, z = values.shape[:3]
    pad = [(0, (-x) % f), (0, (-y) % f), (0, (-z) % f)] + [(0, 0)] * (values.ndim - 3)
    if how == "max":
        v = np.pad(values, pad, mode="constant", constant_values=values.min() if values.size else 0)
    else:
        v = np.pad(values, pad, mode="edge")
    X, Y, Z = (s // f for s in v.shape[:3])
    rest = v.shape[3:]
    v = v.reshape(X, f, Y, f, Z, f, *rest)
    if how == "max":
        return v.max(axis=(1, 3, 5))
    return v.mean(axis=(1, 3, 5), dtype=np.float64).astype(values.dtype if values.dtype.kind == "f" else np.float32)


def downsample(volume: Volume, max_cells: int | None = None, how: str = "mean", factor: int | None = None) -> Volume:
    """A volume of at most max_cells samples (or reduced by an explicit integer `factor`): blocks of f^3
    samples reduced by `how` ("mean" or "max"; "max" keeps every occupied cell of a boolean grid).
    The result's `factor` records f (multiplied into any factor already applied); f == 1 returns the
    volume itself."""
    if how not in ("mean", "max"):
        raise ValueError(f"how must be 'mean' or 'max', not {how!r}")
    f = int(factor) if factor is not None else downsample_factor(volume.shape, max_cells)
    if f == 1:
        return volume
    vals = _block_reduce(volume.values, f, how)
    if volume.centering == "point":
        origin = volume.origin + 0.5 * (f - 1) * volume.spacing  # block centres
    else:
        origin = volume.origin
    return replace(volume, values=vals, origin=origin, spacing=volume.spacing * f, factor=volume.factor * f)


def downsample_note(full: Volume, shown: Volume, what: str, max_cells: int) -> str | None:
    """The line printed when a grid is shown downsampled (None when it is shown as it is)."""
    if shown.factor == full.factor:
        return None
    f = shown.factor // full.factor
    dims = lambda v: "x".join(str(n) for n in v.shape)
    return (f"{what} grid {dims(full)} shown downsampled by {f} to {dims(shown)} (--max-cells {max_cells}); "
            f"--save writes the full grid")


def slice_index(n: int, frac: float) -> int:
    """Sample index at fraction frac in [0, 1] of an axis of n samples."""
    if not 0.0 <= frac <= 1.0:
        raise GridNerfError(f"slice position must be in [0, 1], got {frac}")
    return int(min(n - 1, max(0, round(frac * (n - 1)))))


# --------------------------------------------------------------------------- density

def density_volume(field, resolution=None, aabb=None, chunk: int = 1 << 18) -> Volume:
    """Density sampled on a vertex lattice over aabb (default: the field's box), at `resolution` per axis
    (default: the field's own grid vertices, where it is exact). Uses gridnerf.export's sampler, so
    `--save out.vti` holds what `gridnerf export` writes."""
    from ..export import sample_density

    box = field.aabb if aabb is None else torch.as_tensor(aabb, dtype=torch.float32, device=field.aabb.device)
    res = tuple(field.resolution) if resolution is None else resolution
    grid = sample_density(field, box.float(), res, chunk=chunk)
    return Volume(grid.density, grid.origin, grid.spacing, "point", "density")


def default_threshold(volume: Volume, opacity: float = 0.5) -> float:
    """The density at which one voxel of the lattice is `opacity` opaque: -ln(1 - opacity) / voxel.
    A surface-like level independent of the scene's scale."""
    voxel = float(np.min(volume.spacing))
    return -math.log(1.0 - opacity) / voxel


def isosurface(volume: Volume, threshold: float):
    """gridnerf.export's marching cubes on a point volume -> export.Mesh (vertices in world units,
    normals outward). Raises GridNerfError (with the grid's range) when nothing crosses threshold."""
    from ..export import DensityGrid, marching_cubes

    v = volume.as_points()
    if v.values.ndim != 3:
        raise GridNerfError("an isosurface needs a scalar volume")
    grid = DensityGrid(np.ascontiguousarray(v.values, dtype=np.float32), v.origin, v.spacing)
    try:
        return marching_cubes(grid, float(threshold))
    except GridNerfError as e:
        raise GridNerfError(str(e).replace("pass --level", "pass --threshold")) from None


# --------------------------------------------------------------------------- occupancy

@dataclass
class OccupancyLevel:
    """One level of an occupancy grid: cells over the grid's box (cell-centred volumes). Level k of
    gridnerf's OccupancyGrid has ceil(R / 2^k) cells per axis over the same box; a coarse cell is
    occupied if any of its children is."""

    level: int
    occupied: Volume                 # bool values
    density: Volume | None = None    # float values on the same cells (level 0: the estimator's running
    #                                  density; coarser levels: its max over the children); < 0 = unseen
    source: str = "estimator"        # "estimator", or "density" (derived from the field: no estimator)

    @property
    def occupied_fraction(self) -> float:
        v = self.occupied.values
        return float(v.mean()) if v.size else 0.0

    @property
    def unseen_fraction(self) -> float:
        if self.density is None or not self.density.values.size:
            return 0.0
        return float((self.density.values < 0).mean())


def _cells_volume(values: np.ndarray, box: np.ndarray, name: str) -> Volume:
    n = np.asarray(values.shape[:3], dtype=np.float64)
    return Volume(values, box[0], (box[1] - box[0]) / n, "cell", name)


def _pool_max(d: np.ndarray, shape) -> np.ndarray:
    """Max of a fine cell grid over the children of each coarse cell (ceil(r / 2^k) cells per axis)."""
    f = [-(-a // b) for a, b in zip(d.shape, shape)]
    pad = [(0, b * fi - a) for a, b, fi in zip(d.shape, shape, f)]
    v = np.pad(d, pad, mode="constant", constant_values=-np.inf)
    v = v.reshape(shape[0], f[0], shape[1], f[1], shape[2], f[2]).max(axis=(1, 3, 5))
    return np.where(np.isfinite(v), v, -1.0).astype(np.float32)


def occupancy_levels_from_arrays(occupied, aabb, density=None, source: str = "estimator") -> list[OccupancyLevel]:
    """Levels from arrays over one box aabb [2, 3]: occupied, a list of per-level bool-like grids (finest
    first; shapes may differ) or one [L, R, R, R] / [R, R, R] array; density: the finest level's
    [R, R, R] density (coarser levels get its max over their children), or None."""
    if isinstance(occupied, (list, tuple)):
        occ = [as_numpy(o).astype(bool) for o in occupied]
    else:
        a = as_numpy(occupied)
        occ = [a.astype(bool)] if a.ndim == 3 else [x.astype(bool) for x in a]
    box = as_numpy(aabb).astype(np.float64).reshape(2, 3)
    d0 = None if density is None else as_numpy(density).astype(np.float32).reshape(occ[0].shape)
    levels = []
    for k, o in enumerate(occ):
        if o.ndim != 3:
            raise ValueError(f"occupancy level {k} must be [X, Y, Z], got {o.shape}")
        d = None if d0 is None else (d0 if o.shape == d0.shape else _pool_max(d0, o.shape))
        levels.append(OccupancyLevel(k, _cells_volume(o, box, "occupied"),
                                     None if d is None else _cells_volume(d, box, "density"), source))
    return levels


def unpack_bitfield(bits, level_shapes) -> list[np.ndarray]:
    """gridnerf's packed multi-level bitfield (levels concatenated finest first, cell i of a level at bit
    i & 7 of its byte i >> 3, cells flat with z fastest) -> per-level bool [X, Y, Z] arrays."""
    b = as_numpy(bits).astype(np.uint8).reshape(-1)
    out, offset = [], 0
    for shape in level_shapes:
        shape = tuple(int(r) for r in shape)
        n = int(np.prod(shape))
        nbytes = -(-n // 8)
        chunk = b[offset:offset + nbytes]
        if chunk.shape[0] < nbytes:
            raise GridNerfError(f"occupancy bitfield too short for levels {list(level_shapes)}")
        out.append(np.unpackbits(chunk, bitorder="little")[:n].reshape(shape).astype(bool))
        offset += nbytes
    return out


def occupancy_from_density(density: Volume, cells: int, step: float, threshold: float) -> OccupancyLevel:
    """A single-level occupancy derived from a density volume (for runs without an estimator), by the
    occupancy rule (gridnerf.occupancy_rule.cell_occupied, conservative): a cell is occupied when a step of
    length `step` through the densest vertex around it is more opaque than `threshold` (an opacity, the run's
    occupancy.threshold). Its density is that vertex max, the value the rule tested."""
    from ..occupancy_rule import cell_max_density, occupied

    d = torch.from_numpy(np.ascontiguousarray(density.as_points().values, dtype=np.float32))
    dmax = cell_max_density(d, cells).numpy()
    box = density.as_points().bounds
    return OccupancyLevel(0, _cells_volume(occupied(dmax, step, threshold), box, "occupied"),
                          _cells_volume(dmax, box, "density"), source="density")


def occupancy_levels(estimator) -> list[OccupancyLevel]:
    """Every level of a gridnerf.occupancy.OccupancyGrid (finest first): its `occupied(k)` bool grids over
    its box `aabb` (the scene box, or the tightened one), level 0's running `density` (UNSEEN = -1 for
    cells no camera sees) pooled by max onto the coarser levels."""
    n = int(getattr(estimator, "n_levels", 1))
    if not hasattr(estimator, "occupied") or not torch.is_tensor(getattr(estimator, "aabb", None)):
        raise GridNerfError(f"{type(estimator).__name__}: not an occupancy grid (no occupied(level) / aabb)")
    occ = [as_numpy(estimator.occupied(k)).astype(bool) for k in range(n)]
    dens = getattr(estimator, "density", None)
    return occupancy_levels_from_arrays(occ, as_numpy(estimator.aabb), None if dens is None else as_numpy(dens))


def level_shapes(res, n_levels: int) -> list[tuple[int, int, int]]:
    """Cells per axis of each level: ceil(r / 2^k)."""
    out = [tuple(int(r) for r in res)]
    for _ in range(max(1, n_levels) - 1):
        out.append(tuple(-(-r // 2) for r in out[-1]))
    return out


def voxel_mesh(occupied: Volume):
    """The boundary of the occupied cells of a cell volume (faces between an occupied and an empty or
    outside cell) as a triangle mesh: gridnerf.export.Mesh with flat outward normals."""
    from ..export import Mesh

    occ = np.asarray(occupied.values, dtype=bool)
    if occupied.centering != "cell":
        raise ValueError("voxel_mesh needs a cell volume")
    pad = np.pad(occ, 1)
    verts, faces, normals = [], [], []
    n_verts = 0
    # unit-cube face corners, counter-clockwise seen from outside, for the -/+ face of each axis
    quads = {
        (0, -1): [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)], (0, 1): [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)],
        (1, -1): [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)], (1, 1): [(0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)],
        (2, -1): [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)], (2, 1): [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
    }
    for (axis, side), corners in quads.items():
        shifted = np.roll(pad, -side, axis=axis)[1:-1, 1:-1, 1:-1]
        cells = np.argwhere(occ & ~shifted)                      # [M, 3]
        if not len(cells):
            continue
        c = np.asarray(corners, dtype=np.float64)                # [4, 3]
        v = (cells[:, None, :] + c[None]) * occupied.spacing + occupied.origin
        verts.append(v.reshape(-1, 3))
        idx = n_verts + np.arange(len(cells))[:, None] * 4
        faces.append(np.concatenate([idx + [0, 1, 2], idx + [0, 2, 3]], 0))
        nrm = np.zeros(3)
        nrm[axis] = side
        normals.append(np.broadcast_to(nrm, (len(cells) * 4, 3)))
        n_verts += len(cells) * 4
    if not verts:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32))
    return Mesh(np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32),
                np.concatenate(normals).astype(np.float32))


# --------------------------------------------------------------------------- latent features

@dataclass
class FeaturePCA:
    rgb: Volume                      # [X, Y, Z, 3] float32 in [0, 1]
    explained: np.ndarray            # [3] variance fraction of each component
    components: np.ndarray           # [3, F]
    mean: np.ndarray                 # [F]


def feature_pca(field_or_grid, n_components: int = 3, max_samples: int = 1 << 18, seed: int = 0,
                aabb=None) -> FeaturePCA:
    """The latent grid's first principal components as RGB: each component scaled so its 1st..99th
    percentile maps to 0..1 (clipped). Signs are fixed (largest loading positive) so colours are stable.
    field_or_grid: a VoxelField (its .grid [X, Y, Z, F] over .aabb) or a grid array with aabb given."""
    if hasattr(field_or_grid, "grid"):
        grid = as_numpy(field_or_grid.grid).astype(np.float32)
        aabb = as_numpy(field_or_grid.aabb)
    else:
        grid = as_numpy(field_or_grid).astype(np.float32)
        if aabb is None:
            raise ValueError("aabb is needed with a bare grid")
        aabb = as_numpy(aabb)
    shape, F = grid.shape[:3], grid.shape[3]
    flat = grid.reshape(-1, F)
    rng = np.random.default_rng(seed)
    sample = flat if flat.shape[0] <= max_samples else flat[rng.choice(flat.shape[0], max_samples, replace=False)]
    mean = sample.mean(0, dtype=np.float64)
    cov = np.cov((sample - mean).T.astype(np.float64)) if sample.shape[0] > 1 else np.eye(F)
    cov = np.atleast_2d(cov)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals, evecs = np.clip(evals[order], 0, None), evecs[:, order]
    k = min(n_components, F)
    comps = evecs[:, :k].T                                   # [k, F]
    signs = np.sign(comps[np.arange(k), np.abs(comps).argmax(1)])
    comps = comps * np.where(signs == 0, 1, signs)[:, None]
    proj = (flat - mean) @ comps.T                           # [N, k]
    sproj = (sample - mean) @ comps.T
    lo, hi = np.percentile(sproj, 1, axis=0), np.percentile(sproj, 99, axis=0)
    rgb = np.clip((proj - lo) / np.maximum(hi - lo, 1e-12), 0.0, 1.0)
    if k < 3:
        rgb = np.concatenate([rgb, np.zeros((rgb.shape[0], 3 - k))], 1)
    total = float(evals.sum()) or 1.0
    explained = np.zeros(3)
    explained[:k] = evals[:k] / total
    n = np.asarray(shape, dtype=np.float64)
    spacing = (aabb[1] - aabb[0]) / np.maximum(n - 1, 1)
    vol = Volume(rgb.reshape(*shape, 3).astype(np.float32), aabb[0], spacing, "point", "features_pca")
    return FeaturePCA(vol, explained, comps.astype(np.float32), mean.astype(np.float32))


# --------------------------------------------------------------------------- cameras
