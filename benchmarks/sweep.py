"""Tune a preset on the GPU machine in one call: time-to-PSNR of several override sets, plus a step profile.

    python3 -P benchmarks/sweep.py --data /tmp/lego_400 --config lego --budgets 30,60 --eval-views 10 \
        --variant base: --variant "big:train.batch_rays=16384;occupancy.max_samples=1048576" \
        --profile 30 --out $OUT/sweep.json

`sweep.py --best SWEEP.json` prints the best variant's overrides (at the last budget) as --set arguments.
Each --variant is NAME:KEY=VALUE;KEY=VALUE (the keys of `gridnerf train --set`). Results are written to
--out after every variant, so a call cut off by its time limit keeps what it measured.
"""
from __future__ import annotations

import argparse
import gc
import json
import time
from pathlib import Path

import torch


def profile_steps(cfg, scene, warmup: int, steps: int) -> dict:
    """Wall ms per step (synchronised) after `warmup` steps, and the top ops of a torch.profiler trace."""
    from gridnerf.bench import profile_tables, synchronising_calls
    from gridnerf.train import Trainer

    trainer = Trainer(cfg, scene)
    trainer.train(steps=warmup)
    trainer._sync()
    start = time.perf_counter()
    trainer.train(steps=warmup + steps)
    trainer._sync()
    ms = 1e3 * (time.perf_counter() - start) / steps

    def twenty_steps():
        for _ in range(20):
            trainer.step()

    # host-device synchronisations inside step() (want: none)
    syncs = sorted({m[:200] for m in synchronising_calls(twenty_steps, trainer.device)})
    table, cpu_table = profile_tables(lambda: trainer.train(steps=trainer.global_step + steps), trainer.device,
                                      cpu_rows=25)
    demand = int(trainer.estimator.demand) if trainer.estimator is not None else -1
    return {"ms_per_step": ms, "rays": trainer.budget.rays if trainer.budget else cfg.train.batch_rays,
            "capacity": trainer.estimator.capacity if trainer.estimator is not None else -1,
            "demand": demand, "syncs": syncs, "table": table, "cpu_table": cpu_table}


def main(argv=None) -> int:
    from gridnerf.bench import device_name, time_to_psnr
    from gridnerf.config_rules import validate
    from gridnerf.configfile import resolve_config
    from gridnerf.train import resolve_device, scene_from_config

    if argv is None:
        import sys

        argv = sys.argv[1:]
    if argv[:1] == ["--best"]:  # --best SWEEP.json: the winner's overrides as `--set K=V` arguments
        variants = json.loads(Path(argv[1]).read_text())["variants"]
        best = max(variants.values(), key=lambda v: v["points"][-1]["psnr"])
        print(" ".join(f"--set {s}" for s in best["sets"]))
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--config", default="lego")
    p.add_argument("--budgets", default="30,60")
    p.add_argument("--eval-views", type=int, default=10)
    p.add_argument("--variant", action="append", default=[], help="NAME:KEY=VALUE;KEY=VALUE")
    p.add_argument("--profile", type=int, default=0, help="profile this many steps of the first variant")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    budgets = [float(b) for b in args.budgets.split(",")]
    variants = [(v.split(":", 1)[0], [s for s in v.split(":", 1)[1].split(";") if s]) for v in args.variant] \
        or [("base", [])]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"date": time.strftime("%Y-%m-%d %H:%M"), "config": args.config, "budgets": budgets,
              "eval_views": args.eval_views, "variants": {}}
    scene = None
    for i, (name, sets) in enumerate(variants):
        cfg = resolve_config(args.config, sets + ["train.device=cuda" if torch.cuda.is_available() else
                                                  "train.device=cpu"], {"scene": {"source": args.data}})
        validate(cfg)
        if scene is None:
            scene = scene_from_config(cfg, resolve_device(cfg.train.device))
            result["card"] = device_name(resolve_device(cfg.train.device))
        entry = {"sets": sets}
        if i == 0 and args.profile:
            prof = profile_steps(cfg, scene, 300, args.profile)
            print(prof["table"])
            print(prof["cpu_table"])
            entry["profile"] = prof  # the tables too: a call's printed output may be filtered
            print(f"[{name}] profile: {dict((k, v) for k, v in prof.items() if 'table' not in k)}", flush=True)
        res = time_to_psnr(cfg, scene, budgets, args.eval_views,
                           progress=lambda pt: print(f"[{name}] {pt}", flush=True))
        entry["points"] = res["points"]
        entry["compile_seconds"] = res["compile_seconds"]
        result["variants"][name] = entry
        out.write_text(json.dumps(result, indent=2))
        del res
        gc.collect()  # free the variant's GPU memory (any reference cycle included) before the next
        torch.cuda.empty_cache() if torch.cuda.is_available() else None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
