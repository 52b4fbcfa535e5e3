"""Checkpoints: atomic writes, weights_only loading, one-line errors, and exact continuation."""
from __future__ import annotations

import os
import pickle

import pytest
import torch

from gridnerf.files import atomic_write, atomic_write_bytes
from gridnerf.checkpoint import (checkpoint_config, load_checkpoint,
                                 restore_trainer, save_checkpoint)
from gridnerf.configfile import resolve_config
from gridnerf.errors import CheckpointError

SMALL = ["scene.resolution=16", "scene.n_train=4", "scene.n_test=1", "train.batch_rays=256",
         "field.resolution=8", "occupancy.resolution=8", "occupancy.update_every=2", "occupancy.warmup_steps=2",
         "occupancy.max_samples=1024", "render.step_divisions=32", "train.steps=8"]


def small_cfg(*extra):
    return resolve_config("tiny", SMALL + list(extra))


@pytest.fixture(scope="module")
def scene():
    from gridnerf.train import scene_from_config

    cfg = small_cfg()
    return scene_from_config(cfg, torch.device("cpu"))


def trainer(cfg, scene):
    from gridnerf.train import Trainer

    return Trainer(cfg, scene=scene)


def field_tensors(tr):
    return {k: v.detach().clone() for k, v in tr.field.state_dict().items()}


# --------------------------------------------------------------------------- atomic files

def test_atomic_write_keeps_old_file_on_crash(tmp_path):
    path = tmp_path / "ckpt.pt"
    atomic_write_bytes(path, b"old contents")

    def crash(f):
        f.write(b"half of the new")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        atomic_write(path, crash)
    assert path.read_bytes() == b"old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]  # no temporary left


def test_save_is_atomic_when_torch_save_fails(tmp_path, scene, monkeypatch):
    tr = trainer(small_cfg(), scene)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(tr, path)
    before = path.read_bytes()

    def broken_save(obj, f, *a, **k):
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tr, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]


# --------------------------------------------------------------------------- round trips

def test_round_trip_restores_everything(tmp_path, scene):
    cfg = small_cfg()
    a = trainer(cfg, scene)
    a.train(steps=3)
    save_checkpoint(a, tmp_path / "c.pt")
    state = load_checkpoint(tmp_path / "c.pt")
    assert state["global_step"] == 3 and checkpoint_config(state, tmp_path / "c.pt") == cfg
    b = trainer(cfg, scene)
    restore_trainer(b, state, tmp_path / "c.pt")
    assert b.global_step == 3 and b.train_seconds == pytest.approx(a.train_seconds)
    for k, v in field_tensors(a).items():
        assert torch.equal(v, b.field.state_dict()[k]), k
    sa, sb = a.optimizer.state_dict(), b.optimizer.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    for i in sa["state"]:
        for k in sa["state"][i]:
            assert torch.equal(torch.as_tensor(sa["state"][i][k]), torch.as_tensor(sb["state"][i][k]))
    assert torch.equal(a.generator.get_state(), b.generator.get_state())
    # the next batch of rays is the same
    oa, da, ta, _ = a.sample_batch(16)
    ob, db, tb, _ = b.sample_batch(16)
    assert torch.equal(oa, ob) and torch.equal(da, db) and torch.equal(ta, tb)
    if a.estimator is not None:
        for k, v in a.estimator.state_dict().items():
            assert torch.equal(v, b.estimator.state_dict()[k]), k


def test_resume_matches_uninterrupted_run(tmp_path, scene):
    cfg = small_cfg()
    straight = trainer(cfg, scene)
    straight.train(steps=8)
    first = trainer(cfg, scene)
    first.train(steps=4)
    save_checkpoint(first, tmp_path / "c.pt")
    del first
    second = trainer(cfg, scene)
    restore_trainer(second, load_checkpoint(tmp_path / "c.pt"), tmp_path / "c.pt")
    second.train(steps=8)
    assert second.global_step == 8
    for k, v in field_tensors(straight).items():
        torch.testing.assert_close(second.field.state_dict()[k], v, rtol=1e-5, atol=1e-6, msg=k)


def test_coarse_to_fine_grid_is_resized(tmp_path, scene):
    cfg = small_cfg("field.initial_resolution=4", "field.upsample_steps=[2]")
    a = trainer(cfg, scene)
    a.train(steps=3)
    assert a.field.resolution == (8, 8, 8)
    save_checkpoint(a, tmp_path / "c.pt")
    b = trainer(cfg, scene)
    assert b.field.resolution == (4, 4, 4)
    restore_trainer(b, load_checkpoint(tmp_path / "c.pt"), tmp_path / "c.pt")
    assert b.field.resolution == (8, 8, 8)
    assert b.optimizer.param_groups[0]["params"][0] is b.field.grid
    assert torch.equal(b.field.grid, a.field.grid)
    a.train(steps=5)
    b.train(steps=5)  # the optimizer moves the new grid, from the same moments
    torch.testing.assert_close(b.field.grid, a.field.grid, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- bad files

def test_missing_and_empty(tmp_path):
    with pytest.raises(CheckpointError, match=r"nope\.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"empty\.pt: empty checkpoint file"):
        load_checkpoint(tmp_path / "empty.pt")


@pytest.fixture(scope="module")
def good_bytes(tmp_path_factory, scene):
    path = tmp_path_factory.mktemp("ck") / "good.pt"
    save_checkpoint(trainer(small_cfg(), scene), path)
    return path.read_bytes()


@pytest.mark.parametrize("cut", [0.5, 0.9, 0.999])
def test_truncated(tmp_path, good_bytes, cut):
    path = tmp_path / "trunc.pt"
    path.write_bytes(good_bytes[: int(len(good_bytes) * cut)])
    with pytest.raises(CheckpointError, match=r"trunc\.pt: ") as e:
        load_checkpoint(path)
    assert "\n" not in str(e.value)


def test_garbage(tmp_path):
    path = tmp_path / "junk.pt"
    path.write_bytes(os.urandom(4096))
    with pytest.raises(CheckpointError, match=r"junk\.pt: ") as e:
        load_checkpoint(path)
    assert "\n" not in str(e.value)


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_code_in_pickle_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.pt"
    torch.save({"format": "gridnerf-checkpoint", "x": _Evil()}, path)
    with pytest.raises(CheckpointError, match=r"evil\.pt: refused"):
        load_checkpoint(path)
    assert not (tmp_path / "PWNED").exists()
    with open(tmp_path / "plain.pkl", "wb") as f:
        pickle.dump(_Evil(), f)
    with pytest.raises(CheckpointError, match=r"plain\.pkl: "):
        load_checkpoint(tmp_path / "plain.pkl")
    assert not (tmp_path / "PWNED").exists()


def test_foreign_and_incomplete(tmp_path, good_bytes):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match=r"foreign\.pt: not a gridnerf checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    with pytest.raises(CheckpointError, match=r"tensor\.pt: not a gridnerf checkpoint"):
        load_checkpoint(tmp_path / "tensor.pt")
    (tmp_path / "good.pt").write_bytes(good_bytes)
    state = load_checkpoint(tmp_path / "good.pt")
    state.pop("optimizer")
    torch.save(state, tmp_path / "partial.pt")
    with pytest.raises(CheckpointError, match=r"partial\.pt: checkpoint lacks optimizer"):
        load_checkpoint(tmp_path / "partial.pt")
    state = load_checkpoint(tmp_path / "good.pt")
    state["version"] = 99
    torch.save(state, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match=r"future\.pt: checkpoint version 99"):
        load_checkpoint(tmp_path / "future.pt")


def test_checkpoint_of_another_architecture(tmp_path, scene, good_bytes):
    (tmp_path / "good.pt").write_bytes(good_bytes)
    other = trainer(small_cfg("field.feat_dim=4"), scene)
    with pytest.raises(CheckpointError, match=r"good\.pt: does not fit this config"):
        restore_trainer(other, load_checkpoint(tmp_path / "good.pt"), tmp_path / "good.pt")
