"""The field jackknife of the varying-PSF experiment (training.diagnostics.varying_psf)."""

import numpy as np
import pandas as pd
import pytest

from training.diagnostics.varying_psf import jackknife_errors


def test_jackknife_error_of_a_mean_is_the_standard_error():
    """For the mean over fields the delete-one jackknife variance is exactly s^2 / N (s the
    sample standard deviation of the field values); rows of one field leave together."""
    rng = np.random.default_rng(2)
    values = rng.normal(size=12)
    cat = pd.DataFrame({"field_id": np.repeat([f"f{i}" for i in range(12)], 3),
                        "v": np.repeat(values, 3)})
    err = jackknife_errors(cat, lambda c: {"mean": np.array([c["v"].mean()])})
    assert err["mean"][0] == pytest.approx(values.std(ddof=1) / np.sqrt(12), rel=1e-12)
    few = jackknife_errors(cat[cat.field_id.isin(["f0", "f1"])],
                           lambda c: {"mean": np.array([c["v"].mean()])})
    assert np.isnan(few["mean"][0])                 # fewer than 3 fields: undefined
