"""`gridnerf bench`: run time against error (the measuring is gridnerf.bench's)."""
from __future__ import annotations

from pathlib import Path


def register(subparsers) -> None:
    """`gridnerf bench`: hooked into the CLI through gridnerf.cli.parser.PLUGINS."""
    p = subparsers.add_parser("bench", help="run time against error: accelerated vs dense, time-to-PSNR")
    p.add_argument("--compare-dense", action="store_true",
                   help="also render with the dense reference and train a run without skipping")
    p.add_argument("--render-dense", action="store_true",
                   help="also render with the dense reference, without training a run without skipping")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="PATH", help="dataset folder (Blender or instant-ngp transforms)")
    src.add_argument("--scene", metavar="NAME", help="built-in procedural scene")
    src.add_argument("--run", metavar="RUN", help="benchmark an existing run instead of training")
    p.add_argument("--config", metavar="PRESET", help="preset name or TOML path (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--no-skip-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key of the run without skipping only (with --compare-dense), e.g. "
                        "fewer rays a step: a batch that marches the whole box costs ~40x the samples")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None)
    p.add_argument("--budgets", default="10,30,60,120", help="training budgets in seconds (comma separated)")
    p.add_argument("--render-views", type=int, default=0, help="test views to render (0 = all)")
    p.add_argument("--eval-views", type=int, default=0, help="test views for time-to-PSNR points (0 = all)")
    p.add_argument("--dense-views", type=int, default=None,
                   help="test views for the (slow) dense reference (default: --render-views)")
    p.add_argument("--compare-views", type=int, default=2,
                   help="test views written as ground truth | render | 4x error PNGs (default 2)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed passes over the rendered views; the median is reported (default 3)")
    p.add_argument("--out", required=True, metavar="DIR", help="where bench.json and bench.png go")
    from .bench_methods import add_arguments

    add_arguments(p)  # --methods, --method-set
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    from ..bench import run_bench
    from ..config_rules import validate
    from ..configfile import resolve_config
    from ..errors import ConfigError
    from ..scenes.source import source_config
    from .runs import check_finite, load_run

    if args.merge:
        from .bench_methods import cmd_bench_merge

        return cmd_bench_merge(args)
    try:
        budgets = sorted(float(b) for b in args.budgets.split(","))
    except ValueError:
        raise ConfigError(f"--budgets {args.budgets!r}: expected seconds separated by commas") from None
    if not budgets or budgets[0] <= 0:
        raise ConfigError("--budgets: every budget must be > 0 seconds")
    if args.repeats < 1:
        raise ConfigError(f"--repeats {args.repeats}: expected at least 1 timed pass")
    from .runs import quiet_warp

    quiet_warp()
    if args.methods:
        from .bench_methods import cmd_bench_methods

        return cmd_bench_methods(args, budgets)
    if args.method_set:
        raise ConfigError("--method-set configures one method of --methods: name them with --methods")
    if args.no_skip_set and (args.run or not args.compare_dense):
        raise ConfigError("--no-skip-set configures the run without skipping: it needs --compare-dense "
                          "and a training bench (not --run)")
    out = Path(args.out)
    no_skip_cfg = None
    if args.run:
        from ..rundir import RunDir

        trainer = load_run(RunDir(args.run), args.device, allow_non_finite=getattr(args, "allow_non_finite", False))
        cfg, scene = trainer.cfg, trainer.scene
    else:
        sets = list(args.set) + ([f"train.device={args.device}"] if args.device else [])
        cfg = resolve_config(args.config, sets, source_config(args.data, args.scene))
        validate(cfg)
        if args.no_skip_set:
            if not cfg.occupancy.enabled:
                raise ConfigError("--no-skip-set: this config does not skip (occupancy.enabled is false), so no "
                                  "run without skipping is trained")
            no_skip_cfg = resolve_config(args.config, sets + ["occupancy.enabled=false"] + list(args.no_skip_set),
                                         source_config(args.data, args.scene))
            validate(no_skip_cfg)
            if no_skip_cfg.occupancy.enabled:
                raise ConfigError("--no-skip-set occupancy.enabled=true: the run without skipping must not skip")
        from ..train import resolve_device, scene_from_config

        scene = scene_from_config(cfg, resolve_device(cfg.train.device))
        trainer = None
    bench = run_bench(cfg, scene, out, budgets, args.compare_dense, args.render_views, args.eval_views, trainer,
                      dense_views=args.dense_views, compare_views=args.compare_views, no_skip_cfg=no_skip_cfg,
                      repeats=args.repeats, render_dense=args.render_dense)
    acc = bench["accelerated"]
    check_finite(f"bench {out}", {"the accelerated PSNR": acc["psnr"]})
    print(f"bench ({bench['card']}): accelerated {acc['psnr']:.2f} dB, {acc['ms_per_view']:.1f} ms/view, "
          f"{acc['samples_per_ray']:.1f} samples/ray", end="")
    if "dense" in bench:
        print(f"; dense {bench['dense']['psnr']:.2f} dB, {bench['dense']['ms_per_view']:.1f} ms/view; "
              f"speedup {bench['speedup']:.1f}x, skipped {100 * bench['skipped_fraction']:.1f}% of samples", end="")
    print(f" -> {out / 'bench.json'}")
    return 0
