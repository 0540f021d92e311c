"""Selection, corrected polarisations, response and shear estimate (docs/method.md 3, 5, 11)."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from bsm_ml.calibrate import (
    PSM_P,
    QUANTITIES,
    TRUE_G,
    Selection,
    bootstrap_error,
    corrected_chi,
    mcal_step,
    reduce_catalogue,
    select,
    selection_weight,
    shear_response,
)
from bsm_ml.catalog import FLAGS, MCAL_TYPES, CatalogueError
from bsm_ml.testing import expected_response, synthetic_catalogue


def test_select_cuts_each_row_on_its_own_values():
    cat = pd.DataFrame({
        "mag_w": [19.9, 20.1, 24.4, 24.6, 22.0, 22.0, 22.0, np.nan, 22.0],
        "mag": [22.0] * 9,
        "snr_w": [50, 50, 50, 50, 9.9, 10.1, 50, 50, 50],
        "snr": [50] * 9,
        "flags": [0, 0, 0, 0, 0, 0, FLAGS["STAMP_EDGE"], 0, FLAGS["IMAGE_EDGE"]],
    })
    expected = [False, True, True, False, False, True, False, False, False]
    np.testing.assert_array_equal(select(cat, Selection()), expected)
    # Tolerated bits, and the Kron magnitude column when asked for.
    tolerant = Selection(flags=FLAGS["IMAGE_EDGE"])
    assert select(cat, tolerant)[8] and not select(cat, tolerant)[6]
    assert select(cat, Selection(mag_column="mag")).sum() == 6
    # The Kron S/N when asked for (all 50 here, so rows 4 and 5 both pass).
    assert select(cat, Selection(snr_column="snr"))[4]
    # Star rejection on T_ratio = T_pix2 / psf_T_pix2 (off by default; it needs the columns).
    sizes = cat.assign(T_pix2=[3.0, 1.0, 1.29, 3.0, 3.0, 1.31, 3.0, 3.0, 3.0], psf_T_pix2=1.0)
    np.testing.assert_array_equal(select(sizes, Selection()), expected)
    no_stars = select(sizes, Selection(reject_stars=True))
    np.testing.assert_array_equal(no_stars, np.array(expected) & [1, 0, 0, 1, 1, 1, 1, 1, 1])
    assert select(sizes, Selection(reject_stars=True, star_t_ratio_max=1.2))[2]
    with pytest.raises(CatalogueError, match="psf_T_pix2"):
        select(cat.assign(T_pix2=1.0), Selection(reject_stars=True))
    # The cut in units of the noise (s = 1 pixel, T* = 1: sigma(T_ratio) = 1 / snr_w): the
    # threshold 1 + 0.05 + 3 / snr_w is 1.11 at snr_w 50 (row 2 is a galaxy), 1.347 at 10.1
    # (row 5 is a point source).
    sigma = Selection(reject_stars=True, star_cut="size_sigma")
    both = sizes.assign(sigma_w_arcsec=0.2, pixel_scale=0.2, T_noise_factor=1.0)
    np.testing.assert_array_equal(select(both, sigma),
                                  np.array(expected) & [1, 0, 1, 1, 1, 0, 1, 1, 1])
    assert select(both, dataclasses.replace(sigma, star_n_sigma=2.0))[5]
    with pytest.raises(CatalogueError, match="sigma_w_arcsec"):
        select(sizes, sigma)
    with pytest.raises(ValueError, match="star_cut"):
        Selection(star_cut="spread_model")


def test_ramped_cuts_weigh_rows_linearly_about_the_cut():
    cat = pd.DataFrame({
        "mag_w": [19.9, 20.1, 24.4, 24.6, 22.0, 22.0, 22.0, np.nan, 22.0, 26.0],
        "snr_w": [50, 50, 50, 50, 9.9, 10.1, 50, 50, 50, 50],
        "flags": [0, 0, 0, 0, 0, 0, FLAGS["STAMP_EDGE"], 0, 0, 0],
    })
    sharp = selection_weight(cat, Selection())
    np.testing.assert_array_equal(sharp, select(cat, Selection()).astype(float))
    soft = Selection(mag_ramp=0.4, snr_ramp=0.2)
    assert soft.is_soft and not Selection().is_soft
    w = selection_weight(cat, soft)
    expected = [0.5 - 0.1 / 0.4, 0.5 + 0.1 / 0.4, 0.5 + 0.1 / 0.4, 0.5 - 0.1 / 0.4,
                0.5 + np.log(0.99) / 0.2, 0.5 + np.log(1.01) / 0.2, 0.0, 0.0, 1.0, 0.0]
    np.testing.assert_allclose(w, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(select(cat, soft), np.array(expected) > 0)
    with pytest.raises(ValueError, match="mag_ramp"):
        Selection(mag_ramp=-0.1)


def test_selection_from_dict_and_yaml(tmp_path):
    (tmp_path / "s.yaml").write_text("selection:\n  mag_max: 24.0\n  snr_min: 15\n")
    assert Selection.from_yaml(tmp_path / "s.yaml") == Selection(mag_max=24.0, snr_min=15)
    with pytest.raises(ValueError, match="mag_maxx"):
        Selection.from_dict({"mag_maxx": 24})
    with pytest.raises(ValueError, match="mag_min"):
        Selection(mag_min=25)
    # Hand-typed YAML values of the wrong type are named, never taken as truthy strings.
    for text, match in (("reject_stars: 'false'", "reject_stars must be a boolean"),
                        ("star_n_sigma: three", "star_n_sigma must be a number"),
                        ("snr_min: '10'", "snr_min must be a number"),
                        ("mag_column: 3", "mag_column must be a string"),
                        ("star_size_floor:", "star_size_floor must be a number")):
        (tmp_path / "bad.yaml").write_text(text + "\n")
        with pytest.raises(ValueError, match=f"bad.yaml: Selection: {match}"):
            Selection.from_yaml(tmp_path / "bad.yaml")


def test_corrected_chi_formula_and_stored_columns():
    rng = np.random.default_rng(0)
    cat = synthetic_catalogue(rng, 2, 20, stored_b=0.7, flag_fraction=0)
    e1, e2 = corrected_chi(cat, 1.7)
    np.testing.assert_allclose(e1, cat.chi1 - 1.7 * cat.psm11 * cat.p1, rtol=0, atol=1e-15)
    np.testing.assert_allclose(e2, cat.chi2 - 1.7 * cat.psm22 * cat.p2, rtol=0, atol=1e-15)
    b = rng.uniform(0, 2, len(cat))
    np.testing.assert_allclose(corrected_chi(cat, b)[0], cat.chi1 - b * cat.psm11 * cat.p1,
                               rtol=0, atol=1e-15)
    s1, _ = corrected_chi(cat, None)
    np.testing.assert_array_equal(s1, cat.chi_corr1.to_numpy())
    np.testing.assert_allclose(s1, corrected_chi(cat, 0.7)[0], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="one value per row"):
        corrected_chi(cat, b[:-1])


def test_response_recovers_known_response():
    rng = np.random.default_rng(1)
    cat = synthetic_catalogue(rng, 30, 400, response=1.3, shape_sigma=0.3, shear=(0.01, 0.0),
                              variants=("shear_sign",))
    r = shear_response(cat, b=1.0, selection=Selection(), n_boot=300, rng=rng)
    truth = expected_response(1.3, 0.3)
    for name in ("R11", "R22", "R"):
        value, err = getattr(r, name), getattr(r, name + "_err")
        assert abs(value - truth) < 3 * err, (name, value, truth, err)
    assert 0 < r.R_err < 0.01 and r.n_fields == 30


def test_response_uses_the_catalogues_step():
    rng = np.random.default_rng(2)
    cat = synthetic_catalogue(rng, 10, 200, mcal_step=0.02, mcal_sigma=0, shear=(0, 0),
                              variants=())
    assert mcal_step(cat) == 0.02
    r = shear_response(cat, b=1.0, n_boot=50, rng=rng)
    assert abs(r.R - expected_response()) < 3 * r.R_err
    mixed = cat.copy()
    mixed.loc[mixed.mcal_type == "1p", "mcal_step"] = 0.01
    with pytest.raises(CatalogueError, match="mcal_step"):
        mcal_step(mixed)
    cat.loc[cat.mcal_type != "noshear", "mcal_step"] = np.nan
    assert mcal_step(cat) == 0.01


def test_shear_estimate_recovers_input_shear():
    rng = np.random.default_rng(3)
    g = (0.02, -0.013)
    cat = synthetic_catalogue(rng, 30, 300, shear=g, b_true=1.25, variants=("rotation",))
    r = shear_response(cat, b=1.25, n_boot=300, rng=rng)
    for a in (0, 1):
        value, err = getattr(r, f"gamma{a + 1}"), getattr(r, f"gamma{a + 1}_err")
        assert abs(value - g[a]) < 3 * err and err < 1e-3, (a, value, err)
    # Without the right boost the PSF leakage shows up as an additive bias of many sigma.
    wrong = shear_response(cat, b=0.0, n_boot=50, rng=rng)
    assert abs(wrong.gamma1 - g[0]) > 20 * r.gamma1_err


def _two_galaxy_catalogue(g):
    """Galaxies with responses 1 and 3 and intrinsic chi1 +0.1 / -0.1 (mean zero)."""
    R, a = np.array([1.0, 3.0]), np.array([0.1, -0.1])
    delta = {"noshear": (0, 0), "1p": (0.01, 0), "1m": (-0.01, 0), "2p": (0, 0.01),
             "2m": (0, -0.01)}
    rows = []
    for t in MCAL_TYPES:
        d1, d2 = delta[t]
        for i in range(2):
            chi1, chi2 = a[i] + R[i] * (g + d1), R[i] * d2
            rows.append(dict(exposure_id="e0", field_id="f0", mcal_type=t, chi1=chi1, chi2=chi2,
                             chi_corr1=chi1, chi_corr2=chi2, psm11=0.1, psm22=0.1, p1=0.0,
                             p2=0.0, mcal_step=0.01, mag_w=22.0, snr=30.0, snr_w=30.0,
                             flags=0))
    return pd.DataFrame(rows), R, a


def test_average_then_divide():
    g = 0.01
    cat, R, a = _two_galaxy_catalogue(g)
    r = shear_response(cat, n_boot=0, rng=np.random.default_rng(0))
    assert r.R == pytest.approx(R.mean(), abs=1e-12)
    assert r.gamma1 == pytest.approx(g, abs=1e-12)
    # Dividing per galaxy would give <chi_i / R_i> = g + 0.1 (1 - 1/3) / 2, far off.
    per_galaxy = np.mean((a + R * g) / R)
    assert abs(per_galaxy - g) > 0.03


def test_selection_is_applied_per_catalogue():
    """A magnitude that responds to shear: the selection response must enter R (docs/method.md 5)."""
    rng = np.random.default_rng(4)
    g = 0.05
    cat = synthetic_catalogue(rng, 40, 400, shear=(g, 0.0), selection_response=4.0,
                              mag_range=(20.5, 26.5), variants=("rotation",), b_true=1.0)
    good = shear_response(cat, b=1.0, n_boot=200, rng=rng)
    assert abs(good.gamma1 - g) < 3 * good.gamma1_err
    # Carrying the noshear selection over to the sheared copies (rows are aligned in the
    # synthetic catalogue) misses the selection response and biases the shear.
    carried = cat.copy()
    ns = carried[carried.mcal_type == "noshear"]
    for t in MCAL_TYPES[1:]:
        carried.loc[carried.mcal_type == t, ["mag_w", "snr_w"]] = ns[["mag_w", "snr_w"]].to_numpy()
    bad = shear_response(carried, b=1.0, n_boot=200, rng=rng)
    assert abs(bad.gamma1 - g) > 5 * good.gamma1_err, (bad.gamma1, good.gamma1_err)
    assert bad.R < good.R


def test_ramped_selection_response_is_calibrated():
    """The ramp weights respond to shear like a sharp cut does; evaluated on each catalogue's
    own rows, MetaCalibration calibrates them (same set-up as the sharp test above)."""
    rng = np.random.default_rng(4)
    g = 0.05
    cat = synthetic_catalogue(rng, 40, 400, shear=(g, 0.0), selection_response=4.0,
                              mag_range=(20.5, 26.5), variants=("rotation",), b_true=1.0)
    soft = Selection(mag_ramp=0.5, snr_ramp=0.3)
    r = shear_response(cat, b=1.0, selection=soft, n_boot=200, rng=rng)
    assert abs(r.gamma1 - g) < 3 * r.gamma1_err, (r.gamma1, r.gamma1_err)
    ns = (cat.mcal_type == "noshear").to_numpy()
    assert r.N == pytest.approx(selection_weight(cat, soft)[ns].sum(), abs=1)


def test_bad_input_is_named():
    rng = np.random.default_rng(5)
    cat = synthetic_catalogue(rng, 2, 30)
    with pytest.raises(CatalogueError, match="psm22"):
        shear_response(cat.drop(columns="psm22"), b=1.0, n_boot=0, rng=rng)
    with pytest.raises(CatalogueError, match="keeps no 'noshear' row"):
        shear_response(cat, selection=Selection(mag_min=30, mag_max=31), n_boot=0, rng=rng)
    with pytest.raises(CatalogueError, match="keeps no '2m' row"):
        shear_response(cat[cat.mcal_type != "2m"], n_boot=0, rng=rng)
    broken = cat.copy()
    broken.loc[broken.index[select(broken, Selection())][:3], "chi1"] = np.nan
    with pytest.raises(CatalogueError, match="'chi1' is not finite in 3 selected"):
        shear_response(broken, b=1.0, n_boot=0, rng=rng)


def test_named_sums_match_the_selected_rows():
    """CatalogueSums read by name: every quantity and mean equals a direct pandas computation
    on the selected rows (an independent reduction), per field, class and mcal type."""
    rng = np.random.default_rng(6)
    cat = synthetic_catalogue(rng, 3, 60, variants=("shear_sign", "psf_sign"))
    sel = Selection(mag_ramp=0.3)
    sums = reduce_catalogue(cat, b=1.3, selection=sel)
    w = selection_weight(cat, sel)
    rows = cat[w > 0].assign(w=w[w > 0])
    for t in MCAL_TYPES:
        r = rows[rows.mcal_type == t]
        chi_corr1 = r.chi1 - 1.3 * r.psm11 * r.p1
        assert sums.total("n", mcal=t)[0] == pytest.approx(r.w.sum(), rel=1e-12)
        assert sums.mean("chi_corr1", mcal=t)[0] == pytest.approx(
            (r.w * chi_corr1).sum() / r.w.sum(), rel=1e-9)
        np.testing.assert_allclose(sums.mean(PSM_P, mcal=t)[0],
                                   [(r.w * r.psm11 * r.p1).sum() / r.w.sum(),
                                    (r.w * r.psm22 * r.p2).sum() / r.w.sum()], rtol=1e-9)
    # Per field: the noshear chi2 sums of the first field, over its variant classes.
    first = rows[(rows.field_id == sums.fields[0]) & (rows.mcal_type == "noshear")]
    assert sums.component("chi2", mcal="noshear")[0].sum() == pytest.approx(
        (first.w * first.chi2).sum(), rel=1e-9)
    assert sums.component(TRUE_G, mcal="noshear").shape == (3, len(sums.classes), 1, 2)
    assert sums.component().shape[-1] == len(QUANTITIES)
    with pytest.raises(ValueError, match="unknown sums quantity 'E1'"):
        sums.component("E1")
    with pytest.raises(ValueError, match="unknown mcal_type '3p'"):
        sums.mean("n", mcal="3p")


def test_bootstrap_error_is_half_the_central_68_percent():
    """Replicate 0 is the estimate and is left out; 16-84% half range = sigma for a Gaussian;
    undefined (NaN) with too few replicates or too many undefined ones."""
    rng = np.random.default_rng(7)
    reps = np.concatenate([[123.0], rng.normal(0, 2.0, 20000)])
    # sigma of the 16-84% half-range of 20000 normal draws: about 1.1% of sigma.
    assert bootstrap_error(reps) == pytest.approx(2.0, rel=0.035)
    assert np.isnan(bootstrap_error(np.array([1.0, 2.0])))
    reps[1:3000] = np.nan    # 15% undefined: more than MIN_DEFINED_REPLICATES allows
    assert np.isnan(bootstrap_error(reps))
