"""The synthetic generators of bsm_ml.testing keep their contracts (module docstring there)."""

import numpy as np
import pytest

from bsm_ml.catalog import MCAL_TYPES
from bsm_ml.surrogate.features import psf_frame
from bsm_ml.testing import (
    SIGMA_E,
    boost_catalogue,
    expected_response,
    observed_catalogue,
    synthetic_catalogue,
)


def test_b_true_nulls_the_psf_part():
    """The generator's contract: the mean residual along the PSF direction after correcting
    with b_true is zero within its error, the removed signal is large, and what is left is
    shear plus 0.26 shape noise."""
    cat, b = boost_catalogue(np.random.default_rng(1), 50_000, shear_sigma=0.03)
    par, _, s = psf_frame(cat["chi1"], cat["chi2"], cat["psm11"], cat["psm22"], cat["p1"],
                          cat["p2"])
    r = par - b * s
    assert abs(r.mean()) < 4 * r.std() / np.sqrt(len(r))
    # The correction removes a signal that is many sigma on the whole sample.
    assert (b * s).mean() > 20 * r.std() / np.sqrt(len(r))
    g_par, _, _ = psf_frame(cat["true_g1"], cat["true_g2"], 0, 0, cat["p1"], cat["p2"])
    # residual minus shear is pure shape noise: rms 0.26
    assert abs(np.std(r - g_par) - SIGMA_E) < 0.005


def test_synthetic_catalogue_response_and_psf_term():
    """The calibration catalogue's response is response (1 - shape_sigma^2) (Gaussian chi_int,
    per-galaxy R_i = response (1 - |chi_int|^2 / 2)): measured by finite differences of the
    1p / 1m rows, within 4 sigma. Without per-exposure noise, the PSF-sign pair differs by
    exactly 2 b_true P^sm p (the matched variants share everything else)."""
    n_fields, n_gal = 10, 400
    cat = synthetic_catalogue(np.random.default_rng(3), n_fields, n_gal, b_true=1.3,
                              flag_fraction=0, shear=(0.0, 0.0), mcal_sigma=0.0,
                              variant_sigma=0.0, variants=("psf_sign",))
    assert set(cat["mcal_type"]) == set(MCAL_TYPES)
    shape = (n_fields, 2, len(MCAL_TYPES), n_gal)          # field, psf sign, mcal type, galaxy
    chi1 = cat["chi1"].to_numpy().reshape(shape)
    r = (chi1[:, :, 1] - chi1[:, :, 2]) / 0.02              # 1p - 1m
    assert abs(r.mean() - expected_response()) < 4 * r.std() / np.sqrt(r.size / 2)
    term = (cat["psm11"] * cat["p1"]).to_numpy().reshape(shape)
    assert np.all(cat["psf_sign"].to_numpy().reshape(shape)[:, 0] == 1)
    np.testing.assert_allclose(chi1[:, 0] - chi1[:, 1], 2 * 1.3 * term[:, 0], atol=1e-12)


def test_observed_catalogue_is_data_with_its_mismatch():
    """No truth left; five mcal types; the detector term is c along the PSF (in the noshear
    rows chi_par - b_true s averages to c within 4 sigma); an extra b(size) changes chi by
    extra(r) s."""
    rng = np.random.default_rng(4)
    cat = observed_catalogue(rng, 20_000, c_detector=0.02, flagged_fraction=0)
    assert "true_g1" not in cat and "chi_round1" not in cat
    assert set(cat["mcal_type"]) == set(MCAL_TYPES)
    ref, _ = boost_catalogue(np.random.default_rng(4), 20_000, flagged_fraction=0)
    ns = cat[cat["mcal_type"] == "noshear"]
    par, _, _ = psf_frame(ns["chi1"], ns["chi2"], ns["psm11"], ns["psm22"], ns["p1"], ns["p2"])
    par0, _, _ = psf_frame(ref["chi1"], ref["chi2"], ref["psm11"], ref["psm22"], ref["p1"],
                           ref["p2"])
    np.testing.assert_allclose(par - par0, 0.02, atol=1e-12)
    extra = observed_catalogue(np.random.default_rng(4), 20_000, extra_b=lambda r: 0.5 * r,
                               flagged_fraction=0)
    ns = extra[extra["mcal_type"] == "noshear"]
    par1, _, s1 = psf_frame(ns["chi1"], ns["chi2"], ns["psm11"], ns["psm22"], ns["p1"],
                            ns["p2"])
    np.testing.assert_allclose(par1 - par0, 0.5 * ref["r_half_arcsec"] * s1, atol=1e-12)


def test_r_half_range_and_bad_variants():
    cat, _ = boost_catalogue(np.random.default_rng(5), 5000, r_half_range=(0.1, 0.7))
    assert cat["r_half_arcsec"].between(0.1, 0.7).all()
    assert cat["r_half_arcsec"].quantile(0.9) > 0.6
    with pytest.raises(ValueError, match="unknown variants"):
        synthetic_catalogue(np.random.default_rng(6), variants=("shear",))
