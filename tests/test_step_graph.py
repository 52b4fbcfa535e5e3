"""CUDA-graph replay of the training step (gridnerf/step_graph.py) against the eager step it replaces.

CUDA only (graphs do not exist on the CPU); the CPU side checks that the trainer never builds one there.
"""
import pytest
import torch

from helpers import cuda_syncs_raise
from gridnerf.config import Config
from gridnerf.scenes.procedural import make_procedural_scene
from gridnerf.occupancy import SampleBudget
from gridnerf.step_graph import RAY_GROWTH, graph_fits_plan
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


def train_reporting(trainer, **kwargs):
    """trainer.train(**kwargs); an error on the way names the graph's summary (a failed capture's reason)."""
    try:
        trainer.train(**kwargs)
    except Exception as err:
        summary = trainer.step_graph.summary() if trainer.step_graph is not None else None
        raise AssertionError(f"training failed ({type(err).__name__}: {err}); step graph: {summary}") from err


def test_cpu_trainer_builds_no_graph(scene):
    trainer = Trainer(small_config("cpu", True), scene)
    assert trainer.step_graph is None and trainer.step_graph_reason == "not on CUDA"


def test_graph_fits_a_plan_near_its_rays_whose_samples_its_buffer_holds():
    # captured at 1000 rays with a 25 000-sample buffer (planned: 20 000 for 1000 rays, x 1.25)
    assert graph_fits_plan(1000, 25_000, 1000, 20_000)
    assert graph_fits_plan(1000, 25_000, 1200, 24_000)       # more rays planned, same samples a ray
    assert not graph_fits_plan(1000, 25_000, int(RAY_GROWTH * 1000) + 1, 26_000)  # recapture: a bigger batch
    assert graph_fits_plan(1000, 25_000, 900, 22_000)        # fewer rays: ~24 400 samples for the graph's 1000
    assert not graph_fits_plan(1000, 25_000, 900, 23_000)    # ~25 600 would overflow its buffer
    assert not graph_fits_plan(1000, 25_000, 500, 20_000)    # twice the samples a ray
    assert not graph_fits_plan(1000, 25_000, 0, 0)


@pytest.fixture
def synced_budget(monkeypatch):
    """SampleBudget.plan uses the last record only once its copy has landed (an event query): which step
    that is depends on host speed, so an eager and a graphed run would pick different ray counts and draw
    different rays. Waiting for the copy makes both runs plan from the same records."""
    plan = SampleBudget.plan

    def synced(self):
        if self._pending_rays and self._event is not None:
            self._event.synchronize()
        return plan(self)

    monkeypatch.setattr(SampleBudget, "plan", synced)


@cuda
def test_cuda_graph_replay_follows_the_eager_step(scene, synced_budget):
    """Same seeds, same rays: the graphed run stays as close to an eager run as a second eager run does
    (atomic additions make two eager runs differ a little), across occupancy updates and an upsample."""
    runs = {}
    for name, graph in (("eager", False), ("eager_again", False), ("graph", True)):
        trainer = Trainer(small_config("cuda", graph), scene)
        losses = []
        train_reporting(trainer, callback=lambda tr, loss: losses.append(loss))
        runs[name] = trainer, torch.stack(losses).cpu()
    (eager, loss_e), (again, loss_a), (graphed, loss_g) = runs["eager"], runs["eager_again"], runs["graph"]
    summary = graphed.step_graph.summary()
    assert summary["failure"] is None, summary
    assert summary["captures"] >= 2 and summary["replays"] >= 100, summary  # recaptured after the upsample
    assert eager.step_graph is None
    assert int(graphed.global_step) == int(eager.global_step) == 160

    def gap(a, b):
        return float((a - b).abs().max())

    noise_loss = gap(loss_a, loss_e)
    noise_grid = gap(again.field.grid.detach(), eager.field.grid.detach())
    # floors: the graph's capturable Adam rounds its bias correction on the device, the eager one on the host
    floor = 1e-3 * float(loss_e.abs().max())
    assert gap(loss_g, loss_e) <= 3 * noise_loss + floor, (gap(loss_g, loss_e), noise_loss)
    assert gap(graphed.field.grid.detach(), eager.field.grid.detach()) <= 3 * noise_grid + 1e-3
    psnr = {name: trainer.evaluate(with_ssim=False).psnr for name, (trainer, _) in runs.items()}
    assert abs(psnr["graph"] - psnr["eager"]) <= 3 * abs(psnr["eager_again"] - psnr["eager"]) + 0.05, psnr


@cuda
def test_cuda_graph_steps_do_not_synchronise(scene):
    trainer = Trainer(small_config("cuda", True), scene)
    train_reporting(trainer, steps=60)
    assert trainer.step_graph.graph is not None, trainer.step_graph.summary()
    replays = trainer.step_graph.replays
    with cuda_syncs_raise():
        for _ in range(20):  # includes two occupancy updates
            trainer.step()
    assert trainer.step_graph.replays - replays == 20, trainer.step_graph.summary()  # these very steps


@cuda
def test_cuda_graph_learning_rate_follows_the_schedule(scene):
    """The lr lives in device tensors the graph reads: after training it equals the eager schedule's."""
    trainer = Trainer(small_config("cuda", True), scene)
    train_reporting(trainer, steps=80)
    tc = trainer.cfg.train
    scale = tc.lr_decay ** (80 / tc.steps)
    lrs = {g["name"]: float(g["lr"]) for g in trainer.optimizer.param_groups}
    assert lrs["grid"] == pytest.approx(tc.lr_grid * scale, rel=1e-6)
    assert lrs["mlp"] == pytest.approx(tc.lr_mlp * scale, rel=1e-6)
    # the graph reads the lr tensors it captured: they must be these very (updated in place) tensors
    sg = trainer.step_graph
    assert sg.graph is not None, sg.summary()
    before, replays = [g["lr"] for g in trainer.optimizer.param_groups], sg.replays
    trainer.step()
    assert sg.replays == replays + 1, sg.summary()
    assert all(g["lr"] is t for g, t in zip(trainer.optimizer.param_groups, before))


def test_a_failed_capture_releases_the_registered_generators(monkeypatch):
    """After a failed capture the trainer's generator and the device's default one get a fresh copy of
    their state (torch leaves them in capture mode); plumbing only, on stand-ins (CPU generators cannot)."""

    from gridnerf.step_graph import release_generators

    class Gen:
        def __init__(self):
            self.set = []

        def clone_state(self):
            return ("state of", self)

        def graphsafe_set_state(self, state):
            self.set.append(state)

    own, default = Gen(), Gen()
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 1)
    monkeypatch.setattr(torch.cuda, "default_generators", (Gen(), default))
    release_generators(own, torch.device("cuda"))
    assert own.set == [("state of", own)] and default.set == [("state of", default)]


def test_failure_chain_names_the_first_cause_first():
    """torch.cuda.graph's exit raises from capture_end while the body's error is in flight: the reason
    a failed capture reports must lead with the body's error, not with 'capture invalidated'."""
    from gridnerf.step_graph import failure_chain

    try:
        try:
            raise RuntimeError("operation not permitted when stream is capturing\nmore detail")
        except RuntimeError:
            raise RuntimeError("CUDA error: operation failed due to a previous error during capture")
    except RuntimeError as err:
        reason = failure_chain(err)
    assert reason == ("RuntimeError: operation not permitted when stream is capturing | then "
                      "RuntimeError: CUDA error: operation failed due to a previous error during capture")


@cuda
def test_cuda_graph_captures_a_batch_the_sample_budget_cut(scene):
    """A sample budget too small for the full batch plans fewer rays: the graph captures at that plan and
    replays; the budget and the progress counters read the rays a replay ran."""
    cfg = small_config("cuda", True)
    cfg.occupancy.max_samples = 1 << 13
    cfg.field.upsample_steps = []
    trainer = Trainer(cfg, scene)
    rays = []
    train_reporting(trainer, steps=120, callback=lambda tr, loss: rays.append(tr.budget.last_rays))
    sg = trainer.step_graph
    summary = sg.summary()
    assert summary["failure"] is None and sg.graph is not None, summary
    assert summary["rays"] < cfg.train.batch_rays and summary["replays"] >= 60, summary
    assert summary["captures"] <= 8, summary  # the plan settles: no capture every few steps
    replays = sg.replays
    trainer.step()
    assert sg.replays == replays + 1 and trainer.budget.last_rays == sg.rays, summary
    assert rays[-1] == sg.rays


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_training_march_over_segments_trains_like_one_thread_a_ray(scene, device):
    """occupancy.march_segments marches the same samples (tests/test_march.py), so on the CPU a run is the
    same run bit for bit; on CUDA (atomic additions) within a second eager run's noise, graph replay included."""
    runs = []
    for segments in (1, 8, 1):
        cfg = small_config(device, device == "cuda")
        cfg.train.steps = 60
        cfg.occupancy.march_segments = segments
        trainer = Trainer(cfg, scene)
        losses = []
        train_reporting(trainer, callback=lambda tr, loss: losses.append(loss))
        runs.append(torch.stack(losses).cpu())
    one, seg, again = runs
    assert torch.isfinite(seg).all() and seg[-1] < seg[0]
    if device == "cpu":
        assert torch.equal(seg, one)
    else:
        assert float((seg - one).abs().max()) <= 4 * float((again - one).abs().max()) + 1e-4
