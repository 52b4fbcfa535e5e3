"""What each `gridnerf inspect --what` builds: `View` makes one pyvista plotter per view from a Trainer
(through gridnerf.viz.scenes, passed in, so this module never imports pyvista), and `visibility_head` finds
the run's NeRV head."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import ConfigError, GridNerfError


class View:
    """Builds one plotter per --what from a Trainer; caches the density grid between uses."""

    def __init__(self, trainer, max_cells: int, resolution: int | None, note, run_path=None):
        self.t = trainer
        self.run_path = run_path
        self.field = trainer.field
        self.aabb = trainer.aabb.detach().cpu().numpy().astype(np.float64)
        self.max_cells = max_cells
        self.resolution = resolution
        self.note = note
        self._density = None

    # ------------------------------------------------------------------ shared pieces

    def density(self, scenes, **kw):
        vol = self.density_grid()
        shown = self.shown(vol, "density", "mean")
        pl = scenes.new_plotter(kw["off_screen"], kw["window_size"])
        scenes.add_density_volume(pl, shown, self.aabb)
        self.maybe_cameras(scenes, pl, kw)
        scenes.add_title(pl, self.title("density: voxel opacity 1 - exp(-sigma dx)", shown))
        scenes.fit_view(pl, zoom=self.zoom(kw))
        if kw["save"]:
            self.save_density(kw["save"], vol)
        return pl

    def density_grid(self):
        from ..export import default_lattice
        from .grids import density_volume

        if self._density is None:
            box, res = default_lattice(self.field, self.t.aabb, self.resolution)
            self._density = density_volume(self.field, res, aabb=box)
        return self._density

    def shown(self, vol, what: str, how: str):
        from .grids import downsample, downsample_note

        shown = downsample(vol, self.max_cells, how)
        line = downsample_note(vol, shown, what, self.max_cells)
        if line:
            self.note(line)
        return shown

    def title(self, text: str, shown=None, extra: str = "") -> str:
        step = getattr(self.t, "global_step", 0)
        dims = "" if shown is None else " " + "x".join(map(str, shown.shape))
        ds = "" if shown is None or shown.factor == 1 else f" (downsampled {shown.factor}x)"
        return f"{text}{dims}{ds}  step {step}{extra}"

    def threshold(self, threshold, say: bool = True):
        """--threshold, else the isosurface level of export.surface_level (noted when `say`)."""
        if threshold is not None:
            if not math.isfinite(threshold) or threshold <= 0:
                raise ConfigError(f"--threshold {threshold}: must be a positive density")
            return float(threshold)
        from ..export import surface_level

        t, how = surface_level(_as_density_grid(self.density_grid()))  # the rule of `gridnerf export`
        if say:
            self.note(f"isosurface at {how.replace('--level', '--threshold')}")
        return t

    def frusta(self, split: str, thumbnails: bool):
        from .cameras import camera_frusta

        sp = getattr(self.t.scene, split, None)
        if sp is None or len(sp) == 0:
            raise GridNerfError(f"the scene has no '{split}' split to take cameras from")
        return camera_frusta(sp.cameras, aabb=self.aabb, images=sp.images if thumbnails else None,
                             names=sp.names)

    @staticmethod
    def zoom(kw) -> float:
        return 1.3 if kw.get("cameras") or kw.get("thumbnails") else 1.0

    def maybe_cameras(self, scenes, pl, kw):
        if kw["cameras"] or kw["thumbnails"]:
            scenes.add_frusta(pl, self.frusta(kw["split"], kw["thumbnails"]))

    def save_density(self, path, vol):
        from .. import export as ex

        grid = ex.DensityGrid(vol.values.astype(np.float32), vol.origin, vol.spacing)
        occ = ex.occupancy_from_density(grid.density, self.t.eval_step_size, self.t.cfg.occupancy.threshold)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        ex.write_vti(Path(path), grid, {"density": grid.density, "occupancy": occ})
        self.note(f"saved the density grid {'x'.join(map(str, vol.shape))} to {path}")

    # ------------------------------------------------------------------ views

    def occupancy_levels(self):
        """(levels, estimator) of the run's occupancy grid, or without one a single level derived from the
        density by the occupancy rule at the run's occupancy.threshold and evaluation step (the step the
        grid and `gridnerf export` use), and None."""
        from ..occupancy_rule import density_threshold
        from .grids import occupancy_from_density, occupancy_levels

        est = getattr(self.t, "estimator", None)
        if est is not None:
            return occupancy_levels(est), est
        oc, step = self.t.cfg.occupancy, self.t.eval_step_size
        levels = [occupancy_from_density(self.density_grid(), oc.resolution, step, oc.threshold)]
        self.note(f"this run has no occupancy grid: cells derived from the density ({oc.resolution}^3, "
                  f"opacity per step > {oc.threshold:g}: density > {density_threshold(oc.threshold, step):.3g})")
        return levels, None

    def occupancy(self, scenes, level=None, **kw):
        from .grids import downsample, downsample_note

        levels, est = self.occupancy_levels()
        thr = None if est is None else getattr(est, "threshold", None)
        if level == "all":
            chosen = levels
        else:
            k = 0 if level is None else int(level)
            if k >= len(levels):
                raise GridNerfError(f"--level {k}: the occupancy grid has {len(levels)} level"
                                    f"{'s' if len(levels) != 1 else ''} (0 .. {len(levels) - 1})")
            chosen = [levels[k]]
        n = len(chosen)
        cols = min(n, 2) if n > 1 else 1
        rows = -(-n // cols)
        pl = scenes.new_plotter(kw["off_screen"], kw["window_size"], shape=(rows, cols))
        for i, lv in enumerate(chosen):
            pl.subplot(i // cols, i % cols)
            occ = downsample(lv.occupied, self.max_cells, "max")
            line = downsample_note(lv.occupied, occ, f"occupancy level {lv.level}", self.max_cells)
            if line:
                self.note(line)
            dens = None if lv.density is None else downsample(lv.density, how="max", factor=occ.factor)
            shown = type(lv)(lv.level, occ, dens, lv.source)
            actor = scenes.add_occupancy(pl, shown, self.aabb)
            frac = lv.occupied_fraction
            extra = f"  occupied {100 * frac:.1f}%"
            if lv.unseen_fraction:
                extra += f", unseen {100 * lv.unseen_fraction:.1f}%"
            if actor is None:
                self.note(f"occupancy level {lv.level}: no occupied cell")
            src = " (from density)" if lv.source != "estimator" else (
                f" (density > {float(thr.reshape(-1)[0]):.3g})" if est is not None and hasattr(thr, "reshape") else "")
            scenes.add_title(pl, self.title(f"occupancy level {lv.level}{src}", shown.occupied, extra),
                             font_size=10 if n == 1 else 8)
            self.maybe_cameras(scenes, pl, kw)
            scenes.fit_view(pl, zoom=self.zoom(kw))
        if n > 1:
            pl.link_views()
        if kw["save"]:
            self.save_occupancy(kw["save"], chosen[0])
        return pl

    def save_occupancy(self, path, lv):
        from .. import export as ex
        from .grids import voxel_mesh

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".vti":
            pts = lv.occupied.as_points()
            arrays = {"occupied": lv.occupied.values.astype(np.uint8)}
            if lv.density is not None:
                arrays["density"] = lv.density.values.astype(np.float32)
            ex.write_vti(path, ex.DensityGrid(arrays["occupied"], pts.origin, pts.spacing), arrays)
            self.note(f"saved occupancy level {lv.level} ({'x'.join(map(str, lv.occupied.shape))} cells, "
                      f"as points at the cell centres) to {path}")
        else:
            mesh = voxel_mesh(lv.occupied)
            ex.write_mesh(mesh, path)
            self.note(f"saved the surface of occupancy level {lv.level} ({len(mesh.faces)} triangles) to {path}")

    def surface(self, threshold, colour: str):
        """(mesh to show, the density volume it came from, the level)."""
        from .. import export as ex
        from .grids import isosurface

        t = self.threshold(threshold)
        shown_vol = self.shown(self.density_grid(), "density", "mean")
        shown = isosurface(shown_vol, t)
        small = ex.small_mesh_warning(shown, _as_density_grid(shown_vol), t)
        if small:
            self.note(f"warning: {small.replace('--level', '--threshold')}")
        if colour == "field":
            ex.color_vertices(self.field, shown, self.t.device)
        return shown, shown_vol, t

    def isosurface(self, scenes, threshold=None, colour="solid", **kw):
        from .. import export as ex
        from .grids import isosurface

        shown, shown_vol, t = self.surface(threshold, colour)
        pl = scenes.new_plotter(kw["off_screen"], kw["window_size"])
        scenes.add_isosurface(pl, shown, self.aabb)
        self.maybe_cameras(scenes, pl, kw)
        scenes.add_title(pl, self.title(f"isosurface sigma = {t:.3g}", shown_vol,
                                        f"  {len(shown.faces)} triangles"))
        scenes.fit_view(pl, zoom=self.zoom(kw))
        if kw["widgets"]:
            self.threshold_slider(scenes, pl, t, colour)
        save = kw["save"]
        if save:
            path = Path(save)
            if path.suffix.lower() == ".vti":
                self.save_density(path, self.density_grid())
            else:
                vol = self.density_grid()
                full = shown if shown_vol is vol and colour == "field" else isosurface(vol, t)
                if full.colors is None:
                    ex.color_vertices(self.field, full, self.t.device)
                path.parent.mkdir(parents=True, exist_ok=True)
                ex.write_mesh(full, path)
                self.note(f"saved the isosurface ({len(full.vertices)} vertices, {len(full.faces)} faces, "
                          f"sigma {t:.3g}) to {path}")
        return pl

    def threshold_slider(self, scenes, pl, t, colour):
        from .grids import isosurface

        vol = self.shown(self.density_grid(), "density", "mean")
        hi = float(vol.values.max())
        lo = max(1e-3, float(np.percentile(vol.values, 50)))
        if hi <= lo:
            return

        def update(value):
            try:
                mesh = isosurface(vol, float(value))
            except GridNerfError:
                return
            if colour == "field":
                from .. import export as ex

                ex.color_vertices(self.field, mesh, self.t.device)
            poly = scenes.mesh_polydata(mesh)
            kw = dict(scalars="rgb", rgb=True) if mesh.colors is not None else dict(color=scenes.SURFACE_COLOUR)
            pl.add_mesh(poly, name="isosurface", smooth_shading=True, **kw)

        pl.add_slider_widget(update, [lo, hi], value=min(max(t, lo), hi), title="sigma", pointa=(0.6, 0.92),
                             pointb=(0.95, 0.92), style="modern", color=scenes.TEXT_COLOUR, fmt="%.3g",
                             interaction_event="end")

    def features(self, scenes, slice_at=0.5, axis="all", **kw):
        from .. import export as ex
        from .grids import density_volume, downsample, downsample_note, feature_pca

        pca = feature_pca(self.field)
        dens = density_volume(self.field)  # on the latent grid's own vertices: the slices line up
        rgb = downsample(pca.rgb, self.max_cells, "mean")
        line = downsample_note(pca.rgb, rgb, "latent feature", self.max_cells)
        if line:
            self.note(line)
        dshow = downsample(dens, how="mean", factor=rgb.factor)
        shown_pca = type(pca)(rgb, pca.explained, pca.components, pca.mean)
        pl = scenes.new_plotter(kw["off_screen"], kw["window_size"], shape=(1, 2))
        fracs = [float(slice_at)] * 3
        ev = ", ".join(f"{100 * e:.0f}%" for e in pca.explained)

        def draw(fr):
            pl.subplot(0, 0)
            scenes.add_feature_slices(pl, shown_pca, fr, axis)
            pl.subplot(0, 1)
            scenes.add_density_slices(pl, dshow, fr, axis)

        for col in (0, 1):
            pl.subplot(0, col)
            scenes.add_box(pl, self.aabb)
        draw(fracs)
        pl.subplot(0, 0)
        scenes.add_title(pl, self.title(f"latent features: PCA as RGB ({ev} of variance)", rgb), font_size=9)
        scenes.view_axis(pl, axis)
        pl.subplot(0, 1)
        scenes.add_title(pl, self.title("density (log10)", dshow), font_size=9)
        scenes.view_axis(pl, axis)
        pl.link_views()
        if kw["widgets"]:
            names = "xyz" if axis == "all" else axis
            for j, ax in enumerate(names):
                a = "xyz".index(ax)

                def moved(value, a=a):
                    fracs[a] = float(value)
                    draw(fracs)
                    pl.subplot(0, 0)

                pl.subplot(0, 0)
                y = 0.1 + 0.1 * j
                pl.add_slider_widget(moved, [0.0, 1.0], value=fracs[a], title=f"{ax} slice",
                                     pointa=(0.05, y), pointb=(0.45, y), style="modern",
                                     color=scenes.TEXT_COLOUR, interaction_event="always")
        save = kw["save"]
        if save:
            grid = ex.DensityGrid(dens.values.astype(np.float32), dens.origin, dens.spacing)
            feats = self.field.grid.detach().float().cpu().numpy()
            arrays = {"density": grid.density}
            for c in range(3):
                arrays[f"pca_{c}"] = pca.rgb.values[..., c].astype(np.float32)
            for c in range(feats.shape[3]):
                arrays[f"feature_{c:02d}"] = feats[..., c]
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            ex.write_vti(Path(save), grid, arrays)
            self.note(f"saved the latent grid {'x'.join(map(str, dens.shape))}x{feats.shape[3]} to {save}")
        return pl

    def cameras(self, scenes, split="train", thumbnails=False, threshold=None, **kw):
        from .. import export as ex
        from .cameras import frusta_mesh
        from .grids import isosurface

        fr = self.frusta(split, thumbnails)
        pl = scenes.new_plotter(kw["off_screen"], kw["window_size"])
        scenes.add_box(pl, self.aabb)
        try:  # the object, faintly, so that cameras looking past it stand out
            vol = self.shown(self.density_grid(), "density", "mean")
            t = self.threshold(threshold, say=False)
            scenes.add_isosurface(pl, isosurface(vol, t), self.aabb, opacity=0.4)
        except GridNerfError as e:
            self.note(f"no isosurface to show with the cameras ({e})")
        scenes.add_frusta(pl, fr)
        scenes.add_title(pl, self.title(f"{len(fr)} {split} cameras (blue triangle: image top, +Y)"))
        scenes.fit_view(pl, zoom=1.3)
        if kw["save"]:
            mesh = frusta_mesh(fr)
            Path(kw["save"]).parent.mkdir(parents=True, exist_ok=True)
            ex.write_mesh(mesh, Path(kw["save"]))
            self.note(f"saved {len(fr)} frusta to {kw['save']}")
        return pl

    def visibility(self, scenes, point=None, threshold=None, **kw):
        from ..visibility import MarchGrid
        from .grids import isosurface
        from .sphere_map import visibility_map

        dev = self.t.device
        p = np.asarray(point if point is not None else 0.5 * (self.aabb[0] + self.aabb[1]), dtype=np.float64)
        if not ((p >= self.aabb[0]).all() and (p <= self.aabb[1]).all()):
            raise GridNerfError(f"--point {tuple(p)} lies outside the scene box {self.aabb.tolist()}")
        grid = MarchGrid.from_field(self.field)
        maps = [("marched density", visibility_map(lambda x, w: grid.march(x, w), p, device=dev))]
        head, source = visibility_head(self.t, self.run_path)
        if head is not None:
            head.eval()
            maps.append((f"NeRV head ({source})", visibility_map(lambda x, w: head(x, w), p, device=dev)))
        else:
            self.note("this run has no visibility head: showing the density march only")
        pl = scenes.new_plotter(kw["off_screen"], kw["window_size"], shape=(1, 1 + len(maps)))
        pl.subplot(0, 0)
        diag = float(np.linalg.norm(self.aabb[1] - self.aabb[0]))
        scenes.add_box(pl, self.aabb)
        try:
            vol = self.shown(self.density_grid(), "density", "mean")
            t = self.threshold(threshold, say=False)
            scenes.add_isosurface(pl, isosurface(vol, t), self.aabb, opacity=0.5)
        except GridNerfError as e:
            self.note(f"no isosurface to show around the point ({e})")
        scenes.add_point(pl, p, 0.015 * diag)
        scenes.add_title(pl, self.title(f"point {tuple(round(float(v), 3) for v in p)}"), font_size=9)
        pl.view_isometric()
        for i, (name, sm) in enumerate(maps):
            pl.subplot(0, 1 + i)
            scenes.add_sphere_map(pl, sm, title="V")
            scenes.add_title(pl, f"visibility from the point: {name}", font_size=9)
            pl.view_isometric()
        return pl


def visibility_head(trainer, run_path=None):
    """(the run's NeRV visibility head, where it came from), or (None, None): RUN/visibility.pt when there
    is one (the head `gridnerf relight` uses: written by joint training, replaced by `gridnerf distill`),
    else the head the checkpoint trains jointly (trainer.visibility.head)."""
    from ..rundir import VISIBILITY_HEAD

    if run_path is not None and (Path(run_path) / VISIBILITY_HEAD).is_file():
        from ..visibility import load_head

        return load_head(Path(run_path) / VISIBILITY_HEAD, trainer.aabb, trainer.device), VISIBILITY_HEAD
    joint = getattr(trainer, "visibility", None)
    head = getattr(joint, "head", joint)
    if head is not None and callable(head):
        return head, "joint"
    return None, None


def _as_density_grid(volume):
    """A grids.Volume of density as gridnerf.export's DensityGrid (vertex samples)."""
    from ..export import DensityGrid

    v = volume.as_points()
    return DensityGrid(np.ascontiguousarray(v.values, dtype=np.float32), v.origin, v.spacing)
