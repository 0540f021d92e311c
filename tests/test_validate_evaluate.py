"""Held-out evaluation of per-row boosts against a scalar (bsm_ml.validate.evaluate)."""

import numpy as np
import pandas as pd
import pytest

from bsm_ml.calibrate import Selection, select
from bsm_ml.surrogate.features import psf_frame
from bsm_ml.testing import expected_response, synthetic_catalogue
from bsm_ml.validate.evaluate import evaluate_boosts


def _b_true(props):
    return 1.0 + 0.2 * (props["mag_w"] - 22.5)   # 0.6 .. 1.6 over the magnitude range


@pytest.fixture(scope="module")
def held_out():
    # PSF ellipticities pointing every way: the sky-frame leakages of the fields cancel.
    rng = np.random.default_rng(11)
    psf_e = rng.uniform(-0.08, 0.08, (24, 2))
    cat = synthetic_catalogue(rng, n_fields=24, n_per_field=300, b_true=_b_true, psf_e=psf_e,
                              m_true=0.0)
    b_true = np.nan_to_num(_b_true({"mag_w": cat["mag_w"].to_numpy()}))
    overall, binned = evaluate_boosts(cat, {"scalar": 1.0, "true": b_true},
                                      bins={"mag_w": 5, "r_half_arcsec": 4}, n_boot=200,
                                      seed=3)
    return cat, overall, binned


def test_the_true_boost_leaves_no_pattern_and_the_scalar_does(held_out):
    cat, overall, binned = held_out
    mag = binned[binned["column"] == "mag_w"]
    true, scalar = mag[mag["b"] == "true"], mag[mag["b"] == "scalar"]
    assert (true["dof"] == 5).all()
    assert true["p_chi2"].iloc[0] > 1e-3
    assert scalar["p_chi2"].iloc[0] < 1e-6
    # The true boost nulls c_par overall within 3 sigma; the scalar b = 1 over-corrects (the
    # mean b_true of the selected galaxies is below 1), which the PSF frame sees and the sky
    # frame (orientations mixed) hardly does.
    t, sc = overall.set_index("b").loc["true"], overall.set_index("b").loc["scalar"]
    assert abs(t["c_par"]) < 3 * t["c_par_err"] and abs(t["c_perp"]) < 3 * t["c_perp_err"]
    assert sc["c_par"] < -10 * sc["c_par_err"]
    assert abs(sc["c_psf1"]) / sc["c_psf1_err"] < abs(sc["c_par"]) / sc["c_par_err"] / 3


def test_binned_leakage_of_the_scalar_matches_the_model(held_out):
    # Independent computation from the model of bsm_ml.testing.synthetic_catalogue: in a bin, the scalar b leaves
    # c_par = <(b_true - b) s> / R over the bin's selected noshear rows, s = P^sm |p| along
    # the PSF (features.psf_frame).
    cat, _, binned = held_out
    rows = binned[(binned["column"] == "mag_w") & (binned["b"] == "scalar")]
    ns = select(cat, Selection()) & (cat["mcal_type"] == "noshear").to_numpy()
    sub = cat[ns]
    _, _, s = psf_frame(*(sub[c].to_numpy() for c in ("chi1", "chi2", "psm11", "psm22", "p1",
                                                      "p2")))
    lead = pd.Series((_b_true({"mag_w": sub["mag_w"].to_numpy()}) - 1.0) * s)
    edges = np.r_[-np.inf, rows["hi"].to_numpy()[:-1], np.inf]
    idx = np.searchsorted(edges[1:-1], sub["mag_w"].to_numpy(), side="right")
    expected = lead.groupby(idx).mean().to_numpy() / expected_response()
    assert np.all(np.abs(rows["c_par"].to_numpy() - expected) < 3 * rows["c_par_err"] + 1e-5)


def test_changes_are_paired(held_out):
    _, overall, _ = held_out
    t = overall.set_index("b").loc["true"]
    # The boost does not respond to shear: m is unchanged, and the paired error of the change
    # is far below the error of m itself (shape noise cancels).
    assert abs(t["d_m"]) < 3 * t["d_m_err"] + 1e-12
    assert t["d_m_err"] < 0.2 * t["m_err"]
    assert overall.set_index("b").loc["scalar", "d_c_par"] == 0.0


def test_bad_boosts_are_named():
    cat = synthetic_catalogue(np.random.default_rng(2), n_fields=4, n_per_field=50,
                              flag_fraction=0.05)
    with pytest.raises(ValueError, match="'model'.*shape"):
        evaluate_boosts(cat, {"model": np.ones(3)}, bins={})
    with pytest.raises(ValueError, match="'model'.*not finite in [0-9]+ selected"):
        evaluate_boosts(cat, {"model": np.full(len(cat), np.nan)}, bins={})
    # NaN only where the selection drops the rows (flagged galaxies) is fine.
    flagged = cat["flags"].to_numpy() != 0
    assert flagged.any()
    b = np.where(flagged, np.nan, 1.0)
    overall, _ = evaluate_boosts(cat, {"one": 1.0, "model": b}, bins={}, n_boot=20)
    assert overall.set_index("b").loc["model", "d_c_par"] == pytest.approx(0.0, abs=1e-15)


def test_evaluate_command_writes_tables_and_figure(tmp_path, capsys):
    import json

    from bsm_ml.catalog import write_catalogue
    from bsm_ml.cli import main
    train = synthetic_catalogue(np.random.default_rng(21), n_fields=8, n_per_field=300,
                                b_true=_b_true, psf_e=(0.08, -0.04))
    test = synthetic_catalogue(np.random.default_rng(22), n_fields=8, n_per_field=300,
                               b_true=_b_true, psf_e=(0.08, -0.04))
    write_catalogue(train, tmp_path / "train.parquet")
    write_catalogue(test, tmp_path / "test.parquet")
    model = tmp_path / "gbt.json"
    assert main(["train", str(tmp_path / "train.parquet"), "--model", "gbt", "--features",
                 "mag_w,r_half_arcsec", "-o", str(model)]) == 0
    out = tmp_path / "eval"
    assert main(["evaluate", str(tmp_path / "test.parquet"), str(model), "--bins",
                 "mag_w:4,psf_chi_abs:1", "--n-boot", "50", "--truth", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "c_par over the bins" in printed and "gbt" in printed
    meta = json.loads((out / "evaluate.json").read_text())
    assert [r["b"] for r in meta["overall"]][1] == "gbt"
    assert (out / "evaluate.png").stat().st_size > 0
    assert (out / "evaluate_truth.png").stat().st_size > 0 and "truth_bins" in meta
    assert "per-galaxy residual with the PSF-sign truth" in printed
    response = pd.read_csv(out / "evaluate_response.csv")
    assert list(response["b"]) == ["gbt"] and np.isfinite(response["dm1_pred"]).all()
    assert meta["correction_response"][0]["b"] == "gbt"
    assert main(["evaluate", str(tmp_path / "test.parquet"), str(model), "--bins",
                 "mag_w"]) == 2
    assert "COLUMN:N_BINS" in capsys.readouterr().err


def test_evaluate_on_an_observed_catalogue_prints_undefined_with_reasons(tmp_path, capsys):
    """Without shear-sign and PSF-sign variants (observed data) m, c_psf and the response
    columns are undefined: printed so, with the reason, never as NaN; c_par is defined."""
    from bsm_ml.catalog import write_catalogue
    from bsm_ml.cli import main
    cat = synthetic_catalogue(np.random.default_rng(23), n_fields=4, n_per_field=120,
                              b_true=_b_true, psf_e=(0.08, -0.04))
    write_catalogue(cat, tmp_path / "train.parquet")
    observed = cat[(cat["true_g1"] > 0) & (cat["psf_sign"] == 1) & ~cat["rotated"]].copy()
    observed[["true_g1", "true_g2"]] = np.nan
    observed["psf_sign"] = pd.NA
    write_catalogue(observed, tmp_path / "observed.parquet")
    model = tmp_path / "gbt.json"
    assert main(["train", str(tmp_path / "train.parquet"), "--model", "gbt", "--features",
                 "mag_w,r_half_arcsec", "-o", str(model)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "observed.parquet"), str(model), "--bins",
                 "mag_w:2", "--n-boot", "10"]) == 0
    printed = capsys.readouterr().out
    assert "nan" not in printed.lower()
    assert "undefined: m, m_err, d_m, d_m_err (no shear-sign variants" in printed
    assert "c_psf1, c_psf1_err, c_psf2, c_psf2_err (no PSF-sign variants)" in printed
    assert "T1, T1_err" in printed and "(no +g/-g variants along g1)" in printed


def test_clustered_errors_reduce_to_the_row_errors_for_one_row_per_cluster():
    from bsm_ml.surrogate.loss import binned_null_chi2
    from bsm_ml.validate.evaluate import _clustered_bins
    rng = np.random.default_rng(5)
    x, r = rng.uniform(size=2000), rng.normal(0, 1, 2000)
    ours = _clustered_bins(x, r, np.arange(2000), 4)
    rows = binned_null_chi2(x, r, 4)
    np.testing.assert_allclose(ours["c"], rows["c"], rtol=1e-12)
    np.testing.assert_allclose(ours["sigma"], rows["sigma"] * np.sqrt((rows["n"] - 1) / rows["n"]),
                               rtol=1e-12)
    # Ten identical copies of each row: the clustered error is the error of the distinct rows.
    copies = _clustered_bins(np.repeat(x, 10), np.repeat(r, 10), np.repeat(np.arange(2000), 10),
                             4)
    np.testing.assert_allclose(copies["sigma"], ours["sigma"], rtol=1e-10)


class _TrueBoost:
    def predict(self, cat):
        return _b_true({"mag_w": cat["mag_w"].to_numpy()})


def test_truth_residuals_pass_the_true_boost_and_fail_the_scalar(held_out):
    from bsm_ml.validate.evaluate import truth_residuals
    cat, _, _ = held_out
    overall, binned = truth_residuals(cat, {"scalar": 1.0, "true": _TrueBoost()},
                                      bins={"mag_w": 5}, response=expected_response())
    p = binned.groupby("b")["p"].first()
    assert p["true"] > 1e-3 and p["scalar"] < 1e-10
    t = overall.set_index("b").loc["true"]
    assert abs(t["c_truth"]) < 3 * t["c_truth_err"]


@pytest.fixture(scope="module")
def sheared_pairs():
    rng = np.random.default_rng(31)
    return synthetic_catalogue(rng, n_fields=16, n_per_field=300, shear=(0.01, 0.0),
                               variants=("shear_sign", "rotation"), psf_e=(0.06, 0.0))


def _s1(cat):
    return (cat["psm11"] * cat["p1"]).to_numpy()


def test_correction_response_of_a_boost_that_sees_the_true_shear(sheared_pairs):
    """b = 1 + k g1 / |g|: D = k (g1 / |g|) s1 responds to the true shear only, so
    T1 = k <s1> / (|g| R), M11 = 0 and Delta m1 = -T1 exactly (the response is unchanged)."""
    from bsm_ml.validate.evaluate import correction_response
    cat, k = sheared_pairs, 0.05
    b = 1.0 + k * cat["true_g1"].to_numpy() / 0.01
    out = correction_response(cat, {"scalar": 1.0, "cheat": b}, n_boot=100).iloc[0]
    ns = select(cat, Selection()) & (cat["mcal_type"] == "noshear").to_numpy()
    R = expected_response()
    expected = k * np.mean(_s1(cat)[ns]) / 0.01 / R
    assert abs(out["T1"] / expected - 1) < 0.05
    assert abs(out["M1"]) < 1e-12 and abs(out["Mbar1"]) < 1e-12
    assert np.isnan(out["T2"]) and np.isnan(out["dm2_pred"])     # no g2 variants
    np.testing.assert_allclose(out["dm1"], -out["T1"], rtol=1e-6)
    np.testing.assert_allclose(out["dm1_pred"], out["dm1"], rtol=1e-6)


def test_correction_response_of_a_boost_that_responds_to_chi1(sheared_pairs):
    """b = 1 + k chi1: MetaCalibration sees the response of D = k chi1 s1 as the true shear
    does (M11 = T1 within errors), so only the mean-response term moves m1: Delta m1 ~
    (M11 + M22) / 2 - T1 = -M11 / 2 (M22 = 0: chi1 does not respond to g2)."""
    from bsm_ml.validate.evaluate import correction_response
    cat, k = sheared_pairs, 0.5
    b = 1.0 + k * np.nan_to_num(cat["chi1"].to_numpy())
    out = correction_response(cat, {"scalar": 1.0, "chi": b}, n_boot=100).iloc[0]
    assert abs(out["T1"] - out["M1"]) < 3 * np.hypot(out["T1_err"], out["M1_err"]) + 1e-6
    m22 = 2 * out["Mbar1"] - out["M1"]
    assert abs(m22) < 1e-3 * abs(out["M1"])
    assert abs(out["M1"]) > 10 * out["M1_err"]
    # First order in D: the prediction matches the exact change to O(M^2).
    assert abs(out["dm1_pred"] - out["dm1"]) < 0.05 * abs(out["dm1"])
    assert abs(out["dm1"] + 0.5 * out["M1"]) < 0.1 * abs(out["dm1"])


def _few_heavy_tailed_fields(rng, trend=0.0):
    """Residuals of 24 fields in 4 bins of a field-level column (6 whole fields per bin), each
    field's rows sharing a Student-t (2 dof) offset: the case of the noise_sigma bins."""
    n_fields, rows = 24, 50
    level = rng.permutation(np.repeat(np.arange(4.0), n_fields // 4))
    offset = rng.standard_t(2, n_fields) * rng.uniform(0.2, 5, n_fields)
    field = np.repeat(np.arange(n_fields), rows)
    x = level[field]
    r = offset[field] + rng.normal(0, 1, field.size) + trend * (x - 1.5)
    return x, r, field


def test_sign_flip_p_value_is_calibrated_where_the_chi2_p_value_is_not():
    from bsm_ml.validate.evaluate import _clustered_bins
    rng = np.random.default_rng(7)
    n_sets = 400
    p, p_flip = np.empty(n_sets), np.empty(n_sets)
    for k in range(n_sets):
        res = _clustered_bins(*_few_heavy_tailed_fields(rng), 4, rng=rng, n_flips=199)
        p[k], p_flip[k] = res["p"], res["p_flip"]
    # Under the null, P(p_flip <= 0.05) = 0.05 (exact test): binomial error 0.011 here.
    binomial = np.sqrt(0.05 * 0.95 / n_sets)
    assert abs(np.mean(p_flip <= 0.05) - 0.05) < 3 * binomial
    # The chi^2 p-value rejects far too often with six fields per bin.
    assert np.mean(p <= 0.05) > 0.05 + 5 * binomial
    # And it has power: a trend of 3 per bin (about the field scatter) is found most times
    # (measured: 76% at p <= 0.05 over 200 sets; the chi^2 p-value's level does not hold, so
    # its power is not comparable).
    found = [_clustered_bins(*_few_heavy_tailed_fields(rng, trend=3.0), 4, rng=rng,
                             n_flips=199)["p_flip"] <= 0.05 for _ in range(40)]
    assert np.mean(found) > 0.5
