"""Gather the figures of docs/stability.md: run tests/stress (the same cases CI runs) and print the table.

    python benchmarks/stability_report.py [--stress-long] [extra pytest args]

Each test notes its figures through the `record` fixture (tests/stress/conftest.py): max error against the
PyTorch twin / dense reference, against a float64 oracle, of gradients against a float64 oracle or finite
differences, examples / rays tried, and non-finite output values seen. This script only prints (markdown);
pasting into docs/stability.md is a human's step.
"""
from __future__ import annotations

import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


class Collector:
    def __init__(self):
        self.outcomes = defaultdict(lambda: defaultdict(int))
        self.records = {}
        self.durations = defaultdict(float)

    @staticmethod
    def key(nodeid: str) -> str:
        path, _, name = nodeid.partition("::")
        base, _, params = name.partition("[")
        dev = "cuda" if "cuda" in params else "cpu"
        return f"{Path(path).stem}::{base}[{dev}]"

    def pytest_runtest_logreport(self, report):
        k = self.key(report.nodeid)
        self.durations[k] += report.duration
        if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
            outcome = "xfailed" if hasattr(report, "wasxfail") else report.outcome
            self.outcomes[k][outcome] += 1

    def pytest_sessionfinish(self, session):
        self.records = dict(getattr(session.config, "stress_records", {}))


def fmt(v: float) -> str:
    return "0" if v == 0 else f"{v:.1e}"


def main(argv: list[str]) -> int:
    col = Collector()
    t0 = time.time()
    rc = pytest.main([str(REPO / "tests" / "stress"), "-q", "-p", "no:cacheprovider", *argv], plugins=[col])
    wall = time.time() - t0
    print()
    print("| case | runs (pass/xfail/fail/skip) | examples | max err vs twin/ref | max err vs float64 "
          "| max grad err | values checked | non-finite |")
    print("|---|---|---|---|---|---|---|---|")
    tot = defaultdict(int)
    for k in sorted(col.outcomes):
        o = col.outcomes[k]
        r = col.records.get(k, {"err": 0.0, "exact": 0.0, "grad": 0.0, "examples": 0, "nonfinite": 0, "checks": 0})
        for name in ("passed", "xfailed", "failed", "skipped"):
            tot[name] += o.get(name, 0)
        tot["examples"] += r["examples"]
        tot["checks"] += r["checks"]
        tot["nonfinite"] += r["nonfinite"]
        print(f"| {k} | {o.get('passed', 0)}/{o.get('xfailed', 0)}/{o.get('failed', 0)}/{o.get('skipped', 0)} "
              f"| {r['examples']} | {fmt(r['err'])} | {fmt(r['exact'])} | {fmt(r['grad'])} | {r['checks']} "
              f"| {r['nonfinite']} |")
    print()
    print(f"totals: {tot['passed']} passed, {tot['xfailed']} xfailed, {tot['failed']} failed, {tot['skipped']} "
          f"skipped; {tot['examples']} examples/rays; {tot['checks']} output values checked, "
          f"{tot['nonfinite']} non-finite; wall {wall:.0f} s")
    return int(rc)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
