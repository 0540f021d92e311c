"""m and c from matched variants, with bootstrap errors over fields (docs/method.md 5, 6)."""

import numpy as np
import pandas as pd
import pytest

from bsm_ml.calibrate import Selection, bias, select
from bsm_ml.catalog import CatalogueError
from bsm_ml.testing import expected_response, synthetic_catalogue

M_TRUE, C_TRUE, B_TRUE = 0.01, (2e-4, -1.5e-4), 1.3

SHEAR_LAYOUTS = {
    "g1": (0.01, 0.0),
    "both": (0.01, -0.01),
    "alternate": np.array([[0.01, 0.0], [0.0, 0.01]] * 15),
}


@pytest.mark.parametrize("layout", SHEAR_LAYOUTS)
def test_m_and_c_recovered_from_matched_variants(layout):
    rng = np.random.default_rng(10)
    cat = synthetic_catalogue(rng, 30, 300, m_true=M_TRUE, c_true=C_TRUE, b_true=B_TRUE,
                              shear=SHEAR_LAYOUTS[layout])
    r = bias(cat, b=B_TRUE, n_boot=300, rng=rng)
    comps = (1,) if layout == "g1" else (1, 2)
    for a in comps:
        m, err = getattr(r, f"m{a}"), getattr(r, f"m{a}_err")
        assert abs(m - M_TRUE) < 3 * err and err < 5e-3, (a, m, err)
    if layout == "g1":
        assert np.isnan(r.m2) and r.m == r.m1
    for a in (1, 2):
        c, err = getattr(r, f"c{a}"), getattr(r, f"c{a}_err")
        assert abs(c - C_TRUE[a - 1]) < 3 * err and err < 1e-3, (a, c, err)
        c_psf, err = getattr(r, f"c_psf{a}"), getattr(r, f"c_psf{a}_err")
        assert abs(c_psf) < 3 * err, (a, c_psf, err)       # exact boost: no PSF leakage
    assert r.N == int((select(cat) & (cat.mcal_type == "noshear")).sum())
    assert r.n_fields == 30 and r.n_exposures == 240


def test_rounding_residue_of_a_45_degree_shear_is_no_g1():
    """g = 0.01 (cos 90 deg, sin 90 deg) has g1 = 6e-19: those fields carry no g1 signal and
    must not enter m1 (they did, and inflated sigma_m1 by sqrt(2) on the round-Airy grid)."""
    exact = SHEAR_LAYOUTS["alternate"]
    residue = exact.copy()
    residue[1::2, 0] = 0.01 * np.cos(np.pi / 2)
    assert residue[1, 0] != 0.0
    results = [bias(synthetic_catalogue(np.random.default_rng(14), 30, 300, m_true=M_TRUE,
                                        shear=shear), b=1.0, n_boot=100,
                    rng=np.random.default_rng(0)) for shear in (exact, residue)]
    for key in ("m1", "m1_err", "m2", "m2_err", "c1", "c1_err"):
        assert getattr(results[1], key) == pytest.approx(getattr(results[0], key), rel=1e-9,
                                                         abs=1e-15), key


def test_psf_induced_additive_bias_of_the_stored_correction():
    """Stored chi_corr (b = 1) leaves (b_true - 1) <P^sm p> / R of PSF leakage (docs/method.md 3)."""
    rng = np.random.default_rng(11)
    cat = synthetic_catalogue(rng, 20, 300, b_true=B_TRUE, psf_e=(0.04, -0.02), stored_b=1.0)
    r = bias(cat, n_boot=300, rng=rng)
    assert r.b == "stored"
    ns = cat[select(cat) & (cat.mcal_type == "noshear") & (cat.psf_sign == 1)]
    for a in (1, 2):
        leak = (B_TRUE - 1) * np.mean(ns[f"psm{a}{a}"] * ns[f"p{a}"]) / expected_response()
        c_psf, err = getattr(r, f"c_psf{a}"), getattr(r, f"c_psf{a}_err")
        # The expectation uses the analytic response, known to ~R_err/R (~0.3%).
        assert abs(c_psf - leak) < 3 * err + 0.01 * abs(leak), (a, c_psf, leak, err)
        assert abs(c_psf) > 30 * err


def test_matched_variants_shrink_the_errors():
    kw = dict(m_true=M_TRUE, c_true=C_TRUE, b_true=B_TRUE, variants=("shear_sign", "rotation"))
    matched = bias(synthetic_catalogue(np.random.default_rng(12), 30, 300, **kw), b=B_TRUE,
                   n_boot=300, rng=np.random.default_rng(0))
    unmatched = bias(synthetic_catalogue(np.random.default_rng(13), 30, 300, matched=False,
                                         **kw), b=B_TRUE, n_boot=300,
                     rng=np.random.default_rng(0))
    ratio_m = unmatched.m_err / matched.m_err
    ratio_c = unmatched.c1_err / matched.c1_err
    # Measured: sigma_m 10x-40x smaller, sigma_c about 2x (the shared measurement noise does
    # not cancel in the sum over variants).
    assert ratio_m > 10, ratio_m
    assert ratio_c > 1.5, ratio_c
    assert abs(unmatched.m - M_TRUE) < 3 * unmatched.m_err


def test_bootstrap_error_matches_scatter_over_realisations():
    """40 independent realisations: std of the estimates vs the mean bootstrap error.

    The sample standard deviation of K = 40 values has a relative uncertainty
    1/sqrt(2 (K - 1)) = 11%; the tolerance of 20% (about 1.8 of those sigma, plus the
    bootstrap's own ~sqrt((n-1)/n) bias for n = 30 fields) is checked for m and for c1.
    """
    rng = np.random.default_rng(14)
    k = 40
    m, m_err, c, c_err = (np.empty(k) for _ in range(4))
    for i in range(k):
        cat = synthetic_catalogue(rng, 30, 100, m_true=M_TRUE, c_true=C_TRUE, b_true=B_TRUE,
                                  variants=("shear_sign", "rotation"))
        r = bias(cat, b=B_TRUE, n_boot=200, rng=rng)
        m[i], m_err[i], c[i], c_err[i] = r.m, r.m_err, r.c1, r.c1_err
    for est, err in ((m, m_err), (c, c_err)):
        scatter = est.std(ddof=1)
        assert abs(err.mean() / scatter - 1) < 0.2, (err.mean(), scatter)
    assert abs(m.mean() - M_TRUE) < 3 * m.std(ddof=1) / np.sqrt(k)
    assert abs(c.mean() - C_TRUE[0]) < 3 * c.std(ddof=1) / np.sqrt(k)


def test_observed_catalogue_gives_plain_estimates():
    """No truth: m is NaN, c = <chi_corr> / R with a bootstrap over fields."""
    rng = np.random.default_rng(15)
    cat = synthetic_catalogue(rng, 20, 300, c_true=C_TRUE, shear=(0.0, 0.0), variants=(),
                              b_true=B_TRUE)
    for col in ("true_g1", "true_g2"):
        cat[col] = np.nan
    cat["psf_sign"] = pd.array([pd.NA] * len(cat), dtype="Int64")
    r = bias(cat, b=B_TRUE, n_boot=300, rng=rng)
    assert np.isnan(r.m1) and np.isnan(r.m2) and np.isnan(r.c_psf1)
    ns = select(cat) & (cat.mcal_type == "noshear")
    for a in (1, 2):
        chi = cat[f"chi{a}"][ns] - B_TRUE * cat[f"psm{a}{a}"][ns] * cat[f"p{a}"][ns]
        assert getattr(r, f"c{a}") == pytest.approx(chi.mean() / r.R, rel=1e-10)
        assert abs(getattr(r, f"c{a}") - C_TRUE[a - 1]) < 3 * getattr(r, f"c{a}_err")


def test_per_row_boost_equals_scalar_boost_and_table():
    rng = np.random.default_rng(16)
    cat = synthetic_catalogue(rng, 5, 100, m_true=M_TRUE)
    a = bias(cat, b=0.8, n_boot=20, rng=np.random.default_rng(1))
    b = bias(cat, b=np.full(len(cat), 0.8), n_boot=20, rng=np.random.default_rng(1))
    assert a.c1 == pytest.approx(b.c1, rel=1e-12) and a.m_err == pytest.approx(b.m_err)
    assert b.b == "per-row" and a.b == 0.8
    assert "m1" in a.table() and "c_psf1" in a.table() and set(a.to_dict()) >= {
        "m1", "m2", "m", "c1", "c2", "m1_err", "c1_err", "c_psf1", "N", "n_fields"}


def test_bias_bad_input():
    rng = np.random.default_rng(17)
    cat = synthetic_catalogue(rng, 2, 30)
    with pytest.raises(CatalogueError, match=r"\['field_id'\]"):
        bias(cat.drop(columns="field_id"), n_boot=0, rng=rng)
    with pytest.raises(CatalogueError, match="keeps no"):
        bias(cat, selection=Selection(snr_min=1e9), n_boot=0, rng=rng)


def test_paired_changes_cancel_the_noise_the_points_share():
    """A scan point that differs from the reference only by a known additive shift delta of
    chi_1 (same galaxies, same noise): the paired change of c1 is delta / R with an error far
    below the error of c1 itself, and m does not change."""
    from bsm_ml.calibrate import bootstrap_error, paired_bias_replicates

    rng = np.random.default_rng(21)
    ref = synthetic_catalogue(rng, 20, 300, m_true=M_TRUE, b_true=B_TRUE)
    delta = 3e-4
    shifted = ref.assign(chi1=ref["chi1"] + delta)
    reps = paired_bias_replicates([ref, shifted], b=B_TRUE, n_boot=300,
                                  rng=np.random.default_rng(0))
    d_c1 = reps[1]["c1"] - reps[0]["c1"]
    d_m = reps[1]["m"] - reps[0]["m"]
    expected = delta / reps[0]["R"][0]
    assert d_c1[0] == pytest.approx(expected, rel=1e-9)
    assert bootstrap_error(d_c1) < 1e-3 * bootstrap_error(reps[0]["c1"])
    assert abs(d_m[0]) < 1e-12
    # Unpaired resampling would have given an error of order the c1 error itself.
    single = bias(shifted, b=B_TRUE, n_boot=300, rng=np.random.default_rng(1))
    assert single.c1_err > 100 * bootstrap_error(d_c1)
    with pytest.raises(ValueError, match="different fields"):
        paired_bias_replicates([ref, ref[ref.field_id != ref.field_id.iloc[0]]], b=1.0,
                               n_boot=10, rng=np.random.default_rng(0))


def _observed(cat):
    """``cat`` as observed data: no shear or PSF-sign truth."""
    cat = cat.assign(true_g1=np.nan, true_g2=np.nan)
    cat["psf_sign"] = pd.array([pd.NA] * len(cat), dtype="Int64")
    return cat


def test_one_field_gives_undefined_errors_with_the_reason():
    """A bootstrap over one field resamples the sample itself: the replicates' spread (0) is no
    error. Every error is undefined ("one field"), never 0, with a warning, in the table and
    the dict (NaN; reasons)."""
    cat = synthetic_catalogue(np.random.default_rng(40), 1, 300, m_true=M_TRUE)
    with pytest.warns(UserWarning, match="error undefined for m1: one field"):
        r = bias(cat, n_boot=50, rng=np.random.default_rng(0), patch_arcsec=None)
    assert np.isfinite(r.m1) and np.isnan(r.m1_err) and np.isnan(r.c1_err)
    assert r.reasons["m1_err"] == r.reasons["c1_err"] == "one field"
    assert r.reasons["m2"] == "no +g/-g variants along g2"
    table = r.table()
    assert "+- undefined (one field)" in table and "nan" not in table.lower()
    assert "m2       undefined (no +g/-g variants along g2)" in table


def test_errors_undefined_in_too_many_resamples_say_so():
    """Fields alternately sheared along g1 and g2 (as simulate --default): m = (m1 + m2) / 2
    needs a field of each in the resample; with 3 fields (two along g1) (2/3)^3 + (1/3)^3 = 33%
    of the resamples lack one (4 fields: 12%, also above the 10% allowed)."""
    cat = synthetic_catalogue(np.random.default_rng(41), 3, 100, m_true=M_TRUE,
                              shear=np.array([[0.01, 0.0], [0.0, 0.01], [0.01, 0.0]]))
    with pytest.warns(UserWarning, match="m: undefined in"):
        r = bias(cat, n_boot=200, rng=np.random.default_rng(0))
    assert np.isfinite(r.m) and np.isnan(r.m_err)
    assert r.reasons["m_err"].startswith("undefined in 3") and "of 3 fields" in r.reasons["m_err"]
    assert "m        " + f"{r.m:.4e} +- undefined (undefined in" in r.table()


def test_patch_ids_follow_the_position_and_patch_size():
    from bsm_ml.calibrate.patches import patch_ids

    cat = pd.DataFrame({"field_id": pd.array(["f1", "f1", "f1", None], dtype="string"),
                        "exposure_id": ["e1", "e1", "e2", "e3"], "x": [0.0, 149.9, 150.0, np.nan],
                        "y": [10.0, 299.0, 301.0, 5.0], "pixel_scale": 0.1})
    assert patch_ids(cat, 15.0).tolist() == ["f1:0:0", "f1:0:1", "f1:1:2", "e3:-1:0"]
    with pytest.raises(ValueError, match="patch size"):
        patch_ids(cat, 0.0)


def _one_field_realisations(k: int, **kwargs):
    """c1, c2 and their errors from ``bias`` on k independent observed one-field catalogues."""
    out = np.empty((k, 4))
    for i in range(k):
        cat = _observed(synthetic_catalogue(np.random.default_rng(500 + i), 1, 600,
                                            shear=(0.0, 0.0), variants=(), c_true=C_TRUE))
        r = bias(cat, b=1.0, n_boot=200, rng=np.random.default_rng(i), **kwargs)
        out[i] = r.c1, r.c2, r.c1_err, r.c2_err
    return out, r


def test_patch_bootstrap_error_of_one_field_matches_the_scatter_over_realisations():
    """Observed data, one field each: the bootstrap over 15" patches (36 of them) gives the
    error of c1, checked against the scatter of c1 over 30 independent realisations (tolerance
    3 x the scatter's own relative error, 1 / sqrt(2 (k - 1)) = 0.13)."""
    k = 30
    out, r = _one_field_realisations(k, patch_arcsec=15.0, error_method="bootstrap")
    assert r.n_fields == 36 and r.resampling == "patches of 15 arcsec"
    assert abs(out[:, 2].mean() / out[:, 0].std(ddof=1) - 1) < 3 / np.sqrt(2 * (k - 1))
    assert "200 bootstrap resamples of patches of 15 arcsec (36)" in r.table()


def test_automatic_patch_jackknife_of_one_field_matches_the_scatter_over_realisations():
    """The default for one field: a delete-one jackknife over automatic patches (a 90" field:
    25 patches of 18"). Its mean error of c1 and of c2 against the scatter of c1, c2 over 30
    independent realisations, within 3 x the scatter's relative error 1 / sqrt(2 (k - 1)) =
    0.13 (the mean of 30 jackknife errors is itself known to 0.29 / sqrt(30) = 0.05)."""
    k = 30
    out, r = _one_field_realisations(k)
    assert r.error_method == "jackknife" and r.n_fields == 25
    assert r.resampling == "patches of 18 arcsec (automatic for one field)"
    assert "delete-one jackknife over 25 patches of 18 arcsec (automatic" in r.table()
    for a in (0, 1):
        assert abs(out[:, 2 + a].mean() / out[:, a].std(ddof=1) - 1) < 3 / np.sqrt(2 * (k - 1))


def test_jackknife_error_of_a_mean_is_its_standard_error():
    """For the mean of n unit values the delete-one jackknife variance is exactly
    s^2 / n (s^2 the sample variance): an identity, checked to rounding."""
    from bsm_ml.calibrate.response import jackknife_error, jackknife_weights

    x = np.random.default_rng(3).normal(2.0, 0.7, 17)
    w = jackknife_weights(x.size)
    replicates = (w @ x) / w.sum(axis=1)
    assert replicates[0] == pytest.approx(x.mean(), rel=1e-14)
    assert jackknife_error(replicates) == pytest.approx(x.std(ddof=1) / np.sqrt(x.size),
                                                        rel=1e-12)
    # Undefined replicates beyond 10% make the error undefined; fewer are left out.
    some = replicates.copy()
    some[1] = np.nan
    assert np.isfinite(jackknife_error(some)) and np.isnan(jackknife_error(
        np.where(np.arange(18) < 4, np.nan, replicates)))


def test_automatic_patches_follow_the_field_extent():
    from bsm_ml.calibrate.patches import MIN_PATCH_ARCSEC, default_patch_arcsec, resampling_for

    cat = pd.DataFrame({"field_id": "f1", "exposure_id": "e1", "x": [0.0, 399.5, 10.0],
                        "y": [5.0, 20.0, 99.5], "pixel_scale": 0.2})
    # Extent (399.5 + 0.5) 0.2 = 80" by (99.5 + 0.5) 0.2 = 20": sqrt(1600 / 16) = 10", 8 x 2
    # patches; for 12: s0 = 11.55", 7 x 2 patches, side max(80 / 7, 20 / 2) = 11.43".
    assert default_patch_arcsec(cat, 16) == pytest.approx(10.0)
    assert default_patch_arcsec(cat, 12) == pytest.approx(80.0 / 7)
    assert default_patch_arcsec(cat, 100) == MIN_PATCH_ARCSEC
    # A flagged row whose centroid wandered off the image does not stretch the extent.
    wandered = pd.concat([cat.assign(flags=0), cat.iloc[:1].assign(x=5000.0, flags=2)])
    assert default_patch_arcsec(wandered, 16) == pytest.approx(10.0)
    one = resampling_for(cat, "auto")
    assert one.automatic and one.method == "jackknife" and one.patch_arcsec >= MIN_PATCH_ARCSEC
    two = resampling_for(cat.assign(field_id=["f1", "f2", "f2"]), "auto")
    assert two.patch_arcsec is None and two.method == "bootstrap"
    assert resampling_for(cat, 15.0, "bootstrap").method == "bootstrap"
    with pytest.raises(ValueError, match="error method"):
        resampling_for(cat, "auto", "delete-two")
    with pytest.raises(ValueError, match="number of patches"):
        default_patch_arcsec(cat, 1)
