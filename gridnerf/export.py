"""Export a trained field: a surface mesh (marching cubes on the density, PLY or OBJ) and the density
grid as VTK XML ImageData (.vti, for ParaView / pyvista). Writers are hand-rolled: no extra deps."""
from __future__ import annotations

import base64
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .files import atomic_write, atomic_write_bytes
from .errors import GridNerfError
from .occupancy_rule import occupied


@dataclass
class DensityGrid:
    """density [X, Y, Z] float32 sampled at the vertices of a regular grid spanning aabb (vertex aligned)."""
    density: np.ndarray
    origin: np.ndarray      # [3] world position of sample (0, 0, 0)
    spacing: np.ndarray     # [3] distance between neighbouring samples


def default_lattice(field, scene_aabb: torch.Tensor, resolution: int | None = None):
    """(box [2, 3], resolution) to sample a field on: the scene box at `resolution` (default the field's
    largest side), or for a fitted field (field.fit_box), which holds nothing outside its own box, that
    box at `resolution` (default its own vertices)."""
    if getattr(field, "fitted", False):
        return field.aabb, resolution or tuple(field.resolution)
    return scene_aabb, resolution or max(field.resolution)


@torch.no_grad()
def sample_density(field, aabb: torch.Tensor, resolution, chunk: int = 1 << 18) -> DensityGrid:
    """Query field.density on a resolution^3 (or [rx, ry, rz]) vertex grid spanning aabb [2, 3]."""
    res = (resolution,) * 3 if isinstance(resolution, int) else tuple(int(r) for r in resolution)
    if len(res) != 3 or min(res) < 2:
        raise GridNerfError(f"export resolution must be >= 2, got {resolution}")
    dev = aabb.device
    lo, hi = aabb[0].float(), aabb[1].float()
    axes = [torch.linspace(float(lo[i]), float(hi[i]), res[i], device=dev) for i in range(3)]
    xs, ys, zs = torch.meshgrid(*axes, indexing="ij")
    pts = torch.stack([xs, ys, zs], -1).reshape(-1, 3)
    was_training = getattr(field, "training", False)
    if hasattr(field, "eval"):
        field.eval()
    try:
        out = torch.cat([field.density(pts[s:s + chunk]).float() for s in range(0, pts.shape[0], chunk)])
    finally:
        if was_training:
            field.train()
    density = out.reshape(res).cpu().numpy().astype(np.float32)
    spacing = ((hi - lo) / (torch.tensor(res, device=dev, dtype=torch.float32) - 1)).cpu().numpy()
    return DensityGrid(density, lo.cpu().numpy().astype(np.float64), spacing.astype(np.float64))


HALF_OPAQUE = math.log(2.0)  # optical depth at which a ray is half opaque
SMALL_MESH_SHARE = 0.03  # fewer vertices than this share of R^2 (R samples a side): implausibly small (lego: 224 on 96^3)
MIN_MESH_VERTICES = 32


def surface_level(grid: DensityGrid) -> tuple[float, str]:
    """The isosurface level of a run, from its own density: rays along the lattice's axes (both ways, every
    column) accumulate optical depth sum(sigma * spacing); where one first becomes half opaque (ln 2), the
    density there is where that ray meets the surface. The level is the median of those densities, at most
    half the peak (a soft object's rays turn opaque inside its plateau: its edge is half way up); it
    follows the run's scale (a young or a soft field is less dense than a converged one). A lattice no
    ray turns half opaque in gets half its peak too. -> (level, how it was chosen, one line)."""
    d = np.asarray(grid.density, dtype=np.float32)
    if not np.isfinite(d).all():
        raise GridNerfError("density grid has non-finite values")
    hits = []
    for axis in range(3):
        for x in (d, np.flip(d, axis)):
            # optical depth up to each sample, by the trapezoid rule (the sample itself counts half)
            tau = (np.cumsum(x, axis=axis, dtype=np.float64) - 0.5 * x) * float(grid.spacing[axis])
            reached = tau >= HALF_OPAQUE
            first = np.expand_dims(reached.argmax(axis=axis), axis)
            hits.append(np.take_along_axis(x, first, axis).squeeze(axis)[reached.any(axis=axis)])
    values = np.concatenate(hits)
    lo, hi = float(d.min()), float(d.max())
    if values.size == 0 or not hi > lo:
        return 0.5 * (lo + hi), (f"half the density's peak ({hi:.3g}): no ray along the grid's axes becomes half "
                                 f"opaque")
    level = float(np.median(values))
    if level >= 0.5 * (lo + hi):  # rays turn opaque inside a plateau (a soft object): its edge, half way up
        return 0.5 * (lo + hi), (f"density {0.5 * (lo + hi):.3g}, half the peak: rays along the grid's axes turn "
                                 f"half opaque only inside its plateau (--level to choose)")
    level = max(level, lo + 1e-6 * (hi - lo))
    return level, (f"density {level:.3g}, where rays along the grid's axes turn half opaque (median of "
                   f"{values.size} rays; --level to choose)")


def small_mesh_warning(mesh: "Mesh", grid: DensityGrid, level: float) -> str | None:
    """A line when the mesh has implausibly few vertices for its lattice (< SMALL_MESH_SHARE of R^2 for
    R samples a side, at least MIN_MESH_VERTICES), else None."""
    r = max(grid.density.shape)
    floor = max(MIN_MESH_VERTICES, int(SMALL_MESH_SHARE * r * r))
    if len(mesh.vertices) >= floor:
        return None
    return (f"the mesh at level {level:.3g} has only {len(mesh.vertices)} vertices (under {floor} for a {r}^3 "
            f"lattice): the level may sit above most of the density; try a lower --level (the density spans "
            f"{float(grid.density.min()):.3g} .. {float(grid.density.max()):.3g})")


@dataclass
class Mesh:
    vertices: np.ndarray    # [V, 3] float32 (the field's coordinates, world ones after map_mesh)
    faces: np.ndarray       # [F, 3] int32
    normals: np.ndarray     # [V, 3] float32 (outward: towards lower density)
    colors: np.ndarray | None = None  # [V, 3] uint8


def marching_cubes(grid: DensityGrid, level: float) -> Mesh:
    """The iso-surface density == level (skimage marching cubes, Lewiner)."""
    from skimage import measure

    d = grid.density
    if not np.isfinite(d).all():
        raise GridNerfError("density grid has non-finite values")
    dmin, dmax = float(d.min()), float(d.max())
    if not dmin < level < dmax:
        raise GridNerfError(f"density never crosses level {level:g} (grid range {dmin:.3g} .. {dmax:.3g}); "
                            f"pass --level within it")
    verts, faces, normals, _ = measure.marching_cubes(d, level=level, spacing=tuple(grid.spacing))
    verts = verts + grid.origin[None]
    # skimage's normals are the density gradient per lattice index, whatever `spacing` says: per unit length
    # each axis divides by its spacing (a non-cubic lattice, such as an NDC box's, tilts them otherwise)
    normals = normals / np.asarray(grid.spacing, np.float64)[None]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    return Mesh(verts.astype(np.float32), faces.astype(np.int32), normals.astype(np.float32))


def map_mesh(mesh: Mesh, to_world) -> Mesh:
    """The mesh moved through a smooth map of points (to_world: [N, 3] float64 tensor -> [N, 3], e.g. a
    Space's field_to_world): vertices mapped, normals by the inverse transpose of the map's Jacobian (still
    towards lower density), faces rewound where the map turns orientation over (NDC does), colours kept."""
    if len(mesh.vertices) == 0:
        return mesh
    x = torch.from_numpy(mesh.vertices).double().requires_grad_(True)
    with torch.enable_grad():
        y = to_world(x)
        jac = torch.stack([torch.autograd.grad(y[:, i].sum(), x, retain_graph=i < 2)[0] for i in range(3)], 1)
    n = torch.from_numpy(mesh.normals).double()
    n_world = torch.linalg.solve(jac.transpose(1, 2), n[:, :, None])[:, :, 0]
    n_world = n_world / n_world.norm(dim=-1, keepdim=True).clamp(min=1e-300)
    faces = mesh.faces
    if float((torch.linalg.det(jac) < 0).double().mean()) > 0.5:
        faces = faces[:, [0, 2, 1]].copy()
    return Mesh(y.detach().numpy().astype(np.float32), faces, n_world.numpy().astype(np.float32), mesh.colors)


@torch.no_grad()
def color_vertices(field, mesh: Mesh, device, chunk: int = 1 << 16) -> None:
    """Vertex colours: the field's colour seen from outside, along the normal (view dir = -normal)."""
    if not hasattr(field, "query") or len(mesh.vertices) == 0:
        return
    v = torch.from_numpy(mesh.vertices).to(device)
    n = torch.from_numpy(mesh.normals).to(device)
    d = -n / n.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    cols = []
    for s in range(0, v.shape[0], chunk):
        _, rgb = field.query(v[s:s + chunk], d[s:s + chunk])
        cols.append(rgb.float())
    rgb = torch.cat(cols).clamp(0, 1).cpu().numpy()
    mesh.colors = np.round(rgb * 255).astype(np.uint8)


# --------------------------------------------------------------------------- mesh writers

def write_ply(mesh: Mesh, path: Path) -> None:
    """Binary little-endian PLY: x y z nx ny nz [red green blue], faces as uchar-counted int lists."""
    nv, nf = len(mesh.vertices), len(mesh.faces)
    header = ["ply", "format binary_little_endian 1.0", "comment gridnerf marching cubes",
              f"element vertex {nv}", "property float x", "property float y", "property float z",
              "property float nx", "property float ny", "property float nz"]
    fields = [("p", "<f4", (3,)), ("n", "<f4", (3,))]
    if mesh.colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields.append(("c", "u1", (3,)))
    header += [f"element face {nf}", "property list uchar int vertex_indices", "end_header"]
    verts = np.empty(nv, dtype=fields)
    verts["p"], verts["n"] = mesh.vertices, mesh.normals
    if mesh.colors is not None:
        verts["c"] = mesh.colors
    faces = np.empty(nf, dtype=[("k", "u1"), ("i", "<i4", (3,))])
    faces["k"], faces["i"] = 3, mesh.faces

    head = ("\n".join(header) + "\n").encode("ascii")

    def write(f):
        f.write(head)
        f.write(verts.tobytes())
        f.write(faces.tobytes())

    atomic_write(Path(path), write, size=len(head) + verts.nbytes + faces.nbytes)


def write_obj(mesh: Mesh, path: Path) -> None:
    """Wavefront OBJ (text): v, vn and f a//a b//b c//c (1-based)."""
    def write(f):
        f.write(b"# gridnerf marching cubes\n")
        f.write(("".join(f"v {x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in mesh.vertices)).encode())
        f.write(("".join(f"vn {x:.5g} {y:.5g} {z:.5g}\n" for x, y, z in mesh.normals)).encode())
        f.write(("".join(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in mesh.faces + 1)).encode())

    atomic_write(Path(path), write)


def write_mesh(mesh: Mesh, path: Path) -> None:
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        write_ply(mesh, path)
    elif suffix == ".obj":
        write_obj(mesh, path)
    else:
        raise GridNerfError(f"{path}: mesh format must be .ply or .obj")


def read_ply(path: Path) -> Mesh:
    """Read back what write_ply writes (for tests and tools)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    nv = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    nf = int(next(h for h in header if h.startswith("element face")).split()[-1])
    fields = [("p", "<f4", (3,)), ("n", "<f4", (3,))]
    if "property uchar red" in header:
        fields.append(("c", "u1", (3,)))
    verts = np.frombuffer(data, dtype=fields, count=nv, offset=end)
    faces = np.frombuffer(data, dtype=[("k", "u1"), ("i", "<i4", (3,))], count=nf, offset=end + verts.nbytes)
    return Mesh(verts["p"].copy(), faces["i"].copy(), verts["n"].copy(),
                verts["c"].copy() if "c" in verts.dtype.names else None)


# --------------------------------------------------------------------------- VTK ImageData

_VTK_TYPES = {np.dtype("float32"): "Float32", np.dtype("float64"): "Float64", np.dtype("uint8"): "UInt8",
              np.dtype("int32"): "Int32"}


def _b64_block(arr: np.ndarray) -> str:
    raw = np.ascontiguousarray(arr).tobytes()
    return base64.b64encode(struct.pack("<Q", len(raw)) + raw).decode("ascii")


def write_vti(path: Path, grid: DensityGrid, arrays: dict[str, np.ndarray]) -> None:
    """VTK XML ImageData (binary, base64, UInt64 headers, no compression) with point-data arrays
    [X, Y, Z] (x varies fastest in the file, as VTK expects)."""
    nx, ny, nz = grid.density.shape
    fmt = lambda v: " ".join(repr(float(x)) for x in v)
    parts = [
        '<?xml version="1.0"?>',
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        f'  <ImageData WholeExtent="0 {nx - 1} 0 {ny - 1} 0 {nz - 1}" Origin="{fmt(grid.origin)}" '
        f'Spacing="{fmt(grid.spacing)}">',
        f'    <Piece Extent="0 {nx - 1} 0 {ny - 1} 0 {nz - 1}">',
        f'      <PointData Scalars="{next(iter(arrays))}">',
    ]
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        if arr.shape != (nx, ny, nz):
            raise ValueError(f"array {name} has shape {arr.shape}, expected {(nx, ny, nz)}")
        if arr.dtype == np.bool_:
            arr = arr.astype(np.uint8)
        vtk_type = _VTK_TYPES[arr.dtype]
        flat = arr.astype(arr.dtype.newbyteorder("<")).ravel(order="F")
        parts.append(f'        <DataArray type="{vtk_type}" Name="{name}" format="binary">')
        parts.append("          " + _b64_block(flat))
        parts.append("        </DataArray>")
    parts += ["      </PointData>", "      <CellData>", "      </CellData>", "    </Piece>", "  </ImageData>",
              "</VTKFile>", ""]
    atomic_write_bytes(Path(path), "\n".join(parts).encode("ascii"))


def occupancy_from_density(density: np.ndarray, step: float, threshold: float) -> np.ndarray:
    """1 where a marching step of length `step` at this density is more opaque than `threshold` (the
    occupancy rule, gridnerf.occupancy_rule: 1 - exp(-sigma * step) > threshold), else 0; same shape."""
    return occupied(np.asarray(density), step, threshold).astype(np.uint8)
