"""Settings shared by the whole test suite.

The default suite (``python -m pytest``, which deselects ``-m slow``) must stay under 5 minutes
of wall time on 2 cores, so every test outside ``slow`` should take a few seconds at most. The
summary at the end of a run lists the unmarked tests that took longer than ``BUDGET_S`` of wall
time, with their CPU time (which a loaded machine does not inflate; work done in subprocesses,
such as Dask workers, is not in it). It is a report, not a failure.
"""

import os
import time

import pytest

# One thread per test process: pytest-xdist already runs one process per core, and OpenMP /
# BLAS threads on top of that oversubscribe the machine (on 2 busy cores scikit-learn's tree
# prediction in tests/test_shipped_models.py took 27.5 s with the default threads, 0.9 s with
# one). Set before the tests import numpy, scikit-learn or torch; an explicit setting wins.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

#: Seconds of wall time a test not marked ``slow`` may take (set-up and call).
BUDGET_S = 5.0

_wall: dict[str, float] = {}
_cpu: dict[str, float] = {}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    start = time.process_time()
    yield
    item.user_properties.append(("cpu_s", time.process_time() - start))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    start = time.process_time()
    yield
    item.user_properties.append(("cpu_s", time.process_time() - start))


def pytest_runtest_logreport(report):
    # A hook of the main process, also under pytest-xdist (the workers send their reports).
    if report.when in ("setup", "call") and "slow" not in report.keywords:
        _wall[report.nodeid] = _wall.get(report.nodeid, 0.0) + report.duration
        _cpu[report.nodeid] = sum(v for k, v in report.user_properties if k == "cpu_s")


def pytest_terminal_summary(terminalreporter):
    over = sorted(((t, n) for n, t in _wall.items() if t > BUDGET_S), reverse=True)
    if over:
        terminalreporter.section(f"tests over the {BUDGET_S:.0f} s budget (not marked slow)")
        for seconds, nodeid in over:
            terminalreporter.write_line(f"{seconds:7.1f} s wall {_cpu.get(nodeid, 0):7.1f} s CPU"
                                        f"  {nodeid}")
    if _cpu:
        terminalreporter.write_line(f"CPU time of the tests in their processes: "
                                    f"{sum(_cpu.values()):.0f} s")
