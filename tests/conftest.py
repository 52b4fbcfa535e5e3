"""Shared fixtures: the Warp devices to test on, and seeded generators."""
import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
LEGO = Path(os.environ.get("GRIDNERF_LEGO", REPO.parent / "shared" / "data" / "lego_400"))


def torch_devices():
    """Every device the same kernel test runs on: cpu always, cuda when present."""
    devs = ["cpu"]
    if torch.cuda.is_available():
        devs.append("cuda")
    return devs


def pytest_addoption(parser):
    parser.addoption("--stress-long", action="store_true", default=False, help="run long stress variants")


@pytest.fixture(params=torch_devices())
def device(request):
    dev = request.param
    if dev == "cpu":
        import warp as wp

        wp.init()
        if "cpu" not in [str(d) for d in wp.get_devices()]:
            pytest.skip("this Warp build has no CPU device")
    return torch.device(dev)


@pytest.fixture
def lego_path():
    if not (LEGO / "transforms_train.json").exists():
        pytest.skip(f"lego_400 not found at {LEGO}")
    return LEGO
