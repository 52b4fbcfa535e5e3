"""pyvista scenes of grids, meshes and cameras (the `viz` extra). pyvista is imported only here.

- `gridnerf.viz.grids`: numpy extraction (density, occupancy levels, feature PCA); `viz.cameras` (camera
  frusta) and `viz.sphere_map` (visibility over directions) likewise; none imports pyvista.
- `gridnerf.viz.scenes`: the pyvista plotters (imports pyvista; `require_pyvista()` says which extra
  to install when it is missing).
- `gridnerf.viz.command`: `gridnerf inspect` (`add_parser`, `run`, and `inspect()` for a Trainer).
- `gridnerf.viz.views`: what each `--what` builds (`View`, one plotter a view; `visibility_head`).
"""
from __future__ import annotations

from ..errors import GridNerfError

MISSING_PYVISTA = "pyvista is not installed: pip install 'gridnerf[viz]'"


def require_pyvista():
    """The pyvista module, or GridNerfError naming the extra to install."""
    try:
        import pyvista
    except ImportError:
        raise GridNerfError(MISSING_PYVISTA) from None
    return pyvista
