"""Stress tests (issue 6, numerical half): shared switches, hypothesis profile and the figures recorder.

- `@pytest.mark.stress_long` marks long variants: skipped unless pytest runs with --stress-long
  (the option is registered in tests/conftest.py).
- Hypothesis runs under the profile "gridnerf-stress" (derandomized, no deadline, so CI is reproducible):
  FUZZ_EXAMPLES examples per property in CI, FUZZ_EXAMPLES_LONG with --stress-long. Tests take it with
  `@settings(settings.get_profile("gridnerf-stress"))` (registered here, before test modules are imported).
- The `record` fixture notes figures of a case (max error against the reference, examples tried,
  non-finite values seen) in `config.stress_records`; benchmarks/stability_report.py prints them as the
  table of docs/stability.md. Tests never write files.
"""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, settings

FUZZ_EXAMPLES = 20
FUZZ_EXAMPLES_LONG = 400


def pytest_configure(config):
    config.addinivalue_line("markers", "stress_long: long stress variant, run only with --stress-long")
    long = bool(config.getoption("--stress-long", default=False))
    settings.register_profile(
        "gridnerf-stress",
        max_examples=FUZZ_EXAMPLES_LONG if long else FUZZ_EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        print_blob=True,
        # `device` is a stateless function-scoped fixture; the render cases are slow by nature.
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                               HealthCheck.data_too_large],
    )
    if not hasattr(config, "stress_records"):
        config.stress_records = {}


def pytest_collection_modifyitems(config, items):
    if config.getoption("--stress-long", default=False):
        return
    skip = pytest.mark.skip(reason="long stress variant: run with --stress-long")
    for item in items:
        if "stress_long" in item.keywords:
            item.add_marker(skip)


class Recorder:
    """Figures of one test (all its parametrisations on one device are merged by the report)."""

    def __init__(self, store: dict, key: str):
        self.entry = store.setdefault(key, {"err": 0.0, "exact": 0.0, "grad": 0.0, "examples": 0, "nonfinite": 0, "checks": 0})

    def error(self, value, kind: str = "err") -> None:
        """Note an observed error, keeping the maximum: kind "err" = accelerated vs its PyTorch twin / the
        dense reference, "exact" = against a float64 oracle (closed form, per-ray float64), "grad" = gradient
        against a float64 oracle (autograd of a float64 oracle, or central finite differences), relative to
        1 + the largest oracle gradient."""
        if isinstance(value, torch.Tensor):
            v = float(value.detach().abs().max()) if value.numel() else 0.0
        else:
            v = abs(float(value))
        if math.isnan(v):
            v = math.inf
        self.entry[kind] = max(self.entry[kind], v)

    def tensors(self, *ts) -> None:
        """Count the non-finite entries of output tensors (before the test asserts there are none)."""
        for t in ts:
            if isinstance(t, torch.Tensor) and t.is_floating_point():
                self.entry["nonfinite"] += int((~torch.isfinite(t.detach())).sum())
                self.entry["checks"] += t.numel()

    def example(self, n: int = 1) -> None:
        self.entry["examples"] += n


@pytest.fixture
def record(request) -> Recorder:
    dev = request.node.callspec.params.get("device", "cpu") if hasattr(request.node, "callspec") else "cpu"
    key = f"{request.node.module.__name__.rsplit('.', 1)[-1]}::{request.node.originalname}[{dev}]"
    return Recorder(request.config.stress_records, key)
