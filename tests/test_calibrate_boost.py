"""The boost b_sm: scalar, per component, in bins (docs/method.md 7)."""

import numpy as np
import pytest

from bsm_ml.calibrate import bias, boost, boost_in_bins, select
from bsm_ml.catalog import CatalogueError
from bsm_ml.testing import synthetic_catalogue

B_TRUE = 1.3


@pytest.mark.parametrize("variants, method", [
    (("shear_sign", "rotation", "psf_sign"), "psf_difference"),
    (("shear_sign", "rotation"), "sum"),
])
def test_b_sm_recovers_the_true_boost(variants, method):
    rng = np.random.default_rng(20)
    cat = synthetic_catalogue(rng, 30, 300, b_true=B_TRUE, m_true=0.01, psf_e=(0.03, 0.04),
                              variants=variants)
    r = boost(cat, n_boot=300, rng=rng)
    assert r.method == method
    for key in ("b_sm", "b_sm_1", "b_sm_2"):
        value, err = getattr(r, key), getattr(r, key + "_err")
        assert abs(value - B_TRUE) < 3 * err and err < 0.05, (key, value, err)
    # The combined estimate is a weighted mean of the components: it lies between them and
    # is at least as precise as the better one.
    assert min(r.b_sm_1, r.b_sm_2) <= r.b_sm <= max(r.b_sm_1, r.b_sm_2)
    assert r.b_sm_err <= min(r.b_sm_1_err, r.b_sm_2_err) * 1.05
    # c(b_sm) consistent with zero; with the stored KSB b = 1 it is not.
    c, c_err, c1 = ((r.c_psf_bsm, r.c_psf_bsm_err, r.c_psf_b1) if method == "psf_difference"
                    else (r.c_bsm, r.c_bsm_err, r.c_b1))
    for a in (0, 1):
        assert abs(c[a]) < 3 * c_err[a], (a, c, c_err)
        assert abs(c1[a]) > 10 * c_err[a]
    # m does not move with the boost (docs/method.md 1): the change is far below its error.
    assert abs(r.m_bsm - r.m_b0) < 0.1 * r.m_b0_err


def test_component_without_anisotropy_gets_no_weight():
    rng = np.random.default_rng(21)
    cat = synthetic_catalogue(rng, 20, 300, b_true=B_TRUE, psf_e=(0.05, 0.0))
    r = boost(cat, n_boot=100, rng=rng)
    assert np.isnan(r.b_sm_2)                       # p2 = 0 exactly: no estimate
    assert r.b_sm == pytest.approx(r.b_sm_1, rel=1e-12)
    assert abs(r.b_sm - B_TRUE) < 3 * r.b_sm_err


def test_c_is_linear_in_b():
    """c(b) = c(0) - b <P^sm p> / R when selection and P^sm do not change with shear."""
    rng = np.random.default_rng(22)
    cat = synthetic_catalogue(rng, 10, 300, b_true=B_TRUE, c_true=1e-3, psf_e=(0.03, 0.04),
                              variants=("shear_sign", "rotation"))
    r = [bias(cat, b=b, n_boot=0, rng=rng) for b in (0.0, 1.0, 2.0)]
    for k in ("c1", "c2", "c_psf1", "m"):
        c0, c1, c2 = (getattr(x, k) for x in r)
        if np.isfinite(c0):
            assert c2 - 2 * c1 + c0 == pytest.approx(0.0, abs=1e-14 * max(1, abs(c0) / 1e-3))
    # m does not depend on b at all here: the +/- difference shares one response.
    assert r[0].m == pytest.approx(r[2].m, abs=1e-12)
    res = boost(cat, n_boot=10, rng=rng)
    assert res.c_b0 == pytest.approx([r[0].c1, r[0].c2], rel=1e-12)
    assert res.c_b1 == pytest.approx([r[1].c1, r[1].c2], rel=1e-12)
    # Without PSF-sign variants b_sm nulls <chi_corr>, which here includes c_true = 1e-3.
    assert res.c_bsm == pytest.approx([0, 0], abs=3 * max(res.c_bsm_err))


def _b_of_size(props):
    return 1.0 + 0.8 * (props["r_half_arcsec"] - 0.3)


def test_b_sm_in_bins_follows_a_size_dependent_boost():
    rng = np.random.default_rng(23)
    cat = synthetic_catalogue(rng, 30, 400, b_true=_b_of_size, psf_e=(0.04, 0.0))
    table = boost_in_bins(cat, "r_half_arcsec", 5, n_boot=200, rng=rng)
    assert len(table) == 5 and np.all(np.diff(table["mean"]) > 0)
    # Independent expectation per bin: sum_i b_i P^sm_i p_i / sum_i P^sm_i p_i over the
    # selected noshear rows (b_i from the same function of the catalogue's r_half).
    ns = cat[select(cat) & (cat.mcal_type == "noshear")]
    idx = np.searchsorted(table["hi"].to_numpy()[:-1], ns["r_half_arcsec"], side="right")
    s = (ns.psm11 * ns.p1 * ns.psf_sign).to_numpy()
    b = _b_of_size({"r_half_arcsec": ns["r_half_arcsec"].to_numpy()})
    expected = np.bincount(idx, weights=b * s) / np.bincount(idx, weights=s)
    np.testing.assert_array_equal(table["n"], np.bincount(idx))
    pull = (table["b_sm"] - expected) / table["b_sm_err"]
    assert np.all(np.abs(pull) < 3), pull
    assert np.all(np.abs(table["c_psf1_bsm"]) < 3 * table["c_psf1_bsm_err"])
    # A single scalar b_sm leaves a size-dependent PSF leakage in the outer bins.
    outer = table.iloc[[0, -1]]
    assert np.all(np.abs(outer["c_psf1_bscalar"]) > 5 * outer["c_psf1_bscalar_err"])
    assert np.sign(outer["c_psf1_bscalar"]).tolist() == [-1.0, 1.0]


def test_bins_with_edges_and_bad_input():
    rng = np.random.default_rng(24)
    cat = synthetic_catalogue(rng, 10, 200)
    t = boost_in_bins(cat, "mag_w", [20, 22, 24.5], n_boot=20, rng=rng)
    ns = cat[select(cat) & (cat.mcal_type == "noshear")]
    assert t["n"].tolist() == [int((ns.mag_w < 22).sum()), int((ns.mag_w >= 22).sum())]
    with pytest.raises(CatalogueError, match="'nope'"):
        boost_in_bins(cat, "nope", 3, rng=rng)
    broken = cat.copy()
    broken.loc[broken.index[select(broken)][:2], "r_half_arcsec"] = np.nan
    with pytest.raises(CatalogueError, match="'r_half_arcsec' is not finite in 2"):
        boost_in_bins(broken, "r_half_arcsec", 3, rng=rng)
    with pytest.raises(ValueError, match="increase"):
        boost_in_bins(cat, "mag_w", [22, 21], rng=rng)
    assert set(boost(cat, n_boot=10, rng=rng).to_dict()) >= {
        "b_sm", "b_sm_err", "b_sm_1", "b_sm_1_err", "b_sm_2", "b_sm_2_err", "c_b0", "c_b0_err",
        "c_b1", "c_b1_err", "c_bsm", "c_bsm_err", "n"}


def test_one_field_boost_error_is_undefined_not_zero():
    """Resampling one field (asked for with patch_arcsec=None) gives no error, never 0; by
    default one field is cut into patches and gets a jackknife error."""
    cat = synthetic_catalogue(np.random.default_rng(50), 1, 300, b_true=1.2)
    with pytest.warns(UserWarning, match="b_sm: one field"):
        r = boost(cat, n_boot=50, rng=np.random.default_rng(0), patch_arcsec=None)
    assert np.isfinite(r.b_sm) and np.isnan(r.b_sm_err) and r.reasons["b_sm_err"] == "one field"
    assert "+- undefined (one field)" in r.table() and "0.0000" not in r.table()
    auto = boost(cat, n_boot=50, rng=np.random.default_rng(0))
    assert auto.b_sm == pytest.approx(r.b_sm, rel=1e-12) and auto.b_sm_err > 0
    assert auto.error_method == "jackknife"
    assert "delete-one jackknife over 25 patches" in auto.table()


def test_undetermined_b_sm_and_c_zero_by_construction_are_reported():
    """PSF anisotropy along component 1 only, and no PSF-sign variants: b_sm = X1 / Y1 nulls
    c1 exactly, so c1(b_sm) = 0 is no measurement. With a 100x smaller anisotropy Y1 is
    noise-dominated and b_sm (error >> 1) is undetermined."""
    kw = dict(b_true=1.2, variants=("shear_sign", "rotation"))
    cat = synthetic_catalogue(np.random.default_rng(51), 6, 300, psf_e=(0.03, 0.0), **kw)
    with pytest.warns(UserWarning, match="zero by construction"):
        r = boost(cat, n_boot=100, rng=np.random.default_rng(0))
    assert np.isnan(r.c_bsm[0]) and r.reasons["c_bsm[0]"].startswith("zero by construction")
    assert np.isfinite(r.c_bsm[1]) and np.isfinite(r.c_b1[0])
    assert "c1 = undefined (zero by construction" in r.table()
    assert "b_sm" not in r.reasons
    weak = synthetic_catalogue(np.random.default_rng(51), 6, 300, psf_e=(3e-4, 0.0), **kw)
    with pytest.warns(UserWarning, match="undetermined"):
        r = boost(weak, n_boot=100, rng=np.random.default_rng(0))
    assert r.b_sm_err > 1 and "does not constrain b_sm" in r.reasons["b_sm"]
    assert "UNDETERMINED" in r.table()


def test_bins_below_the_response_floor_are_marked_unreliable():
    from bsm_ml.calibrate.boost_factor import RESPONSE_FLOOR, bin_reliability

    cat = synthetic_catalogue(np.random.default_rng(52), 8, 300, b_true=1.2)
    t = boost_in_bins(cat, "mag_w", 3, n_boot=50, rng=np.random.default_rng(0))
    assert t["reliable"].all() and (t["unreliable_reason"] == "").all()
    assert (t["R11_b1"] > 1).all()               # the synthetic response is about 1.5
    # The demo's brightest bin (R22 = -0.24 +- 0.44), a bin just below the floor, an
    # undetermined b_sm, and a good bin.
    demo = t.iloc[[0, 0, 0, 0]].reset_index(drop=True)
    demo.loc[0, "R22_b1"] = -0.24
    demo.loc[1, "R11_b1"] = 0.99 * RESPONSE_FLOOR
    demo.loc[2, "b_sm_err"] = 3706.0
    reliable, reason = bin_reliability(demo)
    assert reliable.tolist() == [False, False, False, True]
    assert "R22 = -0.24" in reason[0] and "below the floor" in reason[1]
    assert "b_sm undetermined" in reason[2] and reason[3] == ""
