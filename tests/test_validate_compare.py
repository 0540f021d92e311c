"""The data's b(x) against a simulation-trained one (bsm_ml.validate.compare, docs/method.md 8).

The statistics are checked on their own first (clustered ratio errors against an independent
Monte Carlo; the simulated max-T null and its analytic tail against Gaussian nulls),
then end to end on synthetic catalogues of bsm_ml.testing:

- "null": data and simulations from the same generator, different seeds;
- "population": the observed galaxies are 20% larger and their b_true has a size dependence
  the simulations lack, ``size_term(r)`` (positive for small, negative for large galaxies);
- "detector": the observed polarisations carry an extra additive bias c along the PSF
  direction (a constant in the PSF frame, so the data's b is larger by c / s).

Expected Delta b per bin is computed from the generator (independently of the code): the
s-weighted bin mean of the size term, or c / <s> (the null condition
sum (chi_par + c - b s) = 0 gives b_data = <b_true>_s + c / <s> in any region).

Calibration (null rejection rate over 100 pairs) and power are slow tests; the default suite
runs the statistics on Gaussian draws and one small catalogue pair per case.
"""

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from bsm_ml.catalog import write_catalogue
from bsm_ml.cli import main
from bsm_ml.surrogate import GBTBoost, save
from bsm_ml.surrogate.features import feature_table, psf_frame, training_rows
from bsm_ml.testing import boost_catalogue, observed_catalogue, size_term
from bsm_ml.validate import compare, compare_models
from bsm_ml.validate.comparison import (
    SmoothBasis,
    projection_estimate,
    ratio_estimate,
    simulated_or_tail,
    smooth_test,
    studentised,
    studentised_null,
    tail_p,
)

FEATURES = ("mag_w", "r_half_arcsec", "psf_r2_arcsec2", "abs_chi_perp")
N_FAST = 15_000


def quick_gbt(features=FEATURES):
    """Few, short trees on the features b_true depends on: cheap fits."""
    return GBTBoost(mode="data", features=features, max_iter=30, learning_rate=0.3,
                    n_iter_no_change=5, min_samples_leaf=500)


def observed(case: str, seed: int, n: int, amplitude: float = 0.6, c_detector: float = 3e-2):
    """The observed catalogue of a case (module docstring)."""
    rng = np.random.default_rng(seed)
    if case == "population":
        return observed_catalogue(rng, n, size_scale=1.2,
                                  extra_b=lambda r: size_term(r, amplitude))
    if case == "detector":
        return observed_catalogue(rng, n, c_detector=c_detector)
    if case == "null":
        return observed_catalogue(rng, n)
    raise ValueError(case)


def scenario(case: str, seed: int, n: int, **kw):
    """(observed, simulated) catalogues of a case (module docstring)."""
    return observed(case, seed, n, **kw), boost_catalogue(np.random.default_rng(seed + 1), n)[0]


@pytest.fixture(scope="module")
def sim_fast():
    """The nominal simulations and the model trained on them, shared by the fast cases."""
    sim = boost_catalogue(np.random.default_rng(101), N_FAST)[0]
    return sim, quick_gbt().fit_catalogue(sim)


def compare_fast(case, seed, sim_fast, **kw):
    data = observed(case, seed, N_FAST, **kw)
    sim, model_s = sim_fast
    rep = compare_models(quick_gbt().fit_catalogue(data), model_s, data, sim_catalogue=sim, seed=seed,
                         n_mc=1000)
    print(rep.summary())
    return data, rep


def s_weighted_bin_means(cat, feature, rep, values):
    """s-weighted mean of ``values`` (one per row of ``cat``) in the report's bins of
    ``feature``, over the selected noshear rows."""
    sel = training_rows(cat)
    t = rep.table[rep.table["feature"] == feature]
    x = feature_table(cat[sel], (feature,))[:, 0]
    _, _, s = psf_frame(*(cat[c].to_numpy(float)[sel] for c in ("chi1", "chi2", "psm11",
                                                                "psm22", "p1", "p2")))
    edges = np.append(t["lo"].to_numpy(), t["hi"].iloc[-1])
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(t) - 1)
    w = np.where(s > 0, s, 0.0)
    return (np.bincount(idx, weights=w * np.asarray(values)[sel], minlength=len(t))
            / np.bincount(idx, weights=w, minlength=len(t)))


# -- the statistics on their own ----------------------------------------------------------------
def test_ratio_estimate_error_matches_monte_carlo():
    """The clustered error of R = sum Y / sum S from one draw of 40 units, averaged over
    draws, equals the scatter of R over 3000 independent draws (within 4%, ~3.5 sigma of
    that comparison), for both entries and their covariance (6%)."""
    rng = np.random.default_rng(1)

    def draw():
        S = rng.gamma(4.0, 1.0, (40, 1)) * [1.0, 0.5]
        Y = 1.3 * S + rng.normal(0, 1, (40, 1)) * [1.0, 0.8] + rng.normal(0, 0.3, (40, 2))
        return Y, S

    R, var, cov = [], [], []
    for _ in range(3000):
        r, u = ratio_estimate(*draw())
        R.append(r)
        var.append(np.sum(u**2, axis=0))
        cov.append(np.sum(u[:, 0] * u[:, 1]))
    R = np.array(R)
    np.testing.assert_allclose(np.mean(var, axis=0), R.var(axis=0), rtol=0.04)
    assert np.mean(cov) == pytest.approx(np.cov(R.T)[0, 1], rel=0.06)


def test_max_t_null_gives_uniform_p_and_its_tail_bounds_it():
    """Two catalogues of 20 and 40 units with unequal variances, 16 correlated entries; the
    delta is the sum of the units' noise and its error is estimated from the same units (as
    for a ratio, ``ratio_estimate``): p-values of the max-T test are uniform (KS p > 0.01) and
    reject 5% at 0.05 within 2.5 binomial sigma; the analytic Bonferroni tail is never below
    the simulated p where the simulation resolves it."""
    rng = np.random.default_rng(5)
    G = 16
    mix = [rng.normal(size=(4, G)) + 0.3 for _ in range(2)]
    scale = [rng.gamma(3.0, 1.0, (n, 1)) for n in (20, 40)]
    p, bound = [], []
    for _ in range(200):
        eps = [sc * (rng.normal(size=(len(sc), 4)) @ m + 0.5 * rng.normal(size=(len(sc), G)))
               for sc, m in zip(scale, mix)]
        delta = sum(e.sum(axis=0) for e in eps)
        u = [(e - e.mean(axis=0)) * np.sqrt(len(e) / (len(e) - 1)) for e in eps]
        var = sum(np.sum(x**2, axis=0) for x in u)
        dof = 3 * var**2 / sum(np.sum(x**4, axis=0) for x in u)
        T = studentised(delta, np.sqrt(var)).max()
        null = studentised_null(u, 1000, rng).max(axis=1)
        bonf = np.sum(tail_p(T, dof))
        p.append(float(simulated_or_tail(T, null, bonf)[0]))
        bound.append(((1 + np.sum(null >= T)) / 1001, bonf))
    p = np.array(p)
    print("rejection at 0.05", np.mean(p < 0.05), "KS", stats.kstest(p, "uniform").pvalue)
    assert stats.kstest(p, "uniform").pvalue > 0.01
    sigma = np.sqrt(0.05 * 0.95 / p.size)
    assert abs(np.mean(p < 0.05) - 0.05) < 2.5 * sigma, np.mean(p < 0.05)
    sim, bonf = np.array(bound).T
    resolved = sim > 0.02
    assert np.all(bonf[resolved] >= 0.9 * sim[resolved])


def test_analytic_tail_reaches_small_p():
    """A 12-sigma entry among 20 independent ones: the simulated null (2000 draws) cannot go
    below 1/2001, the reported p is the Bonferroni tail, which for independent entries is
    within 1% of the exact P(max |t| >= T) = 1 - (1 - p_1)^G."""
    dof = np.full(20, 60.0)
    T = 12.0
    null = np.abs(np.random.default_rng(2).standard_t(60.0, (2000, 20))).max(axis=1)
    p = float(simulated_or_tail(T, null, np.sum(tail_p(T, dof)))[0])
    exact = 1 - (1 - tail_p(T, 60.0)) ** 20
    assert p < 1e-12
    assert p == pytest.approx(exact, rel=0.01)


def test_smooth_basis_is_legendre_of_the_data_rank():
    """Column 0 is 1, then P_1(q), P_2(q) of each feature with q the mid-rank in [-1, 1]:
    uniform on the data (mean 0, <q^2> = 1/3, <P_2> = 0) and +-1 beyond the data's extremes."""
    F = np.random.default_rng(3).lognormal(size=(20_000, 2))
    basis = SmoothBasis.of(F, 2)
    X = basis.design(F)
    assert X.shape == (20_000, 5) and np.all(X[:, 0] == 1)
    np.testing.assert_allclose(X[:, 1:3].mean(axis=0), 0, atol=1e-3)
    np.testing.assert_allclose((X[:, 1:3] ** 2).mean(axis=0), 1 / 3, atol=1e-3)
    np.testing.assert_allclose(X[:, 3:5].mean(axis=0), 0, atol=1e-3)
    out = basis.design(np.array([[-1.0, 1e9]]))
    np.testing.assert_allclose(out[0], [1, -1, 1, 1, 1])


def _regression_units(rng, n_units, n_per, beta, x_shift=0.0):
    """Rows in units with a unit-level noise term (clustered): e = s (X beta) + noise."""
    unit = np.repeat(np.arange(n_units), n_per)
    x = rng.uniform(0, 1, unit.size) + x_shift
    s = rng.gamma(3.0, 0.02, unit.size)
    noise = rng.normal(0, 0.3, unit.size) + rng.normal(0, 0.1, n_units)[unit]
    e = s * (beta[0] + beta[1] * (x - 0.5)) + noise
    return x[:, None], e, s, unit


def test_projection_estimate_is_weighted_least_squares_with_clustered_errors():
    """beta equals the least-squares fit of e on s X (an independent lstsq), and the
    clustered covariance sum psi psi^T, averaged over 600 draws of 30 units, equals the
    scatter of beta over the draws (within 15%: 6% is the comparison's one-sigma error)."""
    rng = np.random.default_rng(4)
    betas, covs = [], []
    for k in range(600):
        x, e, s, unit = _regression_units(rng, 30, 40, (0.1, 0.4))
        X = np.column_stack([np.ones(len(x)), x[:, 0] - 0.5])
        beta, psi = projection_estimate(X, e, s, unit, 30)
        if k == 0:
            ref = np.linalg.lstsq(X * s[:, None], e, rcond=None)[0]
            np.testing.assert_allclose(beta, ref, rtol=1e-10)
        betas.append(beta)
        covs.append(psi.T @ psi)
    np.testing.assert_allclose(np.mean(covs, axis=0).diagonal(), np.cov(np.array(betas).T)
                               .diagonal(), rtol=0.15)


def test_smooth_test_null_is_uniform_and_sees_a_trend_as_expected():
    """Two catalogues of 25 and 40 units with the same b (beta) and differently distributed
    x (the simulation's shifted by 0.2: the same function, other rows): the p-values of the
    smooth test are uniform (KS p > 0.01), reject 5% at 0.05 within 2.5 binomial sigma. With
    a linear difference in the data, W is K + lambda within 4 of its sigma sqrt(2K + 4
    lambda), lambda = A^2 / var(the difference's slope) from the draws' own covariance."""
    rng = np.random.default_rng(6)
    p = []
    for _ in range(150):
        data = _regression_units(rng, 25, 60, (0.1, 0.4))
        sim = _regression_units(rng, 40, 60, (0.1, 0.4), x_shift=0.2)
        p.append(smooth_test(*data[:3], data[3], 25, sim[:3] + (sim[3], 40), degree=1,
                             n_mc=300, rng=rng)["p"])
    p = np.array(p)
    print("smooth test, rejection at 0.05", np.mean(p < 0.05), "KS",
          stats.kstest(p, "uniform").pvalue)
    assert stats.kstest(p, "uniform").pvalue > 0.01
    assert abs(np.mean(p < 0.05) - 0.05) < 2.5 * np.sqrt(0.05 * 0.95 / p.size)
    A = 1.2
    data = _regression_units(rng, 100, 200, (0.1, 0.4 + A))
    sim = _regression_units(rng, 100, 200, (0.1, 0.4))
    out = smooth_test(*data[:3], data[3], 100, sim[:3] + (sim[3], 100), degree=1, n_mc=300,
                      rng=rng)
    # the slope in x: the rank basis of uniform x is q = 2 (x - 0.5), so the slope in the
    # orthonormal basis is recovered by refitting on x directly, an independent route
    X = np.column_stack([np.ones(len(data[0])), data[0][:, 0] - 0.5])
    Xs = np.column_stack([np.ones(len(sim[0])), sim[0][:, 0] - 0.5])
    bd, pd_ = projection_estimate(X, data[1], data[2], data[3], 100)
    bs, ps_ = projection_estimate(Xs, sim[1], sim[2], sim[3], 100)
    lam = A**2 / (pd_.T @ pd_ + ps_.T @ ps_)[1, 1]
    K = out["K"]
    print("W", out["W"], "expected", K + lam, "+-", np.sqrt(2 * K + 4 * lam))
    assert K == 2 and abs(out["W"] - (K + lam)) < 4 * np.sqrt(2 * K + 4 * lam)
    assert out["p"] < 1e-6


def _units_3(rng, n_units, n_per, coef):
    """Clustered rows with three uniform features: e = s (c_0 + sum_j c_j (x_j - 0.5)) +
    noise (``_regression_units`` with more features)."""
    unit = np.repeat(np.arange(n_units), n_per)
    x = rng.uniform(0, 1, (unit.size, 3))
    s = rng.gamma(3.0, 0.02, unit.size)
    noise = rng.normal(0, 0.3, unit.size) + rng.normal(0, 0.1, n_units)[unit]
    e = s * (coef[0] + (x - 0.5) @ np.asarray(coef[1:])) + noise
    return x, e, s, unit


def test_selected_smooth_test_null_is_uniform():
    """Same b on both sides (25 and 40 units, three features): the p-values of the selected
    smooth test (the Schwarz rule applied to every null draw) and of the min-p one are
    uniform (KS p > 0.01) and reject 5% at 0.05 within 2.5 binomial sigma; under the null
    the rule mostly picks the constant (the log n penalty)."""
    rng = np.random.default_rng(8)
    p, picks = [], []
    for _ in range(150):
        data = _units_3(rng, 25, 60, (0.1, 0.4, 0.0, -0.2))
        sim = _units_3(rng, 40, 60, (0.1, 0.4, 0.0, -0.2))
        out = smooth_test(*data[:3], data[3], 25, sim[:3] + (sim[3], 40), degree=1, n_mc=300,
                          rng=rng, names=("x1", "x2", "x3"))
        p.append((out["selected"]["p"], out["min_p"]["p"]))
        picks.append(out["selected"]["model"])
    for name, pk in zip(("selected", "min-p"), np.array(p).T):
        print(name, "rejection at 0.05", np.mean(pk < 0.05), "KS",
              stats.kstest(pk, "uniform").pvalue)
        assert stats.kstest(pk, "uniform").pvalue > 0.01
        assert abs(np.mean(pk < 0.05) - 0.05) < 2.5 * np.sqrt(0.05 * 0.95 / pk.size)
    print("constant picked", picks.count("constant"))
    assert picks.count("constant") > 0.8 * len(picks)


def test_selected_smooth_test_picks_the_feature_and_its_wald():
    """A slope A in x2 only: the rule picks x2, and the statistic is the Wald statistic of
    the two-column model (1, x2) computed here by hand on the raw x2 (the rank basis of a
    uniform feature spans nearly the same functions: within 3%); its p is below 1e-6 and below
    the full smooth test's (4 components for the same noncentrality); the min-p test takes x2's
    model too. An offset alone: the rule picks the constant."""
    rng = np.random.default_rng(9)
    A = 1.0
    data = _units_3(rng, 100, 200, (0.1, 0.4, A, -0.2))
    sim = _units_3(rng, 100, 200, (0.1, 0.4, 0.0, -0.2))
    out = smooth_test(*data[:3], data[3], 100, sim[:3] + (sim[3], 100), degree=1, n_mc=300,
                      rng=rng, names=("x1", "x2", "x3"))
    sel = out["selected"]
    cols = [np.column_stack([np.ones(len(x)), x[:, 1] - 0.5]) for x in (data[0], sim[0])]
    bd, pd_ = projection_estimate(cols[0], data[1], data[2], data[3], 100)
    bs, ps_ = projection_estimate(cols[1], sim[1], sim[2], sim[3], 100)
    diff = bd - bs
    W = float(diff @ np.linalg.solve(pd_.T @ pd_ + ps_.T @ ps_, diff))
    print("selected", sel, "by hand W", W, "full", out["W"], out["p"])
    assert sel["model"] == "x2" and sel["K"] == 2
    assert sel["W"] == pytest.approx(W, rel=0.03)
    assert sel["p"] < 1e-6 and sel["p"] < out["p"]
    assert out["min_p"]["model"] == "x2" and out["min_p"]["p"] < out["p"]
    data = _units_3(rng, 100, 200, (0.1 + 3.0, 0.4, 0.0, -0.2))
    out = smooth_test(*data[:3], data[3], 100, sim[:3] + (sim[3], 100), degree=1, n_mc=300,
                      rng=rng, names=("x1", "x2", "x3"))
    assert out["selected"]["model"] == "constant" and out["selected"]["p"] < 1e-6


# -- end to end on small catalogues -----------------------------------------------------------
def test_null_no_significant_difference(sim_fast):
    """Same generator, different seeds: no significant difference, p not tiny, no feature
    flagged; c_par of both models on the data within 4 sigma of zero; the power line and the
    error method are stated. (``compare`` itself: both models trained here.)"""
    rep = compare(observed("null", 11, N_FAST), sim_fast[0], model=quick_gbt(), seed=11,
                  n_mc=1000)
    print(rep.summary())
    assert rep.p_value > 0.01 and rep.p_global > 0.01 and rep.features_driving == []
    assert rep.error_method == "catalogues" and "minimum detectable" in rep.summary()
    c = rep.additive_bias.set_index("b")
    for name in ("data model", "sim model"):
        assert abs(c.loc[name, "c_par"]) < 4 * c.loc[name, "c_par_err"]


def test_population_mismatch_flags_size(sim_fast):
    """Larger observed galaxies with an extra b(size) of amplitude 1.2: Delta b agrees with
    the s-weighted size term in every size bin within 4 sigma, is significant where the term
    is large (5 sigma), and the size feature drives the difference."""
    amplitude = 1.2
    data, rep = compare_fast("population", 21, sim_fast, amplitude=amplitude)
    t = rep.table[rep.table["feature"] == "r_half_arcsec"]
    expected = s_weighted_bin_means(data, "r_half_arcsec", rep,
                                    size_term(data["r_half_arcsec"].to_numpy(), amplitude))
    pull = (t["delta"].to_numpy() - expected) / t["delta_err"].to_numpy()
    print("r_half bins: delta", t["delta"].round(3).tolist(), "expected",
          np.round(expected, 3).tolist(), "pull", np.round(pull, 2).tolist())
    assert np.all(np.abs(pull) < 4)
    strong = np.abs(expected) > 5 * t["delta_err"].to_numpy()
    assert strong.any() and t["significant"].to_numpy()[strong].all()
    assert rep.p_value < 1e-4
    assert {"r_half_arcsec", "T_ratio"} & set(rep.features_driving[:1])


def test_detector_bias_seen_as_offset(sim_fast):
    """An additive bias c along the PSF in the data: Delta b = c / <s> in every entry within
    4 sigma, positive in every significant one, the global offset beyond 1e-6 (the analytic
    tail: no simulated null reaches that), c_par(b_sim) on the data is c."""
    c_det = 3e-2
    data, rep = compare_fast("detector", 31, sim_fast, c_detector=c_det)
    bins = rep.table
    pull = (bins["delta"] - c_det / bins["s_mean"]) / bins["delta_err"]
    print("pulls of delta against c/<s>", pull.round(2).tolist())
    assert np.all(np.abs(pull) < 4)
    assert np.all(bins.loc[bins["significant"], "delta"] > 0)
    assert rep.p_global < 1e-6 and rep.p_value < 1e-6
    c = rep.additive_bias.set_index("b")
    assert abs(c.loc["sim model", "c_par"] - c_det) < 4 * c.loc["sim model", "c_par_err"]
    assert "data-trained model absorbs it" in rep.summary()


def test_data_only_and_power_warning():
    """A shipped simulation model without its catalogue: the data side's errors remain, the
    report says the model's error is left out; asked for a Delta b below its reach, it warns
    with the minimum detectable Delta b, which scales as the errors."""
    data, sim = scenario("null", 41, 4000)
    model_s = quick_gbt().fit_catalogue(sim)
    rep = compare_models(None, model_s, data, n_mc=500, delta_b=0.01)
    assert rep.error_method == "data only"
    assert np.all(rep.table["b_data_err"] > 0) and np.all(rep.table["b_sim_err"] == 0)
    text = rep.summary()
    assert "not included" in text and "WARNING: this sample has no power for Delta b = 0.01" \
        in text
    g = rep.table.iloc[0]
    assert rep.min_detectable["global"] == pytest.approx(
        (stats.norm.ppf(0.995) + stats.norm.ppf(0.8)) * g["delta_err"])
    assert "WARNING" not in compare_models(None, model_s, data, n_mc=500, delta_b=5.0).summary()


def test_chi_par_feature_is_not_binned():
    """A simulation-mode model with chi_par among its features (trained with per-galaxy truth)
    is compared on bins of its other features only: bins of chi_par would select on the
    galaxy's own shape, where sum t / sum s is not b (on a null pair they gave p ~ 1e-22)."""
    data = observed("null", 71, 4000)
    sim = boost_catalogue(np.random.default_rng(72), 4000, truth_noise=0.01)[0]
    model_s = GBTBoost(mode="simulation", features=("r_half_arcsec", "chi_par"), max_iter=20,
                       min_samples_leaf=500).fit_catalogue(sim)
    rep = compare_models(None, model_s, data, sim_catalogue=sim, n_mc=500)
    assert set(rep.table["feature"]) == {"all", "r_half_arcsec"}
    assert "not binned" in rep.summary()
    assert rep.p_value > 0.01


def test_cli_end_to_end(tmp_path, capsys):
    data, sim = scenario("detector", 51, 4000)
    paths = {k: tmp_path / f"{k}.parquet" for k in ("data", "sim")}
    write_catalogue(data, paths["data"])
    write_catalogue(sim, paths["sim"])
    save(quick_gbt().fit_catalogue(data), tmp_path / "data.json")
    save(quick_gbt().fit_catalogue(sim), tmp_path / "sim.json")
    out = tmp_path / "report"
    args = ["compare", str(tmp_path / "data.json"), str(tmp_path / "sim.json"),
            str(paths["data"]), "-o", str(out), "--n-boot", "20"]
    assert main(args + ["--sim-train", str(paths["sim"])]) == 0
    printed = capsys.readouterr().out
    assert "errors: catalogues" in printed and "c_par" in printed and "r_half_arcsec" in printed
    assert "data hash" not in printed        # the training catalogue is the model's own
    assert "nan" not in printed.lower() and "undefined" in printed   # the "all" row's mean
    assert "nan" not in (out / "compare_report.md").read_text().lower()
    for name in ("compare_report.md", "compare_table.csv", "compare_b.png",
                 "compare_significance.png"):
        assert (out / name).stat().st_size > 0
    assert "![" in (out / "compare_report.md").read_text()
    assert len(pd.read_csv(out / "compare_table.csv")) > 10
    # without the simulation catalogue: said so
    assert main(args + ["--delta-b", "0.001"]) == 0
    printed = capsys.readouterr().out
    assert "errors: data only" in printed and "not included" in printed and "WARNING" in printed


def test_bad_input():
    data, sim = scenario("null", 61, 3000)
    with pytest.raises(ValueError, match="mode='data'"):
        compare(data, sim, model=GBTBoost(mode="simulation"))
    with pytest.raises(ValueError, match="model must be"):
        compare(data, sim, model="forest")
    model = quick_gbt().fit_catalogue(sim)
    for kw, match in ((dict(alpha=1.5), "alpha"), (dict(n_mc=10), "n_mc"),
                      (dict(delta_b=-1.0), "delta_b"), (dict(n_boot=1), "n_boot")):
        with pytest.raises(ValueError, match=match):
            compare_models(None, model, data, **kw)


# -- slow: calibration and power at science sizes ------------------------------------------
@pytest.mark.slow
def test_null_rejection_rate_over_100_pairs():
    """100 null pairs of 1e4 rows (training/compare_power.py's design): rejection at 0.05 is
    5% within 2.5 binomial sigma, for p_value (the min-p smooth test), p_global and p_bins (max-T),
    and all are uniform (KS)."""
    ps = []
    for i in range(100):
        data, sim = scenario("null", 3000 + 2 * i, 10_000)
        data = data[data["mcal_type"] == "noshear"]
        rep = compare(data, sim, model=quick_gbt(), seed=i, n_mc=2000)
        ps.append((rep.p_value, rep.p_global, rep.p_bins))
    ps = np.array(ps)
    sigma = np.sqrt(0.05 * 0.95 / len(ps))
    for k, name in enumerate(("overall", "global", "bins")):
        rate = np.mean(ps[:, k] < 0.05)
        print(name, "rejection at 0.05", rate, "KS p", stats.kstest(ps[:, k], "uniform").pvalue)
        assert abs(rate - 0.05) < 2.5 * sigma
        assert stats.kstest(ps[:, k], "uniform").pvalue > 0.01


@pytest.mark.slow
def test_size_mismatch_at_3e5():
    """Two catalogues of 3e5 rows, the data's b with an extra 0.6 (r_half - 0.3") over
    r_half 0.1-0.7", the default trees: the size feature drives a difference at p < 1e-6 or
    the report's minimum detectable Delta b in the size bins is above the injected one (the
    sample cannot see it), never a non-significant verdict with a claimed power."""
    kw = dict(r_half_range=(0.1, 0.7))
    data = observed_catalogue(np.random.default_rng(70), 300_000,
                              extra_b=lambda r: 0.6 * (r - 0.3), **kw)
    sim = boost_catalogue(np.random.default_rng(71), 300_000, **kw)[0]
    rep = compare(data, sim, seed=7)
    print(rep.summary())
    t = rep.table[rep.table["feature"] == "r_half_arcsec"]
    expected = s_weighted_bin_means(data, "r_half_arcsec", rep,
                                    0.6 * (data["r_half_arcsec"].to_numpy() - 0.3))
    assert np.all(np.abs(t["delta"].to_numpy() - expected) < 4 * t["delta_err"].to_numpy())
    detectable = np.abs(expected) > t["mde"].to_numpy()
    if detectable.any():
        assert rep.p_bins < 1e-6 and t["significant"].to_numpy()[detectable].all()
