"""pyvista scenes for `gridnerf inspect`: each `add_*` function puts one kind of object into a plotter
(a subplot), from the numpy data of `gridnerf.viz.grids`.

Colours are fixed so that a screenshot can be checked (tests look for them): voxels use the colormap
OCCUPANCY_CMAP, the volume rendering DENSITY_CMAP, the isosurface SURFACE_COLOUR (or the field's own
colour), frusta FRUSTUM_COLOUR with UP_COLOUR triangles on their top edge, density slices SLICE_CMAP,
visibility maps VISIBILITY_CMAP; the scene box is black on a white background.

Off-screen rendering needs no display: VTK picks its EGL (or OSMesa) window when there is no X server;
`configure_vtk_logging()` hides the warning it prints on the way.
"""
from __future__ import annotations

import functools

import numpy as np

from . import require_pyvista
from .cameras import Frusta
from .grids import FeaturePCA, OccupancyLevel, Volume, slice_index
from .sphere_map import SphereMap

pv = require_pyvista()

OCCUPANCY_CMAP = "viridis"
OCCUPANCY_COLOUR = "#21918c"  # viridis mid-point, when the estimator has no density
DENSITY_CMAP = "plasma"
SLICE_CMAP = "inferno"
VISIBILITY_CMAP = "cividis"
SURFACE_COLOUR = "#e8891c"     # orange
FRUSTUM_COLOUR = "#d62728"     # red
UP_COLOUR = "#1f77b4"          # blue
BOX_COLOUR = "black"
LEVEL_BOX_COLOUR = "#7f7f7f"
BACKGROUND = "white"
TEXT_COLOUR = "black"


def configure_vtk_logging() -> None:
    """Hide VTK's warnings on stderr (the 'bad X server connection' one when there is no display);
    errors still show."""
    try:
        from vtkmodules.vtkCommonCore import vtkLogger
    except ImportError:  # pragma: no cover - every VTK >= 9 has it
        return
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)


NO_OFFSCREEN_GL = ("off-screen rendering needs OpenGL through EGL or OSMesa, and this machine has neither: "
                   "install Debian's libegl1 libegl-mesa0 libgl1-mesa-dri (or libosmesa6), or run with a display")


@functools.lru_cache(maxsize=1)
def egl_device_available() -> bool:
    """Whether EGL can open a display on some device (VTK's off-screen route without X: Mesa's llvmpipe
    on a CPU, the driver on a GPU). Probed with ctypes: a missing or broken EGL returns False, where VTK
    itself would crash."""
    import ctypes

    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        return False
    vp, ci = ctypes.c_void_p, ctypes.c_int
    egl.eglGetProcAddress.restype = vp
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    egl.eglInitialize.argtypes = [vp, ctypes.POINTER(ci), ctypes.POINTER(ci)]
    egl.eglTerminate.argtypes = [vp]
    q, g = egl.eglGetProcAddress(b"eglQueryDevicesEXT"), egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    if not q or not g:
        return False
    query = ctypes.CFUNCTYPE(ci, ci, ctypes.POINTER(vp), ctypes.POINTER(ci))(q)
    get_display = ctypes.CFUNCTYPE(vp, ci, vp, vp)(g)
    devices, n = (vp * 16)(), ci()
    if not query(16, devices, ctypes.byref(n)):
        return False
    for i in range(n.value):
        dpy = get_display(0x313F, devices[i], None)  # EGL_PLATFORM_DEVICE_EXT
        major, minor = ci(), ci()
        if dpy and egl.eglInitialize(dpy, ctypes.byref(major), ctypes.byref(minor)):
            egl.eglTerminate(dpy)
            return True
    return False


def check_offscreen_gl() -> None:
    """Raise GridNerfError (naming the Debian packages) where off-screen rendering cannot work: Linux with
    no X or Wayland display, no usable EGL device and no OSMesa. VTK would segfault there."""
    import ctypes.util
    import os
    import sys

    if not sys.platform.startswith("linux") or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    if egl_device_available() or ctypes.util.find_library("OSMesa"):
        return
    from ..errors import GridNerfError

    raise GridNerfError(NO_OFFSCREEN_GL)


def new_plotter(off_screen: bool, window_size=(1024, 768), shape=(1, 1)) -> "pv.Plotter":
    """A plotter on a white background; off-screen ones are checked for a usable OpenGL first."""
    configure_vtk_logging()
    if off_screen:
        check_offscreen_gl()
    pl = pv.Plotter(off_screen=off_screen, window_size=list(window_size), shape=shape,
                    border=False, lighting="light_kit")
    pl.set_background(BACKGROUND)
    return pl


def add_title(pl, text: str, font_size: int = 10) -> None:
    pl.add_text(text, position="upper_left", font_size=font_size, color=TEXT_COLOUR)


def add_box(pl, aabb, colour=BOX_COLOUR, width: float = 2.0):
    a = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    box = pv.Box(bounds=(a[0, 0], a[1, 0], a[0, 1], a[1, 1], a[0, 2], a[1, 2])).outline()
    return pl.add_mesh(box, color=colour, line_width=width, lighting=False)


def _scalar_bar(title: str) -> dict:
    return dict(title=title, color=TEXT_COLOUR, n_labels=3, fmt="%.2g", vertical=True,
                position_x=0.84, position_y=0.12, width=0.06, height=0.6, title_font_size=12,
                label_font_size=11)


def image_data(volume: Volume, arrays: dict[str, np.ndarray] | None = None) -> "pv.ImageData":
    """A pyvista ImageData of the volume: point data for point volumes, cell data for cell volumes.
    arrays: name -> values [X, Y, Z] or [X, Y, Z, C] (default {volume.name: volume.values})."""
    arrays = arrays or {volume.name: volume.values}
    dims = np.asarray(volume.shape) + (0 if volume.centering == "point" else 1)
    img = pv.ImageData(dimensions=tuple(int(d) for d in dims), spacing=tuple(volume.spacing),
                       origin=tuple(volume.origin))
    data = img.point_data if volume.centering == "point" else img.cell_data
    for name, vals in arrays.items():
        vals = np.asarray(vals)
        flat = vals.reshape(-1, *vals.shape[3:], order="F") if vals.ndim == 3 else \
            vals.reshape(-1, vals.shape[3], order="F")
        data[name] = flat
    return img


# --------------------------------------------------------------------------- occupancy

def occupancy_mesh(level: OccupancyLevel):
    """The occupied cells as hexahedra (UnstructuredGrid) with cell arrays 'occupied' and 'log10 density';
    None when no cell is occupied."""
    occ = level.occupied
    arrays = {"occupied": occ.values.astype(np.uint8)}
    if level.density is not None:
        d = np.asarray(level.density.values, dtype=np.float32)
        arrays["log10 density"] = np.log10(np.maximum(d, 1e-6))
    if not occ.values.any():
        return None
    img = image_data(occ, arrays)
    return img.threshold(0.5, scalars="occupied", preference="cell")


def add_occupancy(pl, level: OccupancyLevel, aabb, show_edges: bool | None = None):
    """Occupied voxels of one level, coloured by log10 density (OCCUPANCY_CMAP), with the scene box."""
    add_box(pl, aabb)
    if not np.allclose(level.occupied.bounds, np.asarray(aabb).reshape(2, 3), atol=1e-6):
        add_box(pl, level.occupied.bounds, colour=LEVEL_BOX_COLOUR, width=1.0)
    vox = occupancy_mesh(level)
    if vox is None:
        return None
    if show_edges is None:
        show_edges = vox.n_cells <= 20000
    kw = dict(show_edges=show_edges, edge_color="#303030", line_width=0.5)
    if "log10 density" in vox.cell_data:
        vals = vox.cell_data["log10 density"]
        clim = [float(np.percentile(vals, 1)), float(np.percentile(vals, 99))]
        if clim[1] <= clim[0]:
            clim = [clim[0] - 0.5, clim[0] + 0.5]
        return pl.add_mesh(vox, scalars="log10 density", cmap=OCCUPANCY_CMAP, clim=clim,
                           scalar_bar_args=_scalar_bar("log10 sigma"), **kw)
    return pl.add_mesh(vox, color=OCCUPANCY_COLOUR, **kw)


# --------------------------------------------------------------------------- density

def voxel_opacity(volume: Volume) -> np.ndarray:
    """1 - exp(-sigma * voxel): how opaque one voxel of the lattice is (bounded, scale-free)."""
    voxel = float(np.min(volume.spacing))
    return (-np.expm1(-np.maximum(volume.values.astype(np.float64), 0.0) * voxel)).astype(np.float32)


def add_density_volume(pl, volume: Volume, aabb):
    """Volume rendering of the density as per-voxel opacity, coloured with DENSITY_CMAP."""
    add_box(pl, aabb)
    img = image_data(volume, {"voxel opacity": voxel_opacity(volume)})
    return pl.add_volume(img, scalars="voxel opacity", cmap=DENSITY_CMAP, clim=[0.0, 1.0],
                         opacity="linear", opacity_unit_distance=float(np.min(volume.spacing)),
                         scalar_bar_args=_scalar_bar("opacity"))


# --------------------------------------------------------------------------- isosurface

def mesh_polydata(mesh) -> "pv.PolyData":
    """gridnerf.export.Mesh -> PolyData with point normals (and 'rgb' colours when the mesh has them)."""
    tri = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    # Wind the triangles counter-clockwise seen from outside (along the outward normals): VTK's shading
    # and normal filters take the winding as the front (skimage's marching cubes winds them inwards).
    if len(tri):
        v = np.asarray(mesh.vertices, dtype=np.float64)
        fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
        nsum = np.asarray(mesh.normals, dtype=np.float64)[tri].sum(1)
        flip = (fn * nsum).sum(1) < 0
        tri[flip] = tri[flip][:, ::-1]
    faces = np.hstack([np.full((len(tri), 1), 3, dtype=np.int64), tri])
    poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float32), faces.ravel())
    poly.point_data["Normals"] = np.asarray(mesh.normals, dtype=np.float32)
    poly.point_data.active_normals_name = "Normals"
    if mesh.colors is not None:
        poly.point_data["rgb"] = np.asarray(mesh.colors, dtype=np.uint8)
    return poly


def add_isosurface(pl, mesh, aabb, opacity: float = 1.0):
    add_box(pl, aabb)
    poly = mesh_polydata(mesh)
    if "rgb" in poly.point_data:
        return pl.add_mesh(poly, scalars="rgb", rgb=True, smooth_shading=True, opacity=opacity)
    return pl.add_mesh(poly, color=SURFACE_COLOUR, smooth_shading=True, specular=0.2, opacity=opacity)


# --------------------------------------------------------------------------- cameras

def frusta_polydata(fr: Frusta) -> tuple["pv.PolyData", "pv.PolyData"]:
    """(pyramid edges as lines, up triangles as faces)."""
    n = len(fr)
    pts = np.concatenate([fr.centres[:, None], fr.corners], 1).reshape(-1, 3)   # 5 points a camera
    base = (np.arange(n) * 5)[:, None]
    segs = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]])
    lines = (base[:, None, :] + segs[None]).reshape(-1, 2)
    edges = pv.PolyData(pts.astype(np.float32), lines=np.hstack([np.full((len(lines), 1), 2), lines]).ravel())
    tri_pts = fr.up.reshape(-1, 3)
    tris = np.arange(3 * n).reshape(n, 3)
    ups = pv.PolyData(tri_pts.astype(np.float32), faces=np.hstack([np.full((n, 1), 3), tris]).ravel())
    return edges, ups


def add_frusta(pl, fr: Frusta, line_width: float = 2.0, thumbnails: bool = True):
    """Camera pyramids (FRUSTUM_COLOUR), an UP_COLOUR triangle on each image's top edge, and the image
    thumbnails on the image planes when the frusta carry them (as seen from behind the camera)."""
    edges, ups = frusta_polydata(fr)
    pl.add_mesh(edges, color=FRUSTUM_COLOUR, line_width=line_width, lighting=False)
    pl.add_mesh(ups, color=UP_COLOUR, lighting=False)
    if thumbnails and fr.images is not None:
        tcoords = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], dtype=np.float32)   # tl, tr, br, bl
        for i in range(len(fr)):
            quad = pv.PolyData(fr.corners[i].astype(np.float32), faces=[4, 0, 1, 2, 3])
            quad.active_texture_coordinates = tcoords
            pl.add_mesh(quad, texture=pv.Texture(np.ascontiguousarray(fr.images[i])), lighting=False)


# --------------------------------------------------------------------------- feature / density slices

AXES = "xyz"


def _slices(img, volume: Volume, fracs, axis: str):
    centres = volume.centres()
    pos = [float(centres[a][slice_index(len(centres[a]), fracs[a])]) for a in range(3)]
    if axis == "all":
        return img.slice_orthogonal(x=pos[0], y=pos[1], z=pos[2])
    a = AXES.index(axis)
    normal = [0.0, 0.0, 0.0]
    normal[a] = 1.0
    origin = [float(c.mean()) for c in centres]
    origin[a] = pos[a]
    return img.slice(normal=normal, origin=origin)


def add_feature_slices(pl, pca: FeaturePCA, fracs=(0.5, 0.5, 0.5), axis: str = "all", name="feature slices"):
    """Slices through the latent grid, its first 3 principal components as RGB (re-adding with the same
    name replaces them: slider widgets move them)."""
    vol = pca.rgb
    img = image_data(vol, {"pca": (np.clip(vol.values, 0, 1) * 255).round().astype(np.uint8)})
    sl = _slices(img, vol, fracs, axis)
    return pl.add_mesh(sl, scalars="pca", rgb=True, lighting=False, name=name)


def add_density_slices(pl, volume: Volume, fracs=(0.5, 0.5, 0.5), axis: str = "all", name="density slices"):
    """The same slices through the density: log10 sigma with SLICE_CMAP."""
    d = np.log10(np.maximum(volume.values.astype(np.float64), 1e-4)).astype(np.float32)
    img = image_data(volume, {"log10 density": d})
    sl = _slices(img, volume, fracs, axis)
    lo, hi = float(np.percentile(d, 1)), float(d.max())
    if hi <= lo:
        hi = lo + 1.0
    return pl.add_mesh(sl, scalars="log10 density", cmap=SLICE_CMAP, clim=[lo, hi], lighting=False, name=name,
                       scalar_bar_args=_scalar_bar("log10 sigma"))


def fit_view(pl, zoom: float = 1.0) -> None:
    """The oblique (isometric) view fitting everything shown, then zoomed by `zoom` (frusta around an
    object leave a margin that a zoom of 1.3 takes back)."""
    pl.view_isometric()
    pl.reset_camera()
    if zoom != 1.0:
        pl.camera.zoom(zoom)


def view_axis(pl, axis: str) -> None:
    """Look straight along one axis (a 2D slice view), or the default oblique view."""
    if axis == "x":
        pl.view_yz()
    elif axis == "y":
        pl.view_xz()
    elif axis == "z":
        pl.view_xy()
    else:
        pl.view_isometric()


# --------------------------------------------------------------------------- visibility

def sphere_polydata(sm: SphereMap, radius: float = 1.0, centre=None) -> "pv.StructuredGrid":
    """The map on a sphere of `radius` around centre (default: the origin), values as point data."""
    c = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64)
    pts = c + radius * sm.directions                        # [n_lat, n_lon, 3]
    grid = pv.StructuredGrid(*(np.ascontiguousarray(pts[..., k].T[:, :, None]) for k in range(3)))
    grid.point_data[sm.name] = np.ascontiguousarray(sm.values.T).ravel(order="F")
    return grid


def add_sphere_map(pl, sm: SphereMap, radius: float = 1.0, centre=None, title: str | None = None):
    grid = sphere_polydata(sm, radius, centre)
    return pl.add_mesh(grid, scalars=sm.name, cmap=VISIBILITY_CMAP, clim=[0.0, 1.0], smooth_shading=True,
                       scalar_bar_args=_scalar_bar(title or sm.name))


def add_point(pl, point, radius: float, colour=FRUSTUM_COLOUR):
    return pl.add_mesh(pv.Sphere(radius=radius, center=tuple(np.asarray(point, dtype=float))), color=colour)


# --------------------------------------------------------------------------- output

def screenshot(pl, path, window_size=None) -> np.ndarray:
    """Render off-screen and write a PNG; returns the image [H, W, 3] uint8."""
    return pl.screenshot(str(path), return_img=True, window_size=window_size)


def html_exporter(pl):
    """pyvista's HTML exporter (the `trame` plotter component of the trame-pyvista package), or None."""
    return getattr(pl, "trame", None)
