"""Verdicts of the residual additive bias against the 5.2e-5 allocation."""

import math

from bsm_ml.report.allocation import allocation_rows, markdown, verdict


def test_verdict_at_two_sigma():
    assert verdict(2e-4, 3e-5) == "exceeded"      # 2e-4 - 6e-5 > 5.2e-5
    assert verdict(-2e-4, 3e-5) == "exceeded"
    assert verdict(1e-5, 1e-5) == "met"           # 1e-5 + 2e-5 < 5.2e-5
    assert verdict(1e-5, 3e-5) == "not resolved"  # 1e-5 + 6e-5 > 5.2e-5
    assert verdict(math.nan, 1e-5) == "n/a"


def test_rows_and_markdown_from_an_experiment_json():
    results = {"experiment": "noise_factor", "results": [
        {"label": "noise_factor=1.0", "bbase_c_psf1": 3e-4, "bbase_c_psf1_err": 1e-5,
         "bbase_c1": 1e-6, "bbase_c1_err": 1e-6, "bbase_c2": None}]}
    rows = allocation_rows(results)
    assert rows[0]["c_psf1_verdict"] == "exceeded" and rows[0]["c1_verdict"] == "met"
    assert rows[0]["c2_verdict"] == "n/a" and rows[0]["c_psf2_verdict"] == "n/a"
    assert "noise_factor=1.0" in markdown(rows) and "(exceeded)" in markdown(rows)
