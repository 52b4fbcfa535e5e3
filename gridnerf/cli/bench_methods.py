"""`gridnerf bench --methods nerf,grid-dense,grid,grid-multires`: every method on the same data, budgets and
evaluation views, one bench.json and DIR/report.html (the measuring is gridnerf.bench_methods')."""
from __future__ import annotations

from pathlib import Path


def add_arguments(p) -> None:
    """The --methods options of `gridnerf bench` (the parser is gridnerf.cli.bench's)."""
    p.add_argument("--methods", metavar="LIST",
                   help="train every named method (nerf, grid-dense, grid, grid-multires; comma separated) on the "
                        "same data and budgets; writes bench.json and report.html into --out")
    p.add_argument("--method-set", action="append", default=[], metavar="METHOD:KEY=VALUE",
                   help="override a config key of one method only (with --methods), e.g. nerf:train.batch_rays=1024")
    p.add_argument("--merge", nargs="+", metavar="DIR",
                   help="join --methods bench folders (same data, views and card) into one bench.json and "
                        "report.html in --out, without training")


def cmd_bench_merge(args) -> int:
    """`gridnerf bench --merge DIR DIR ... --out DIR`."""
    from ..bench_merge import merge_folders
    from ..errors import ConfigError

    given = [flag for flag, value in (("--data", args.data), ("--scene", args.scene), ("--run", args.run),
                                      ("--methods", args.methods), ("--set", args.set),
                                      ("--method-set", args.method_set), ("--no-skip-set", args.no_skip_set),
                                      ("--compare-dense", args.compare_dense), ("--render-dense", args.render_dense),
                                      ("--config", args.config)) if value]
    if given:
        raise ConfigError(f"--merge joins finished bench folders: it takes no {', '.join(given)}")
    out = Path(args.out)
    bench = merge_folders([Path(d) for d in args.merge], out)
    for name, m in bench["methods"].items():
        points = ", ".join(f"{p['budget']:g} s {p['psnr']:.2f} dB" for p in m["curve"])
        print(f"{name}: {points} (from {', '.join(m['runs'])})")
    print(f"bench --merge ({bench['card']}, {bench['commit']}) -> {out / 'bench.json'}, {out / 'report.html'}")
    return 0


def cmd_bench_methods(args, budgets: list[float]) -> int:
    """`gridnerf bench --methods ...` (budgets already parsed and checked by gridnerf.cli.bench)."""
    from ..bench_methods import method_configs, parse_method_sets, parse_methods, run_methods_bench
    from ..errors import ConfigError
    from ..scenes.source import source_config
    from ..train import resolve_device, scene_from_config
    from .runs import check_device, quiet_warp

    if args.run or args.compare_dense or args.render_dense or args.dense_views is not None:
        raise ConfigError("--methods trains every method itself: it takes no --run, --compare-dense, "
                          "--render-dense or --dense-views")
    names = parse_methods(args.methods)
    if args.no_skip_set and "grid-dense" not in names:
        raise ConfigError("--no-skip-set configures grid-dense, which --methods does not name")
    msets = parse_method_sets(args.method_set, names)
    sets = list(args.set) + ([f"train.device={args.device}"] if args.device else [])
    extra = source_config(args.data, args.scene)
    cfgs, base = method_configs(args.config, sets, extra, names, msets, args.no_skip_set)
    for cfg in cfgs.values():
        check_device(cfg.train.device)
    quiet_warp()
    scene = scene_from_config(base, resolve_device(base.train.device))
    out = Path(args.out)
    bench = run_methods_bench(cfgs, base, scene, out, budgets, args.eval_views, args.render_views, args.repeats,
                              args.compare_views)
    for name, m in bench["methods"].items():
        print(f"{name}: {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} after {m['train_seconds']:.1f} s "
              f"({m['steps']} steps, {m['samples_per_second'] / 1e6:.2f} M samples/s); render "
              f"{m['render']['ms_per_view']:.1f} ms/view; peak memory {m['peak_memory_bytes'] / 2**20:.0f} MiB")
    print(f"bench ({bench['card']}, {bench['commit']}) -> {out / 'bench.json'}, {out / 'report.html'}")
    return 0
