"""Data-parallel training on 2 CPU processes (gloo): a 2-rank run equals a 1-rank run whose batch is the union
of both ranks' rays, occupancy grids stay identical across ranks, and a checkpoint written by 2 ranks resumes
on 1 (and back through the CLI).

One spawn of 2 workers does all the 2-rank work (module fixture); the 1-rank references run in this process.
"""
import dataclasses
import json

import pytest
import torch

from gridnerf.checkpoint import load_checkpoint, restore_trainer, save_checkpoint
from gridnerf.config import Config
from gridnerf.occupancy_rule import density_threshold
from gridnerf.scenes.procedural import make_procedural_scene
from gridnerf.train import Trainer

WORLD = 2
BATCH = 128  # per rank; the 1-rank reference uses WORLD * BATCH
EXACT_STEPS = 5
OCC_STEPS = 10


def scene():
    return make_procedural_scene("sphere", resolution=16, n_train=4, n_test=1)


def tiny_config(occupancy: bool) -> Config:
    cfg = Config()
    cfg.scene = dataclasses.replace(cfg.scene, source="sphere", resolution=16, n_train=4, n_test=1)
    cfg.field = dataclasses.replace(cfg.field, resolution=12, feat_dim=8, hidden=16)
    cfg.render = dataclasses.replace(cfg.render, step_divisions=64)
    cfg.occupancy = dataclasses.replace(cfg.occupancy, enabled=occupancy, resolution=12, levels=2, update_every=2,
                                        warmup_steps=4, max_samples=1 << 14, tighten_box=True)
    cfg.train = dataclasses.replace(cfg.train, batch_rays=BATCH, steps=100, device="cpu", seed=3)
    return cfg


def params(trainer):
    """The field's floating-point state (parameters and float buffers such as its box)."""
    return {k: v.detach().clone() for k, v in trainer.field.state_dict().items() if v.is_floating_point()}


def occupancy_state(trainer):
    est = trainer.estimator
    return {"density": est.density.clone(), "threshold": est.threshold.clone(), "bitfield": est.bitfield.clone(),
            "n_updates": int(est.n_updates)}


# --------------------------------------------------------------------------- the 2-rank worker

def worker(cfg, ckpt_path):
    """Every 2-rank case in one process group; returns what the tests compare (rank 0 also checkpoints)."""
    from gridnerf import distributed as gd

    class Recording(gd.DistributedTrainer):
        """Records the occupancy state around each hook call: with identical ranks the hook is a no-op."""

        def after_occupancy_update(self):
            before = occupancy_state(self)
            super().after_occupancy_update()
            self.hook_calls.append((self.global_step, before, occupancy_state(self)))

    r = gd.rank()
    out = {"rank": r}
    # (a) exact equivalence, occupancy off
    tr = gd.DistributedTrainer(cfg, scene())
    out["rays_first"] = [t.clone() for t in _peek_batch(tr)]
    tr.train(steps=EXACT_STEPS)
    out["exact"] = params(tr)
    # (b) occupancy on: grids identical after updates (warm-up ones, subset ones, the tightening one)
    occ = dataclasses.replace(cfg, occupancy=dataclasses.replace(cfg.occupancy, enabled=True))
    tr = Recording(occ, scene())
    tr.hook_calls = []
    tr.train(steps=OCC_STEPS)
    out["hook_calls"] = tr.hook_calls
    out["occ"] = occupancy_state(tr)
    out["occ_params"] = params(tr)
    out["tightened"] = bool(tr.estimator._tightened)
    out["steps"] = tr.global_step
    if r == 0:
        save_checkpoint(tr, ckpt_path)
    # the hook reconciles grids that disagree: perturb rank 1's, reduce, expect the max
    est = tr.estimator
    before = est.density.clone()
    if r == 1:
        est.density = torch.where(est.density >= 0, est.density + 0.5, est.density)
    gd.DistributedTrainer.after_occupancy_update(tr)
    out["reconciled"] = occupancy_state(tr)
    out["reconciled_ok"] = bool(torch.equal(est.density, torch.where(before >= 0, before + 0.5, before)))
    # (d) resume with a different N: only rank 0 loads the checkpoint; train() hands its state to rank 1
    tr = gd.DistributedTrainer(occ, scene())
    if r == 0:
        restore_trainer(tr, load_checkpoint(ckpt_path), ckpt_path, rng=True)
    tr.train(steps=OCC_STEPS + 2)
    out["resumed"] = params(tr)
    out["resumed_occ"] = occupancy_state(tr)
    out["resumed_generator"] = tr.generator.get_state()
    return out


def _peek_batch(tr):
    """The rays this rank will draw first (from a copy of its generator)."""
    g = torch.Generator().set_state(tr.generator.get_state())
    n_img, h, w = tr.images.shape[:3]
    return (torch.randint(0, n_img * h * w, (BATCH,), generator=g),)


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    from gridnerf.distributed import launch

    ckpt = tmp_path_factory.mktemp("dist") / "checkpoint.pt"
    results = launch(tiny_config(occupancy=False), WORLD, worker, ckpt)
    return results, ckpt


class UnionTrainer(Trainer):
    """1 rank, batch WORLD * BATCH: the union of the rays the ranks draw (rank r's generator: seed + r)."""

    def __init__(self, cfg, scene_data):
        super().__init__(cfg, scene_data)
        self.rank_generators = [torch.Generator().manual_seed(cfg.train.seed + r) for r in range(WORLD)]

    def sample_batch(self, n_rays):
        parts = []
        for g in self.rank_generators:
            self.generator = g
            parts.append(super().sample_batch(n_rays // WORLD))
        # per-ray tensors are concatenated; the scene background [3] is the same in every part
        return tuple(torch.cat(x) if x[0].dim() > 1 else x[0] for x in zip(*parts))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --------------------------------------------------------------------------- tests

def test_ranks_draw_different_rays(two_ranks):
    (r0, r1), _ = two_ranks
    assert not torch.equal(r0["rays_first"][0], r1["rays_first"][0])


def test_two_ranks_match_one_rank_with_twice_the_batch(two_ranks):
    (r0, r1), _ = two_ranks
    for k in r0["exact"]:
        assert torch.equal(r0["exact"][k], r1["exact"][k]), k  # ranks agree bit for bit
    cfg = tiny_config(occupancy=False)
    cfg.train = dataclasses.replace(cfg.train, batch_rays=WORLD * BATCH)
    ref = UnionTrainer(cfg, scene())
    start = params(ref)
    ref.train(steps=EXACT_STEPS)
    got = params(ref)
    moved = 0.0
    for k, v in got.items():
        torch.testing.assert_close(r0["exact"][k], v, rtol=0, atol=1e-5, msg=k)
        moved = max(moved, float((v - start[k]).abs().max()))
    assert moved > 0.05  # the comparison is not vacuous: Adam moved the parameters


def test_occupancy_identical_across_ranks(two_ranks):
    (r0, r1), _ = two_ranks
    assert r0["steps"] == r1["steps"] == OCC_STEPS
    assert r0["occ"]["n_updates"] == OCC_STEPS // 2  # updates at 0, 2, ..., 8: warm-up and subset ones
    for k in ("density", "threshold", "bitfield"):
        assert torch.equal(r0["occ"][k], r1["occ"][k]), k
    for k in r0["occ_params"]:
        assert torch.equal(r0["occ_params"][k], r1["occ_params"][k]), k
    seen = r0["occ"]["density"] >= 0
    assert seen.any() and (r0["occ"]["density"][seen] > 0).any()


def test_occupancy_hook_is_a_no_op_when_ranks_agree(two_ranks):
    """The hook rebuilds threshold and bitfield exactly as OccupancyGrid.update built them (warm-up,
    later and tightening updates), so on agreeing ranks it changes nothing."""
    (r0, r1), _ = two_ranks
    steps = [c[0] for c in r0["hook_calls"]]
    assert steps == list(range(0, OCC_STEPS, 2))
    assert r0["tightened"] and r1["tightened"]  # tighten() ran at step 4 (a young field: it may keep the box)
    for r in (r0, r1):
        for step, before, after in r["hook_calls"]:
            for k in ("density", "threshold", "bitfield"):
                assert torch.equal(before[k], after[k]), (r["rank"], step, k)


def test_occupancy_hook_max_reduces_and_rebuilds(two_ranks):
    (r0, r1), _ = two_ranks
    assert r0["reconciled_ok"] and r1["reconciled_ok"]
    for k in ("density", "threshold", "bitfield"):
        assert torch.equal(r0["reconciled"][k], r1["reconciled"][k]), k
    # threshold and bitfield are rebuilt from the reduced density as OccupancyGrid.update does
    from gridnerf.ops import build_bitfield

    d = r0["reconciled"]["density"]
    mean = d.clamp(min=0.0).sum() / (d >= 0).sum().clamp(min=1)
    cfg = tiny_config(occupancy=True)
    est = Trainer(cfg, scene()).estimator
    thr = torch.clamp(mean, max=density_threshold(est.tau, est.step)).reshape(1)
    assert torch.equal(r0["reconciled"]["threshold"], thr)
    assert torch.equal(r0["reconciled"]["bitfield"], build_bitfield(d, thr, est.n_levels))


def test_two_rank_checkpoint_resumes_on_one_rank(two_ranks):
    (r0, _), ckpt = two_ranks
    state = load_checkpoint(ckpt)
    assert state["global_step"] == OCC_STEPS
    cfg = tiny_config(occupancy=True)
    tr = Trainer(cfg, scene())
    restore_trainer(tr, state, ckpt, rng=True)
    for k, v in params(tr).items():
        assert torch.equal(v, r0["occ_params"][k]), k
    for k in ("density", "threshold", "bitfield"):
        assert torch.equal(getattr(tr.estimator, k), r0["occ"][k]), k
    # rank 0's ray generator is the one stored: the 1-rank continuation draws rank 0's next rays
    tr.train(steps=OCC_STEPS + 3)
    assert tr.global_step == OCC_STEPS + 3
    assert all(torch.isfinite(v).all() for v in params(tr).values())


def test_resume_on_two_ranks_from_rank_0_state(two_ranks):
    """Rank 0 alone restored the checkpoint; train() broadcast its whole state, rank 1 reseeded its rays."""
    (r0, r1), _ = two_ranks
    for k in r0["resumed"]:
        assert torch.equal(r0["resumed"][k], r1["resumed"][k]), k
    for k in ("density", "threshold", "bitfield"):
        assert torch.equal(r0["resumed_occ"][k], r1["resumed_occ"][k]), k
    assert not torch.equal(r0["resumed_generator"], r1["resumed_generator"])
    assert not torch.equal(r0["resumed"]["grid"], r0["occ_params"]["grid"])  # it trained on


def test_cli_resume_on_2_ranks(tmp_path):
    from helpers import gridnerf

    run = tmp_path / "run"
    # tiny preset, smaller; coarse-to-fine (8 -> 12 at step 2), so the resumed grid outgrew a fresh one
    common = ["--config", "tiny", "--no-progress", "--device", "cpu", "--out", str(run),
              "--set", "scene.resolution=16", "--set", "scene.n_train=4", "--set", "scene.n_test=1",
              "--set", "field.resolution=12", "--set", "field.initial_resolution=8",
              "--set", "field.upsample_steps=[2]", "--set", "occupancy.update_every=2",
              "--set", "occupancy.warmup_steps=4", "--set", "train.batch_rays=128", "--set", "train.steps=8"]

    rc, out, err = gridnerf("train", *common, "--stop-at", "4")
    assert rc == 0, err
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 4
    rc, out, err = gridnerf("train", *common, "--resume", "--nproc", "2")
    assert rc == 0, err
    assert "Traceback" not in err
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 8
    assert json.loads((run / "metrics.json").read_text())["steps"] == 8
    log = (run / "train.log").read_text()
    assert log.count("resume at step 4") == 1  # rank 0 alone writes the log
