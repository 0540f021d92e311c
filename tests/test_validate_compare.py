"""Data-trained vs simulation-trained b(x) (bsm_ml.validate.compare, docs/method.md 8).

The scenarios (also used by training/compare_example.py) are synthetic catalogues from
bsm_ml.testing (boost_catalogue, observed_catalogue), with their MetaCalibration copies:

- "null": data and simulations from the same generator, different seeds;
- "population": the observed galaxies are 20% larger and their b_true has a size dependence
  the simulations lack, ``SIZE_TERM(r)`` (positive for small, negative for large galaxies);
- "detector": the observed polarisations carry an extra additive bias ``C_DETECTOR`` along the
  PSF direction (a constant in the PSF frame, so the data-trained b absorbs it as c / s).

"Observed" catalogues are treated strictly as data: their truth columns are dropped.
Expected Delta b per bin is computed from the generator (independently of the code): the
s-weighted bin mean of SIZE_TERM, or C_DETECTOR / <s> (the null condition
sum (chi_par + c - b s) = 0 gives b_data = <b_true>_s + c / <s> in any region).
"""

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from bsm_ml.catalog import write_catalogue
from bsm_ml.cli import main
from bsm_ml.surrogate import GBTBoost
from bsm_ml.surrogate.features import feature_table, psf_frame
from bsm_ml.testing import boost_catalogue, size_term
from bsm_ml.testing import observed_catalogue as observed
from bsm_ml.validate import compare
from bsm_ml.validate.compare import _studentised, studentised_null

SIZE_SCALE = 1.2
#: The observed population's extra b(size) (absent from the simulations).
SIZE_TERM = size_term


def simulation_catalogue(seed: int, n: int) -> pd.DataFrame:
    """Nominal simulations (noshear rows are enough to train on)."""
    return boost_catalogue(np.random.default_rng(seed), n)[0]


def observed_catalogue(case: str, seed: int, n: int, *, c_detector: float = 5e-3,
                       size_amplitude: float = 0.3):
    """The 'observed' catalogue of a scenario (module docstring): bsm_ml.testing's, with all
    five mcal types and the truth columns dropped."""
    rng = np.random.default_rng(seed)
    if case == "population":
        return observed(rng, n, size_scale=SIZE_SCALE,
                        extra_b=lambda r: SIZE_TERM(r, size_amplitude))
    if case == "null":
        return observed(rng, n)
    if case == "detector":
        return observed(rng, n, c_detector=c_detector)
    raise ValueError(f"unknown case {case!r}")


def quick_gbt(features=("mag_w", "r_half_arcsec", "psf_r2_arcsec2", "abs_chi_perp")):
    """Few, short trees on the features b_true depends on, coarse feature bins: cheap refits
    for the tests (with sample weights, scikit-learn's weighted binning thresholds dominate
    the fit time)."""
    return GBTBoost(mode="data", features=features, max_iter=30, learning_rate=0.3,
                    n_iter_no_change=5, min_samples_leaf=2000, max_bins=32)


def _s_weighted_bin_means(cat, feature, rep, values):
    """s-weighted mean of ``values`` (one per row of ``cat``) in the report's bins of
    ``feature``, over the selected noshear rows."""
    from bsm_ml.surrogate.features import training_rows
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


# -- the statistical method on its own --------------------------------------------------------
def test_max_t_null_gives_uniform_p():
    """The max-T null of two independent bootstrap designs, on Gaussian replicates with a
    known correlated covariance (bins of different features overlap): p-values of null
    deltas are uniform (KS), although n_boot = 8 < dimension = 16 (singular bootstrap
    covariance) and the errors are estimated from the replicates."""
    rng = np.random.default_rng(5)
    G, n_boot = 16, 8
    L_d = rng.normal(size=(G, 4)) + 0.5 * np.eye(G, 4) + 0.3
    L_s = rng.normal(size=(G, 4)) * 0.7
    cov_d = L_d @ L_d.T + 0.05 * np.eye(G)
    cov_s = L_s @ L_s.T + 0.05 * np.eye(G)
    ch_d, ch_s = np.linalg.cholesky(cov_d), np.linalg.cholesky(cov_s)
    p = []
    for _ in range(150):
        delta = ch_d @ rng.normal(size=G) + ch_s @ rng.normal(size=G)
        reps_d = (ch_d @ rng.normal(size=(G, n_boot))).T
        reps_s = (ch_s @ rng.normal(size=(G, n_boot))).T
        sd = np.sqrt(reps_d.var(axis=0, ddof=1) + reps_s.var(axis=0, ddof=1))
        null = studentised_null([reps_d, reps_s], 1000, rng).max(axis=1)
        p.append((1 + np.sum(null >= _studentised(delta, sd).max())) / 1001)
    ks = stats.kstest(p, "uniform")
    assert ks.pvalue > 0.01, (ks, np.quantile(p, [0.05, 0.5, 0.95]))
    # without the re-estimated errors (a Gaussian reference for a t-like statistic) the
    # small p-values would be too frequent; with them the 5% tail holds about 5%
    assert 0.01 < np.mean(np.array(p) < 0.05) < 0.12


# -- the three scenarios ----------------------------------------------------------------------
N_FAST = 40_000


@pytest.fixture(scope="module")
def sim_fast():
    return simulation_catalogue(101, N_FAST)


def test_null_no_significant_difference(sim_fast):
    """Same generator, different seeds: no significant difference, p not tiny, no feature
    flagged; the data-trained model leaves c_par ~ 0 on the data and so does the
    simulation-trained one (within 4 sigma)."""
    ps = []
    for seed in (11, 12):
        rep = compare(observed_catalogue("null", seed, N_FAST), sim_fast, model=quick_gbt(),
                      n_boot=10, seed=seed, n_mc=2000)
        ps.append(rep.p_value)
        print(f"null seed {seed}: p = {rep.p_value:.3f}, T = {rep.statistic:.2f}")
        assert rep.p_value > 0.01 and rep.p_global > 0.01 and rep.features_driving == []
        c = rep.additive_bias.set_index("b")
        for name in ("data model", "sim model"):
            assert abs(c.loc[name, "c_par"]) < 4 * c.loc[name, "c_par_err"]
    print("null p-values", ps)


def test_population_mismatch_flags_size(sim_fast):
    """Larger observed galaxies with an extra b(size) (amplitude 0.6 for power at 4e4
    galaxies): Delta b is significant in the size bins where SIZE_TERM is large, has its
    sign, agrees with it within the errors, and the size feature drives the difference."""
    amplitude = 0.6
    data = observed_catalogue("population", 21, N_FAST, size_amplitude=amplitude)
    rep = compare(data, sim_fast, model=quick_gbt(), n_boot=10, seed=21, n_mc=2000)
    print(rep.summary())
    t = rep.table[rep.table["feature"] == "r_half_arcsec"]
    expected = _s_weighted_bin_means(data, "r_half_arcsec", rep,
                                     SIZE_TERM(data["r_half_arcsec"].to_numpy(), amplitude))
    pull = (t["delta"].to_numpy() - expected) / t["delta_err"].to_numpy()
    print("r_half bins: delta", t["delta"].round(3).tolist(), "expected",
          np.round(expected, 3).tolist(), "pull", np.round(pull, 2).tolist())
    assert rep.p_value < 0.01
    assert {"r_half_arcsec", "T_ratio"} & set(rep.features_driving[:1])
    assert np.all(np.abs(pull) < 4)
    strong = np.abs(expected) > 5 * t["delta_err"].to_numpy()
    assert strong.any()
    assert np.all(np.sign(t["delta"].to_numpy()[strong]) == np.sign(expected[strong]))
    assert t["significant"].to_numpy()[strong].any()


def test_detector_bias_absorbed_by_data_model(sim_fast):
    """An additive bias along the PSF in the data: b_data - b_sim is significant globally,
    positive in (nearly) every bin and in every significant one, equal to c / <s> within
    errors; c_par(b_sim) on the data is c_detector, c_par(b_data) ~ 0; the report says the
    data-trained model absorbs it."""
    c_det = 1e-2
    data = observed_catalogue("detector", 31, N_FAST, c_detector=c_det)
    rep = compare(data, sim_fast, model=quick_gbt(), n_boot=10, seed=31, n_mc=2000)
    print(rep.summary())
    assert rep.p_value < 0.01
    bins = rep.table
    assert rep.global_delta["significance"] > 4
    assert np.mean(bins["delta"] > 0) > 0.8
    assert np.all(bins.loc[bins["significant"], "delta"] > 0)
    pull = (bins["delta"] - c_det / bins["s_mean"]) / bins["delta_err"]
    print("pulls of delta against c/<s>", pull.round(2).tolist())
    assert np.all(np.abs(pull) < 4)
    c = rep.additive_bias.set_index("b")
    assert abs(c.loc["data model", "c_par"]) < 3 * c.loc["data model", "c_par_err"]
    assert abs(c.loc["sim model", "c_par"] - c_det) < 4 * c.loc["sim model", "c_par_err"]
    assert c.loc["sim model", "c_par"] > 5 * c.loc["sim model", "c_par_err"]
    assert "data-trained model absorbs it" in rep.summary()


# -- CLI ----------------------------------------------------------------------------------------
def test_cli_end_to_end(tmp_path, sim_fast, capsys):
    data = observed_catalogue("detector", 41, 12_000, c_detector=1e-2)
    paths = {k: tmp_path / f"{k}.parquet" for k in ("data", "sim")}
    write_catalogue(data, paths["data"])
    write_catalogue(sim_fast.iloc[:12_000], paths["sim"])
    feats = "mag_w,r_half_arcsec,psf_r2_arcsec2,abs_chi_perp"
    for k in ("data", "sim"):
        assert main(["train", str(paths[k]), "--model", "gbt", "--features", feats,
                     "-o", str(tmp_path / f"{k}.json")]) == 0
    capsys.readouterr()
    out = tmp_path / "report"
    args = ["compare", str(tmp_path / "data.json"), str(tmp_path / "sim.json"),
            str(paths["data"]), "--n-boot", "3", "-o", str(out)]
    assert main(args + ["--data-train", str(paths["data"]),
                        "--sim-train", str(paths["sim"])]) == 0
    printed = capsys.readouterr().out
    assert "refit bootstrap" in printed and "c_par" in printed and "r_half_arcsec" in printed
    assert "data hash" not in printed        # the training catalogues are the models' own
    for name in ("compare_report.md", "compare_table.csv", "compare_b.png",
                 "compare_significance.png"):
        assert (out / name).stat().st_size > 0
    assert "![" in (out / "compare_report.md").read_text()
    # without training data: evaluation-row errors, said so
    assert main(args[:-2]) == 0
    printed = capsys.readouterr().out
    assert "evaluation bootstrap" in printed and "lower bounds" in printed
    # bad input: only one training catalogue
    assert main(args + ["--data-train", str(paths["data"])]) == 2
    assert "--sim-train" in capsys.readouterr().err


def test_bad_input(sim_fast):
    with pytest.raises(ValueError, match="mode='data'"):
        compare(sim_fast, sim_fast, model=GBTBoost(mode="simulation"))
    with pytest.raises(ValueError, match="n_boot"):
        compare(sim_fast, sim_fast, model=quick_gbt(), n_boot=1)
    with pytest.raises(ValueError, match="model must be"):
        compare(sim_fast, sim_fast, model="forest")


# -- slow: p uniform over seeds, realistic amplitudes ---------------------------------------
@pytest.mark.slow
def test_null_p_uniform_over_seeds():
    """20 null comparisons (data and simulations both drawn anew; all safe features, 41
    stacked bins, n_boot = 10): the p-values are consistent with uniform (KS p > 0.01)."""
    ps = []
    for seed in range(20):
        rep = compare(observed_catalogue("null", 1000 + seed, 60_000),
                      simulation_catalogue(2000 + seed, 60_000), model=quick_gbt(None),
                      n_boot=10, seed=seed, n_mc=2000)
        ps.append((rep.p_value, rep.p_global))
    for k, name in enumerate(("overall", "global")):
        p = [x[k] for x in ps]
        ks = stats.kstest(p, "uniform")
        print(f"null {name} p-values", np.round(sorted(p), 3).tolist(), "KS p", ks.pvalue)
        assert ks.pvalue > 0.01


@pytest.mark.slow
@pytest.mark.parametrize("case", ["population", "detector"])
def test_realistic_amplitudes(case):
    """The model of training/compare_example.py (all safe features, default trees with 64
    feature bins, n_boot = 20), the size term at amplitude 0.3 and the detector bias at 5e-3,
    2e5 observed and simulated galaxies (at 1e5 both were detected only at p = 0.03-0.05 in
    one realisation: the power is marginal there): both differences detected at p < 0.01,
    the offset also by p_global."""
    data = observed_catalogue(case, 51, 200_000)
    rep = compare(data, simulation_catalogue(52, 200_000), model=GBTBoost(max_bins=64),
                  n_boot=20, seed=5)
    print(rep.summary())
    assert rep.p_value < 0.01
    if case == "population":
        assert {"r_half_arcsec", "T_ratio"} & set(rep.features_driving[:2])
    else:
        assert rep.p_global < 0.001
        c = rep.additive_bias.set_index("b")
        assert c.loc["sim model", "c_par"] > 3 * c.loc["sim model", "c_par_err"]
