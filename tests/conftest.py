"""Settings shared by the whole test suite.

The default suite (``python -m pytest``, which deselects ``-m slow``) must stay under 5 minutes
of wall time on 2 cores, so every test outside ``slow`` should take a few seconds at most. The
summary at the end of a run lists the unmarked tests that took longer than ``BUDGET_S`` (a
report, not a failure: timings on a shared machine vary with its load).
"""

#: Seconds a test not marked ``slow`` may take (call phase plus its fixtures' set-up).
BUDGET_S = 5.0

_durations: dict[str, float] = {}


def pytest_runtest_logreport(report):
    # A hook of the main process, also under pytest-xdist (the workers send their reports).
    if report.when in ("setup", "call") and "slow" not in report.keywords:
        _durations[report.nodeid] = _durations.get(report.nodeid, 0.0) + report.duration


def pytest_terminal_summary(terminalreporter):
    over = sorted(((t, n) for n, t in _durations.items() if t > BUDGET_S), reverse=True)
    if over:
        terminalreporter.section(f"tests over the {BUDGET_S:.0f} s budget (not marked slow)")
        for seconds, nodeid in over:
            terminalreporter.write_line(f"{seconds:7.1f} s  {nodeid}")
