"""Shared fixtures: the Warp devices to test on, seeded generators, and one-thread modules (take them with
`pytestmark = pytest.mark.usefixtures("one_torch_thread")`, or "one_cli_thread" for in-process CLI runs)."""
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


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for the module: as fast for small tensors, far faster on a busy 2-core host."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def one_cli_thread():
    """GRIDNERF_THREADS=1 for the module (main() sets torch's thread count from it on every call); the
    thread count and the variable are restored afterwards."""
    old, old_env = torch.get_num_threads(), os.environ.get("GRIDNERF_THREADS")
    os.environ["GRIDNERF_THREADS"] = "1"
    yield
    torch.set_num_threads(old)
    if old_env is None:
        os.environ.pop("GRIDNERF_THREADS", None)
    else:
        os.environ["GRIDNERF_THREADS"] = old_env
