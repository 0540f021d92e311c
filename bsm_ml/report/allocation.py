"""Residual additive bias with a fixed baseline b_sm against the shape-measurement allocation.

For every point of the experiments given (their ``NAME.json`` tables, e.g. ``docs/figures/NAME/NAME.json``), the PSF-induced
c_psf (half the +eps / -eps difference) and the total c1, c2 left by the fixed baseline boost
("bbase", experiment.py), judged against |c| < 5.2e-5 (docs/method.md 9) at two sigma:
"exceeded" if |c| - 2 sigma > limit, "met" if |c| + 2 sigma < limit, else "not resolved"
(the error is too large to tell).

    python -m bsm_ml.cli.allocation docs/figures/noise_factor/noise_factor.json ... > table.md
"""

from __future__ import annotations

from bsm_ml.report.plots import C_REQUIREMENT

__all__ = ["verdict", "allocation_rows", "markdown"]


def verdict(value: float, error: float, limit: float = C_REQUIREMENT) -> str:
    """'exceeded', 'met' or 'not resolved' for |value| against ``limit`` at two sigma."""
    if not (value == value and error == error):  # NaN: no estimate
        return "n/a"
    if abs(value) - 2 * error > limit:
        return "exceeded"
    if abs(value) + 2 * error < limit:
        return "met"
    return "not resolved"


def allocation_rows(results: dict, estimates=("c_psf1", "c_psf2", "c1", "c2")) -> list[dict]:
    """One row per scan point of an experiment's JSON, with the bbase estimates and verdicts."""
    rows = []
    for r in results["results"]:
        row = {"experiment": results["experiment"], "point": r["label"]}
        for est in estimates:
            v, e = r.get(f"bbase_{est}"), r.get(f"bbase_{est}_err")
            v = float("nan") if v is None else v
            e = float("nan") if e is None else e
            row[est], row[est + "_err"], row[est + "_verdict"] = v, e, verdict(v, e)
        rows.append(row)
    return rows


def markdown(rows, estimates=("c_psf1", "c1")) -> str:
    head = "| experiment | point | " + " | ".join(estimates) + " |"
    lines = [head, "|" + "---|" * (2 + len(estimates))]
    for r in rows:
        cells = [f"{r[e]:.1e} +- {r[e + '_err']:.1e} ({r[e + '_verdict']})" for e in estimates]
        lines.append(f"| {r['experiment']} | {r['point']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
