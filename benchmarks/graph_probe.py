"""Why a CUDA-graph capture of the training step fails: one short GPU run that narrows it down.

    python3 -P benchmarks/graph_probe.py --out graph_probe.json

On a small procedural scene: (1) the trainer's own capture (train.cuda_graph), (2) one eager device step
under torch.cuda.set_sync_debug_mode("error"), which raises at the first synchronising torch call, and
(3) captures of growing parts of the step (a density decode, the training march, render forward,
forward + backward, the whole device step), each warmed up on the capture stream first, then replayed
once. Each failure is reported as its exception chain (first cause first) and the innermost gridnerf
frames, so one call says which part breaks a capture and where.
"""
from __future__ import annotations

import argparse
import json
import traceback

import torch

from gridnerf.config import Config
from gridnerf.scenes.procedural import make_procedural_scene
from gridnerf.render import render_rays
from gridnerf.step_graph import failure_chain, release_generators
from gridnerf.train import Trainer


def probe_config(rays: int) -> Config:
    cfg = Config()
    cfg.field.resolution = 48
    cfg.field.initial_resolution = 48
    cfg.render.step_divisions = 128
    cfg.occupancy.resolution = 32
    cfg.occupancy.update_every = 8
    cfg.occupancy.warmup_steps = 16
    cfg.occupancy.max_samples = 1 << 17
    cfg.train.batch_rays = rays
    cfg.train.steps = 40
    cfg.train.device = "cuda"
    cfg.train.cuda_graph = True
    return cfg


def where(err: BaseException, frames: int = 6) -> list[str]:
    """The innermost exception's last frames, as 'file:line in function: code'."""
    while (err.__cause__ or err.__context__) is not None:
        err = err.__cause__ or err.__context__
    tb = traceback.extract_tb(err.__traceback__)[-frames:]
    return [f"{f.filename.split('site-packages/')[-1]}:{f.lineno} in {f.name}: {f.line}" for f in tb]


def capture(trainer: Trainer, fn, mode: str = "global") -> dict:
    """Warm fn up on a side stream, capture it, replay once: {'ok': True} or the failure's chain and place."""
    main = torch.cuda.current_stream()
    side = trainer.step_graph._stream or torch.cuda.Stream()  # the stream its eager steps ran on
    side.wait_stream(main)
    try:
        with torch.cuda.stream(side):
            fn()
        torch.cuda.synchronize()
    except Exception as err:  # noqa: BLE001 (reported, not raised: the next probe runs)
        return {"ok": False, "stage": "warm-up", "error": failure_chain(err), "where": where(err)}
    graph = torch.cuda.CUDAGraph()
    graph.register_generator_state(trainer.generator)
    try:
        with torch.cuda.stream(main), torch.cuda.graph(graph, stream=side, capture_error_mode=mode):
            fn()
        graph.replay()
        torch.cuda.synchronize()
        return {"ok": True}
    except Exception as err:  # noqa: BLE001
        release_generators(trainer.generator, trainer.device)
        torch.cuda.synchronize()
        return {"ok": False, "stage": "capture", "error": failure_chain(err), "where": where(err)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=2048)
    ap.add_argument("--out", default="graph_probe.json")
    args = ap.parse_args()
    scene = make_procedural_scene("spheres", resolution=32, n_train=8, n_test=1)
    report: dict = {"torch": torch.__version__, "device": torch.cuda.get_device_name()}

    trainer = Trainer(probe_config(args.rays), scene)
    trainer.train()
    report["trainer"] = trainer.step_graph.summary()
    print("trainer's capture:", report["trainer"], flush=True)

    trainer = Trainer(probe_config(args.rays), scene)
    trainer.step_graph.failure = "probe: no capture"  # eager steps only: states, occupancy, budget warm
    trainer.train(steps=24)
    n, capacity = trainer.budget.plan()
    trainer.estimator.capacity = capacity
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        with torch.cuda.stream(trainer.step_graph._stream or torch.cuda.Stream()):  # where its eager steps run
            trainer._device_step(n)
        torch.cuda.synchronize()
        report["sync"] = {"ok": True}
    except Exception as err:  # noqa: BLE001
        report["sync"] = {"ok": False, "error": failure_chain(err), "where": where(err)}
    finally:
        torch.cuda.set_sync_debug_mode(0)
    print("synchronising call:", report["sync"], flush=True)

    o, d, target, bg = trainer.sample_batch(n)
    x = torch.rand(4096, 3, device="cuda") * 2 - 1

    def forward():
        out = render_rays(trainer.field, o, d, trainer.aabb, trainer.train_step_size, bg, trainer.estimator)
        return torch.mean((out.rgb - target) ** 2)

    def backward():
        trainer.optimizer.zero_grad(set_to_none=True)
        forward().backward()

    def decode():
        with torch.no_grad():
            trainer.field.density(x)

    probes = {"decode": decode,
              "march": lambda: trainer.estimator.sample(trainer.field, o, d, trainer.train_step_size),
              "forward": forward, "backward": backward, "device_step": lambda: trainer._device_step(n)}
    for name, fn in probes.items():
        report[name] = capture(trainer, fn)
        print(f"{name}:", report[name], flush=True)
    if not report["device_step"]["ok"]:
        for mode in ("thread_local", "relaxed"):
            report[f"device_step_{mode}"] = capture(trainer, lambda: trainer._device_step(n), mode)
            print(f"device_step ({mode}):", report[f"device_step_{mode}"], flush=True)
    with open(args.out, "w") as fh:
        json.dump(report, fh, indent=1)


if __name__ == "__main__":
    main()
