"""Why data-trained models must not see chi_par (docs/method.md 8): a model allowed to condition on
the galaxy's own chi_par, trained on data without truth, erases the shear; the safe model keeps
it.

Synthetic catalogue of 1.5e5 galaxies with a per-galaxy shear g (rms 0.05 per component, zero
mean, independent of every feature, response 1). The shear signal along the PSF direction is
measured by the regression of the corrected chi_par on g_par (the true shear rotated into the
PSF frame): slope = sum(r g_par) / sum(g_par^2), error = std(r) / sqrt(sum g_par^2) ~ 0.02.
In the strongly sheared sub-sample g_par > 0.05 the mean corrected chi_par must equal the mean
g_par for the safe model and vanish for the chi_par model.
"""

import numpy as np
import pytest

from bsm_ml.surrogate import GBTBoost
from bsm_ml.surrogate.base import ModelOutputError
from bsm_ml.surrogate.features import (
    SAFE_FEATURES,
    feature_table,
    null_target,
    psf_frame,
    training_rows,
)
from bsm_ml.testing import boost_catalogue


def shear_signal(model, cat):
    sub = cat[training_rows(cat)]
    t, s, _ = null_target(sub)
    # the trees' raw b: the chi_par model's b (tens) is refused by predict (next test)
    r = t - model.ensemble_.predict(feature_table(sub, model.features_)) * s
    g_par, _, _ = psf_frame(sub["true_g1"], sub["true_g2"], 0, 0, sub["p1"], sub["p2"])
    slope = np.sum(r * g_par) / np.sum(g_par ** 2)
    err = np.std(r - slope * g_par) / np.sqrt(np.sum(g_par ** 2))
    hi = g_par > 0.05
    return slope, err, r[hi].mean(), np.std(r[hi]) / np.sqrt(hi.sum()), g_par[hi].mean(), \
        np.std(r)


@pytest.mark.slow
def test_chi_par_feature_erases_shear_safe_model_keeps_it():
    cat, _ = boost_catalogue(np.random.default_rng(500), 150_000, shear_sigma=0.05)
    safe = GBTBoost(mode="data").fit_catalogue(cat)
    with pytest.warns(UserWarning, match="erase"):
        leaky = GBTBoost(mode="simulation", features=SAFE_FEATURES + ("chi_par",),
                         max_iter=60).fit_catalogue(cat)
    s_safe = shear_signal(safe, cat)
    s_leak = shear_signal(leaky, cat)
    print("safe: slope %.3f +- %.3f, <r>(g_par>0.05) %.4f +- %.4f (<g_par> %.4f), rms r %.3f"
          % s_safe)
    print("chi_par model: slope %.3f +- %.3f, <r>(g_par>0.05) %.4f +- %.4f (<g_par> %.4f), "
          "rms r %.3f" % s_leak)
    slope, err, mean_hi, err_hi, g_hi, rms = s_safe
    assert abs(slope - 1.0) < 4 * err
    assert abs(mean_hi - g_hi) < 4 * err_hi
    slope, err, mean_hi, err_hi, g_hi, rms = s_leak
    assert slope < 0.2 and abs(mean_hi) < 0.2 * g_hi   # the shear is (nearly) gone
    assert rms < 0.5 * s_safe[-1]                       # and so is the shape noise
    # such a b is far outside the sane range: predict refuses it
    with pytest.raises(ModelOutputError, match="sane range"):
        leaky.predict(cat)
