"""Feature table of the surrogate: PSF-frame rotation, s, the feature definitions, the guard."""

import galsim
import numpy as np
import pytest

from bsm_ml.calibrate import Selection
from bsm_ml.catalog import CatalogueError
from bsm_ml.measure.ksb import correct
from bsm_ml.surrogate.features import (
    FEATURE_SCHEMA,
    FEATURES,
    SAFE_FEATURES,
    check_features,
    feature_table,
    null_target,
    psf_frame,
    training_rows,
)
from bsm_ml.testing import boost_catalogue


def _rotate(v1, v2, angle2):
    """Rotate a spin-2 vector by -angle2 (= -2 phi) with an explicit rotation matrix."""
    c, s = np.cos(angle2), np.sin(angle2)
    return c * v1 + s * v2, -s * v1 + c * v2


def test_corrected_parallel_component_is_chi_par_minus_b_s():
    """chi_par - b s equals the PSF-frame parallel component of the diagonal correction
    chi_corr_a = chi_a - b psm_aa p_a (computed by measure.ksb.correct, rotated by
    atan2(p2, p1)), for unequal psm11, psm22 and any b; s = (psm11 p1^2 + psm22 p2^2)/|p|."""
    rng = np.random.default_rng(3)
    n = 1000
    chi1, chi2 = rng.normal(0, 0.3, (2, n))
    psm11, psm22 = rng.uniform(0.02, 0.2, (2, n))
    p1, p2 = rng.normal(0, 0.3, (2, n))
    b = rng.uniform(0, 2, n)
    chi_par, chi_perp, s = psf_frame(chi1, chi2, psm11, psm22, p1, p2)
    c1, c2 = correct(chi1, chi2, psm11, psm22, p1, p2, b)
    angle2 = np.arctan2(p2, p1)
    corr_par, corr_perp = _rotate(c1, c2, angle2)
    np.testing.assert_allclose(chi_par - b * s, corr_par, rtol=0, atol=1e-14)
    np.testing.assert_allclose(s, (psm11 * p1 ** 2 + psm22 * p2 ** 2) / np.hypot(p1, p2),
                               rtol=1e-13)
    # the perpendicular part of the correction is b (psm22 - psm11) p1 p2 / |p|
    np.testing.assert_allclose(chi_perp - corr_perp,
                               b * (psm22 - psm11) * p1 * p2 / np.hypot(p1, p2), atol=1e-14)
    assert np.all(s > 0)


def test_psf_frame_is_rotation_invariant_and_aligned():
    """Rotating galaxy and PSF together by any angle leaves (chi_par, chi_perp, s) unchanged
    (psm11 = psm22); a PSF along +1 gives chi_par = chi1, chi_perp = chi2, s = psm p1."""
    rng = np.random.default_rng(4)
    chi1, chi2, p1, p2 = rng.normal(0, 0.3, (4, 200))
    psm = rng.uniform(0.02, 0.2, 200)
    ref = psf_frame(chi1, chi2, psm, psm, p1, p2)
    for ang in (0.3, 1.1, 2.5):
        def r(a, b, ang=ang):
            return np.cos(ang) * a - np.sin(ang) * b, np.sin(ang) * a + np.cos(ang) * b
        out = psf_frame(*r(chi1, chi2), psm, psm, *r(p1, p2))
        for a, b in zip(out, ref):
            np.testing.assert_allclose(a, b, atol=1e-14)
    par, perp, s = psf_frame(chi1, chi2, psm, psm, np.abs(p1), 0 * p1)
    np.testing.assert_allclose(par, chi1)
    np.testing.assert_allclose(perp, chi2)
    np.testing.assert_allclose(s, psm * np.abs(p1))
    # no anisotropy: s = 0 (such rows are dropped from training)
    assert psf_frame(0.1, 0.2, 0.1, 0.1, 0.0, 0.0)[2] == 0.0


def test_feature_values_against_independent_definitions():
    cat, _ = boost_catalogue(np.random.default_rng(5), 2000)
    F = feature_table(cat, tuple(FEATURES))
    col = dict(zip(FEATURES, F.T))
    np.testing.assert_array_equal(col["mag_w"], cat["mag_w"])
    np.testing.assert_allclose(10 ** col["log10_snr"], cat["snr"], rtol=1e-12)
    np.testing.assert_allclose(col["T_ratio"], cat["T_pix2"] / cat["psf_T_pix2"])
    # |eps*| from the PSF polarisation: GalSim's distortion -> reduced shear conversion
    g = [galsim.Shear(e1=a, e2=b).g for a, b in zip(cat["psf_chi1"][:50], cat["psf_chi2"][:50])]
    np.testing.assert_allclose(col["psf_e"][:50], g, rtol=1e-12)
    par, perp = _rotate(cat["chi1"].to_numpy(), cat["chi2"].to_numpy(),
                        np.arctan2(cat["p2"], cat["p1"]).to_numpy())
    np.testing.assert_allclose(col["chi_par"], par, atol=1e-14)
    np.testing.assert_allclose(col["abs_chi_perp"], np.abs(perp), atol=1e-14)
    assert F.shape == (len(cat), len(FEATURES)) and F.dtype == np.float64


def test_schema_and_guard():
    assert FEATURE_SCHEMA["name"] == "bsm-features" and FEATURE_SCHEMA["version"] == 1
    assert "chi_par" in FEATURES and "chi_par" not in SAFE_FEATURES
    assert check_features(None, "data") == SAFE_FEATURES
    assert "chi_par" in check_features(None, "simulation")
    with pytest.raises(ValueError, match="chi_par.*mode='data'"):
        check_features(["mag_w", "chi_par"], "data")
    with pytest.raises(ValueError, match="unknown feature.*'size'"):
        check_features(["size"], "data")
    with pytest.raises(ValueError, match="mode"):
        check_features(None, "sim")


def test_training_rows_and_missing_columns():
    cat, _ = boost_catalogue(np.random.default_rng(6), 5000)
    cat.loc[cat.index[:100], "mcal_type"] = "1p"
    rows = training_rows(cat)
    m = cat["mag_w"]
    expect = (cat["mcal_type"] == "noshear") & (m > 20) & (m < 24.5) & (cat["snr"] > 10) \
        & (cat["flags"] == 0)
    np.testing.assert_array_equal(rows, expect.to_numpy())
    assert 0.5 * len(cat) < rows.sum() < len(cat) - 100
    with pytest.raises(ValueError, match="sharp selection"):
        training_rows(cat, Selection(mag_ramp=0.2))
    with pytest.raises(CatalogueError, match="psf_T_pix2"):
        feature_table(cat.drop(columns="psf_T_pix2"), ("T_ratio",))


def test_null_target_with_round_psf_truth():
    """With the round-PSF truth the target is the PSF-induced part b_true s (+ truth noise)."""
    cat, b = boost_catalogue(np.random.default_rng(7), 5000, truth_noise=0.0, flagged_fraction=0)
    t, s, has_truth = null_target(cat)
    assert has_truth
    np.testing.assert_allclose(t, b * s, atol=1e-12)
    t0, _, has0 = null_target(cat.drop(columns=["chi_round1", "chi_round2"]))
    assert not has0 and np.std(t0) > 0.2
    with pytest.raises(CatalogueError, match="chi_round2"):
        null_target(cat.drop(columns="chi_round2"))
