"""`gridnerf inspect RUN`: look at a run's grids (occupancy voxels, density volume, isosurface, latent
feature slices, training cameras, visibility maps) in a window, or off-screen into a PNG.

`add_parser(subparsers)` (alias `register`, as gridnerf.cli's plugin list expects) and `run(args) -> int`
are the CLI; `inspect(trainer, what, ...)` does the work on a Trainer in this process (tests, notebooks):
it picks the output (window, PNG, HTML) and dispatches to the builder of gridnerf.viz.views.View for --what.
pyvista is imported lazily: without it `run` raises GridNerfError naming the `viz` extra, and the rest of
the CLI works as before.
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field as dataclass_field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, GridNerfError
from .views import View

WHATS = ("occupancy", "density", "isosurface", "features", "cameras", "visibility")
DEFAULT_MAX_CELLS = 192 ** 3  # 7.1 M: the lego preset's 160^3 grid shows whole
DEFAULT_WINDOW = (1024, 768)

# What each --what can write with --save (suffix -> description).
SAVE_KINDS = {
    "occupancy": {".vti": "the level's cells (occupied, density) as VTK ImageData",
                  ".ply": "the occupied voxels' surface", ".obj": "the occupied voxels' surface"},
    "density": {".vti": "the density grid (as gridnerf export --grid)"},
    "isosurface": {".ply": "the mesh (as gridnerf export --mesh)", ".obj": "the mesh (as gridnerf export --mesh)",
                   ".vti": "the density grid (as gridnerf export --grid)"},
    "features": {".vti": "the latent grid (feature_00..), its PCA colours and the density"},
    "cameras": {".ply": "the frusta as triangles"},
    "visibility": {},
}


@dataclass
class InspectResult:
    """What `inspect` did: files written, notes printed, and the rendered image when off-screen."""

    screenshot: Path | None = None
    html: Path | None = None
    saved: Path | None = None
    notes: list[str] = dataclass_field(default_factory=list)
    image: np.ndarray | None = None


def has_display() -> bool:
    """Whether an interactive window can open: always on Windows and macOS; on Linux and the BSDs when
    DISPLAY or WAYLAND_DISPLAY is set."""
    if sys.platform.startswith(("win", "darwin")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# --------------------------------------------------------------------------- argument parsing

def _window_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--window-size {text!r}: expected WIDTHxHEIGHT, e.g. 1024x768") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ConfigError(f"--window-size {text!r}: each side must be 16 .. 8192 pixels")
    return w, h


def _point(text: str) -> tuple[float, float, float]:
    try:
        p = tuple(float(v) for v in text.split(","))
    except ValueError:
        p = ()
    if len(p) != 3 or not all(math.isfinite(v) for v in p):
        raise ConfigError(f"--point {text!r}: expected X,Y,Z, e.g. 0,0,0.5")
    return p


def _level(text) -> int | str:
    if text is None or text == "all":
        return text
    try:
        k = int(text)
    except (TypeError, ValueError):
        raise ConfigError(f"--level {text!r}: expected a level number (0 = finest) or 'all'") from None
    if k < 0:
        raise ConfigError(f"--level {k}: levels count from 0 (the finest)")
    return k


def add_parser(subparsers):
    """Add `inspect` to the CLI's subparsers."""
    p = subparsers.add_parser(
        "inspect", help="look at a run's grids, surfaces and cameras (pyvista; the viz extra)",
        description="Show a run's occupancy grid, density, isosurface, latent features, training cameras or "
                    "visibility in an interactive window, or off-screen into a PNG (--screenshot, and always "
                    "when there is no display). Grids larger than --max-cells are shown downsampled, with a "
                    "note of the factor; --save writes the full-resolution data.")
    p.add_argument("run", metavar="RUN", help="run directory (config.toml + checkpoint.pt)")
    p.add_argument("--what", choices=WHATS, default="occupancy", help="what to show (default: occupancy)")
    p.add_argument("--level", default=None, metavar="K|all",
                   help="occupancy level (0 = finest, the default) or 'all' side by side")
    p.add_argument("--threshold", type=float, metavar="SIGMA",
                   help="isosurface density (default: as `gridnerf export`, where rays along the grid's axes "
                        "turn half opaque)")
    p.add_argument("--screenshot", metavar="OUT.png", help="render off-screen to this PNG instead of a window")
    p.add_argument("--html", metavar="OUT.html", help="write an interactive web page (needs trame-pyvista)")
    p.add_argument("--save", metavar="OUT", help="save what is shown: .ply/.obj meshes, .vti grids "
                                                 "(formats of gridnerf export)")
    p.add_argument("--window-size", type=_window_size, default=DEFAULT_WINDOW, metavar="WxH",
                   help="window / image size in pixels (default 1024x768)")
    p.add_argument("--max-cells", type=int, default=DEFAULT_MAX_CELLS, metavar="N",
                   help=f"show grids of at most N cells, downsampling larger ones (default {DEFAULT_MAX_CELLS})")
    p.add_argument("--resolution", type=int, metavar="N",
                   help="density samples per axis (default: the field's grid)")
    p.add_argument("--cameras", action="store_true", help="also draw the training cameras' frusta")
    p.add_argument("--thumbnails", action="store_true", help="put each camera's image on its frustum")
    p.add_argument("--split", default="train", choices=("train", "test", "val"), help="cameras of this split")
    p.add_argument("--slice", type=float, default=0.5, metavar="F",
                   help="features: slice position as a fraction of each axis (default 0.5)")
    p.add_argument("--axis", default="all", choices=("x", "y", "z", "all"),
                   help="features: one slice seen straight on, or three orthogonal ones (default)")
    p.add_argument("--point", type=_point, metavar="X,Y,Z", help="visibility: where (default: the box centre)")
    p.add_argument("--colour", default="solid", choices=("solid", "field"),
                   help="isosurface: one colour, or the field's own colour seen from outside")
    p.add_argument("--device", default="auto", metavar="DEV",
                   help="where to load the run: auto (CUDA when present, default) | cpu | cuda")
    p.set_defaults(func=run)
    return p


register = add_parser


def run(args) -> int:
    from . import require_pyvista

    require_pyvista()  # before loading anything: a missing extra is the first thing to say
    from ..cli.runs import load_run
    from ..rundir import RunDir

    _check_outputs(args.what, args.screenshot, args.html, args.save)
    rd = RunDir(args.run)
    rd.require_run()
    trainer = load_run(rd, args.device)
    level = _level(args.level)
    stem = args.what + (f"-level{level}" if args.what == "occupancy" and level is not None else "")
    res = inspect(trainer, args.what, level=level, threshold=args.threshold, screenshot=args.screenshot,
                  html=args.html, save=args.save, window_size=args.window_size, max_cells=args.max_cells,
                  resolution=args.resolution, cameras=args.cameras, thumbnails=args.thumbnails,
                  split=args.split, slice_at=args.slice, axis=args.axis, point=args.point, colour=args.colour,
                  default_png=rd.path / "inspect" / f"{stem}.png", run_path=rd.path)
    del res
    return 0


def _check_outputs(what, screenshot, html, save) -> None:
    if what not in WHATS:
        raise ConfigError(f"--what {what!r}: choose one of {', '.join(WHATS)}")
    if screenshot is not None and Path(screenshot).suffix.lower() != ".png":
        raise ConfigError(f"--screenshot {screenshot}: expected a .png file")
    if html is not None and Path(html).suffix.lower() not in (".html", ".htm"):
        raise ConfigError(f"--html {html}: expected an .html file")
    if save is not None:
        kinds = SAVE_KINDS[what]
        suffix = Path(save).suffix.lower()
        if not kinds:
            raise ConfigError(f"--save: --what {what} shows no grid or mesh to save (use --screenshot)")
        if suffix not in kinds:
            raise ConfigError(f"--save {save}: --what {what} saves {', '.join(sorted(kinds))} "
                              f"({'; '.join(f'{k}: {v}' for k, v in kinds.items())})")


# --------------------------------------------------------------------------- the work

def inspect(trainer, what: str = "occupancy", *, level=None, threshold: float | None = None,
            screenshot=None, html=None, save=None, window_size=DEFAULT_WINDOW, max_cells: int = DEFAULT_MAX_CELLS,
            resolution: int | None = None, cameras: bool = False, thumbnails: bool = False, split: str = "train",
            slice_at: float = 0.5, axis: str = "all", point=None, colour: str = "solid", default_png=None,
            interactive: bool | None = None, log=None, run_path=None) -> InspectResult:
    """Show one view of a Trainer (see WHATS). Off-screen when `screenshot` or `html` is given or there is
    no display (then to `screenshot`, else `default_png`); otherwise an interactive window.
    `interactive=True` forces the window's widgets even off-screen (tests). `run_path`: the run directory
    (where `visibility` finds a distilled RUN/visibility.pt). Notes (downsampling factors,
    fallbacks) are printed through `log` (default: print to stderr) and returned."""
    from . import require_pyvista

    require_pyvista()
    from . import scenes

    _check_outputs(what, screenshot, html, save)
    if max_cells < 8:
        raise ConfigError(f"--max-cells {max_cells}: must be at least 8")
    if resolution is not None and resolution < 2:
        raise ConfigError(f"--resolution {resolution}: must be at least 2")
    result = InspectResult()
    say = log or (lambda line: print(f"gridnerf inspect: {line}", file=sys.stderr))

    def note(line: str):
        result.notes.append(line)
        say(line)

    window = has_display() and screenshot is None and html is None
    if not window and screenshot is None and html is None:
        if default_png is None:
            raise GridNerfError("no display to open a window on: pass --screenshot OUT.png (or --html)")
        screenshot = Path(default_png)
        note(f"no display: rendering off-screen to {screenshot}")
    widgets = window if interactive is None else interactive

    view = View(trainer, max_cells, resolution, note, run_path)
    builders = {"occupancy": view.occupancy, "density": view.density, "isosurface": view.isosurface,
                "features": view.features, "cameras": view.cameras, "visibility": view.visibility}
    plotter = None
    try:
        plotter = builders[what](scenes, off_screen=not window, window_size=tuple(window_size), level=level,
                                 threshold=threshold, save=save, cameras=cameras, thumbnails=thumbnails,
                                 split=split, slice_at=slice_at, axis=axis, point=point, colour=colour,
                                 widgets=widgets)
        if save is not None:
            result.saved = Path(save)
        if html is not None:
            exporter = scenes.html_exporter(plotter)
            if exporter is None:
                raise GridNerfError("--html needs pyvista's web export, which is not installed here: "
                                    "pip install trame-pyvista (or use --screenshot OUT.png)")
            Path(html).parent.mkdir(parents=True, exist_ok=True)
            exporter.export_html(str(html))
            result.html = Path(html)
            say(f"wrote {html}")
        if screenshot is not None:
            Path(screenshot).parent.mkdir(parents=True, exist_ok=True)
            result.image = scenes.screenshot(plotter, screenshot)
            result.screenshot = Path(screenshot)
            say(f"wrote {screenshot} ({result.image.shape[1]}x{result.image.shape[0]})")
        if window:
            plotter.show(title=f"gridnerf inspect: {what}")
    finally:
        if plotter is not None:
            plotter.close()
    return result
