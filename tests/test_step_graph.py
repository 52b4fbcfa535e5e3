"""CUDA-graph replay of the training step (gridnerf/step_graph.py) against the eager step it replaces.

CUDA only (graphs do not exist on the CPU); the CPU side checks that the trainer never builds one there.
"""
import pytest
import torch

from gridnerf.config import Config
from gridnerf.data.procedural import make_procedural_scene
from gridnerf.train import Trainer

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")


def small_config(device: str, graph: bool) -> Config:
    cfg = Config()
    cfg.field.resolution = 32
    cfg.field.initial_resolution = 16
    cfg.field.upsample_steps = [100]   # the graph must be dropped and captured again
    cfg.render.step_divisions = 96
    cfg.occupancy.resolution = 32
    cfg.occupancy.update_every = 8     # updates between replays: the bitfield is copied in
    cfg.occupancy.warmup_steps = 32
    cfg.occupancy.max_samples = 1 << 16
    cfg.train.batch_rays = 1024
    cfg.train.steps = 160
    cfg.train.device = device
    cfg.train.cuda_graph = graph
    return cfg


@pytest.fixture(scope="module")
def scene():
    return make_procedural_scene("spheres", resolution=32, n_train=12, n_test=2)


def test_cpu_trainer_builds_no_graph(scene):
    trainer = Trainer(small_config("cpu", True), scene)
    assert trainer.step_graph is None and trainer.step_graph_reason == "not on CUDA"


@cuda
def test_cuda_graph_replay_follows_the_eager_step(scene):
    """Same seeds, same rays: the losses and the trained field of the two trainers agree (up to the order
    of atomic additions), across occupancy updates and an upsample."""
    runs = {}
    for graph in (False, True):
        trainer = Trainer(small_config("cuda", graph), scene)
        losses = []
        trainer.train(callback=lambda tr, loss: losses.append(loss))
        runs[graph] = trainer, torch.stack(losses).cpu()
    eager, graphed = runs[False][0], runs[True][0]
    summary = graphed.step_graph.summary()
    assert summary["failure"] is None, summary
    assert summary["captures"] >= 2 and summary["replays"] >= 100, summary  # recaptured after the upsample
    assert eager.step_graph is None
    torch.testing.assert_close(runs[True][1], runs[False][1], rtol=2e-2, atol=1e-4)
    torch.testing.assert_close(graphed.field.grid, eager.field.grid, rtol=0.0, atol=2e-2)
    a, b = eager.evaluate(with_ssim=False), graphed.evaluate(with_ssim=False)
    assert abs(a.psnr - b.psnr) < 0.2, (a.psnr, b.psnr)
    assert int(graphed.global_step) == int(eager.global_step) == 160


@cuda
def test_cuda_graph_steps_do_not_synchronise(scene):
    trainer = Trainer(small_config("cuda", True), scene)
    trainer.train(steps=60)
    assert trainer.step_graph.graph is not None, trainer.step_graph.summary()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(20):  # includes two occupancy updates
            trainer.step()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert trainer.step_graph.replays >= 20


@cuda
def test_cuda_graph_learning_rate_follows_the_schedule(scene):
    """The lr lives in device tensors the graph reads: after training it equals the eager schedule's."""
    trainer = Trainer(small_config("cuda", True), scene)
    trainer.train(steps=80)
    tc = trainer.cfg.train
    scale = tc.lr_decay ** (80 / tc.steps)
    lrs = {g["name"]: float(g["lr"]) for g in trainer.optimizer.param_groups}
    assert lrs["grid"] == pytest.approx(tc.lr_grid * scale, rel=1e-6)
    assert lrs["mlp"] == pytest.approx(tc.lr_mlp * scale, rel=1e-6)
