"""`gridnerf export`: a run's density as a marching-cubes mesh (.ply / .obj) and a VTK grid (.vti)."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import ConfigError
from .report import PROG
from .runs import check_finite, finite_float, load_run


def register(sub, common) -> None:
    p = sub.add_parser("export", parents=[common], help="marching-cubes mesh (.ply/.obj) and density grid (.vti)")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--mesh", metavar="OUT.ply|OUT.obj")
    p.add_argument("--grid", metavar="OUT.vti", help="VTK ImageData with density and occupancy (ParaView)")
    p.add_argument("--resolution", type=int, metavar="N", help="samples per axis (default: the field's grid)")
    p.add_argument("--level", type=finite_float,
                   help="density iso-level (default: where rays along the grid's axes turn half opaque, "
                        "from the run's own density)")
    p.add_argument("--device", metavar="DEV")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from .. import export as ex
    from ..rundir import RunDir

    for p, kinds in ((args.mesh, (".ply", ".obj")), (args.grid, (".vti",))):
        if p is not None and Path(p).suffix.lower() not in kinds:
            raise ConfigError(f"{p}: expected a {' or '.join(kinds)} file")
    if args.resolution is not None and args.resolution < 2:
        raise ConfigError(f"--resolution must be >= 2, not {args.resolution}")
    if args.resolution is not None:
        from ..resources import check_lattice

        check_lattice("--resolution", args.resolution)  # the lattice lives in host memory
    run = RunDir(args.run)
    mesh_path = Path(args.mesh) if args.mesh else None
    grid_path = Path(args.grid) if args.grid else None
    if mesh_path is None and grid_path is None:
        mesh_path, grid_path = run.path / "mesh.ply", run.path / "density.vti"
    trainer = load_run(run, args.device, training_views=False,
                       allow_non_finite=getattr(args, "allow_non_finite", False))
    field = trainer.field
    grid = ex.sample_density(field, *ex.default_lattice(field, trainer.aabb, args.resolution))
    check_finite(f"{run.path}: export", {"the sampled density": grid.density})
    level = args.level
    if level is None and mesh_path is not None:  # the rule `inspect --what isosurface` uses too
        level, how = ex.surface_level(grid)
        print(f"{PROG}: isosurface at {how}", file=sys.stderr)
    msg = []
    if mesh_path is not None:
        mesh = ex.marching_cubes(grid, level)
        small = ex.small_mesh_warning(mesh, grid, level)
        if small:
            print(f"{PROG}: warning: {small}", file=sys.stderr)
        ex.color_vertices(field, mesh, trainer.device)
        if trainer.space.name != "box":  # marched in the field's coordinates: the file holds world ones
            mesh = ex.map_mesh(mesh, trainer.space.field_to_world)
        mesh_path.parent.mkdir(parents=True, exist_ok=True)
        ex.write_mesh(mesh, mesh_path)
        msg.append(f"mesh {mesh_path} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces, level {level:.3g})")
    if grid_path is not None:
        occ = ex.occupancy_from_density(grid.density, trainer.eval_step_size, trainer.cfg.occupancy.threshold)
        grid_path.parent.mkdir(parents=True, exist_ok=True)
        ex.write_vti(grid_path, grid, {"density": grid.density, "occupancy": occ})
        where = "" if trainer.space.name == "box" else f", the field's {trainer.space.name} coordinates"
        msg.append(f"grid {grid_path} ({'x'.join(map(str, grid.density.shape))}{where})")
    print("exported " + "; ".join(msg))
    return 0
