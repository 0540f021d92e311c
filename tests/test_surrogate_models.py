"""The b_sm(x) models recover a known smooth b_true(x) and null the additive bias in bins of
every feature, where the scalar b_sm fails; tree internals; modes; determinism.

Recovery metric: the error of the correction relative to the part of it a constant cannot
capture, ``rel = rms((b - b_true) s) / rms((b_true - b0) s)`` with b0 the best constant in that
norm (so rel >= 1 for any scalar). Weighting by s is what matters for the additive bias (b is
unconstrained, and irrelevant, where s -> 0); it is ``bsm_ml.testing.recovery``. The synthetic
catalogue (``bsm_ml.testing.boost_catalogue``) has b_true varying by rms ~0.34 with s ~ 0.03
against shape noise 0.26 (the power argument is in its docstring). Residual bias: 20 quantile
bins per feature, chi^2 with p > 0.001 required
on the training catalogue (the use case: a data-trained model corrects the catalogue it was
trained on) and on an independent catalogue of the same size (generalisation). On the
independent catalogue the model's own error, learnt from a training catalogue as noisy as the
test one, adds to the test noise; at 2e5 rows we still require p > 0.001 with the test errors
alone, at 1e6 rows (slow) with the errors of both catalogues (sigma^2 doubled), because the
held-out residual then becomes detectable (measured chi^2 ~ 60 for 20 bins in the worst
feature with the test errors alone).
"""

import warnings

import numpy as np
import pytest
from scipy import stats

from bsm_ml.surrogate import GBTBoost, NNBoost
from bsm_ml.surrogate.base import ModelOutputError
from bsm_ml.surrogate.features import SAFE_FEATURES, feature_table, null_target, training_rows
from bsm_ml.testing import boost_catalogue, recovery

#: features b_true depends on (through them or a correlated one): the scalar must fail there
DEPENDS = ("mag_w", "r_half_arcsec", "psf_r2_arcsec2", "abs_chi_perp")


def check_recovery(model, n, rel_max, heldout_var_factor=1.0):
    train, b_train = boost_catalogue(np.random.default_rng(100), n)
    test, b_test = boost_catalogue(np.random.default_rng(200), n)
    model.fit_catalogue(train)
    scalar = model.metrics_["b_sm_scalar"]
    out = {}
    for name, (cat, bt) in {"train": (train, b_train), "test": (test, b_test)}.items():
        rel, bins = recovery(model.predict, cat, bt)
        rel_s, bins_s = recovery(lambda c: np.full(len(c), scalar), cat, bt)
        out[name] = rel
        print(f"{type(model).__name__} n={n} {name}: rel={rel:.3f} (scalar {rel_s:.3f}); "
              "chi2/20 model", {f: round(v["chi2"], 1) for f, v in bins.items()},
              "scalar", {f: round(v["chi2"], 1) for f, v in bins_s.items()})
        assert rel < rel_max, (name, rel)
        assert rel_s > 1.0
        factor = heldout_var_factor if name == "test" else 1.0
        for f, v in bins.items():
            assert stats.chi2.sf(v["chi2"] / factor, v["ndof"]) > 1e-3, (name, f, v["chi2"])
        for f in DEPENDS:
            assert bins_s[f]["p"] < 1e-6, (name, f, bins_s[f]["chi2"])
    return out


@pytest.mark.slow
def test_gbt_recovers_b_true():
    check_recovery(GBTBoost(), 200_000, rel_max=0.4)


def test_nn_recovers_b_true():
    check_recovery(NNBoost(), 200_000, rel_max=0.35)


@pytest.mark.slow
@pytest.mark.parametrize("Model", [GBTBoost, NNBoost])
def test_recovery_at_1e6(Model):
    check_recovery(Model(), 1_000_000, rel_max=0.25, heldout_var_factor=2.0)


@pytest.fixture(scope="module")
def small():
    return boost_catalogue(np.random.default_rng(300), 30_000)


def test_gbt_baseline_is_scalar_and_leaves_are_exact(small):
    """The starting value with weights s is sum t / sum s of the training split; at learning
    rate 1 every leaf of a tree nulls sum (t - b s) over its rows exactly (to rounding: 1e-9
    of the leaf's noise sqrt(sum t^2), where any other weighting leaves O(1) of it); a tree
    that loses on the held-out split is not kept (the scalar of all the rows)."""
    from sklearn.ensemble import GradientBoostingRegressor

    from bsm_ml.surrogate.gbt import export_tree
    from bsm_ml.surrogate.trees import TreeEnsemble
    cat, _ = small
    sub = cat[training_rows(cat)]
    t, s, _ = null_target(sub)
    m = GBTBoost(min_samples_leaf=2000).fit_catalogue(cat)
    keep = s > 0
    t, s, sub = t[keep], s[keep], sub[keep]
    tr, _ = m._split(len(t))
    assert m.metrics_["validation_split"] == "rows" and m.n_trees_ > 0
    assert m.baseline_ == pytest.approx(np.sum(t[tr]) / np.sum(s[tr]), rel=1e-12)
    with pytest.warns(UserWarning, match="the model is the scalar"):
        m1 = GBTBoost(learning_rate=1.0, max_iter=1, min_samples_leaf=2000).fit_catalogue(cat)
    assert m1.n_trees_ == 0 and m1.n_iter_ == 1 and m1.metrics_["scalar_fallback"]
    assert m1.baseline_ == pytest.approx(np.sum(t) / np.sum(s), rel=1e-12)
    np.testing.assert_array_equal(m1.predict(cat)[training_rows(cat)][keep], m1.baseline_)
    # the learner's first tree at learning rate 1, read through export_tree
    F = feature_table(sub, m.features_)
    est = GradientBoostingRegressor(learning_rate=1.0, n_estimators=1, max_leaf_nodes=8,
                                    max_depth=None, min_samples_leaf=2000)
    est.fit(F[tr], t[tr] / s[tr], sample_weight=s[tr])
    tree = export_tree(est.estimators_[0, 0].tree_, 1.0)
    assert np.sum(tree.feature < 0) == 8
    b0 = np.sum(t[tr]) / np.sum(s[tr])
    b = TreeEnsemble(b0, [tree], F.shape[1]).predict(F[tr])
    for v in np.unique(b):
        rows = b == v
        r = t[tr][rows] - v * s[tr][rows]
        assert abs(r.sum()) < 1e-9 * np.sqrt(np.sum(t[tr][rows] ** 2))
        assert rows.sum() >= 2000


def test_exported_trees_reproduce_scikit_learn(small):
    """The project's arrays of scikit-learn's fitted trees (learning rate folded in) predict
    what scikit-learn predicts, on rows exactly representable in float32 (scikit-learn's trees
    compare float32 features; the project's evaluator compares float64)."""
    from sklearn.ensemble import GradientBoostingRegressor

    from bsm_ml.surrogate.gbt import export_tree
    from bsm_ml.surrogate.trees import TreeEnsemble
    cat, _ = small
    sub = cat[training_rows(cat)]
    t, s, _ = null_target(sub)
    keep = s > 0
    F = feature_table(sub[keep], SAFE_FEATURES).astype(np.float32).astype(np.float64)
    y, w = t[keep] / s[keep], s[keep]
    est = GradientBoostingRegressor(learning_rate=0.3, n_estimators=12, max_leaf_nodes=6,
                                    max_depth=None, min_samples_leaf=300).fit(F, y, w)
    ens = TreeEnsemble(float(np.sum(w * y) / np.sum(w)),
                       [export_tree(e.tree_, 0.3) for e in est.estimators_[:, 0]], F.shape[1])
    np.testing.assert_allclose(ens.predict(F), est.predict(F), rtol=0, atol=1e-12)
    assert len(np.unique(ens.predict(F))) > 20


def test_gbt_predict_equals_an_independent_walk(small):
    """The tree evaluator (bsm_ml.surrogate.trees, compiled) equals a plain-Python walk of
    the stored node arrays, in the same summation order, bit for bit."""
    cat, _ = small
    m = GBTBoost(min_samples_leaf=1000).fit_catalogue(cat)
    F = feature_table(cat[training_rows(cat)], m.features_)
    b = m.predict(F)
    walk = np.full(len(F), m.baseline_)
    for tree in m.ensemble_.trees:
        leaf = np.empty(len(F))
        for i, x in enumerate(F):
            node = 0
            while tree.feature[node] >= 0:
                node = (tree.left[node] if x[tree.feature[node]] <= tree.threshold[node]
                        else tree.right[node])
            leaf[i] = tree.value[node]
        walk += leaf
    np.testing.assert_array_equal(b, walk)
    assert m.n_trees_ > 1


def test_predict_every_mcal_type_and_nan_rows(small):
    cat, _ = small
    m = GBTBoost(min_samples_leaf=1000, max_iter=20).fit_catalogue(cat)
    cat = cat.copy()
    cat.loc[cat.index[:50], "mcal_type"] = "1m"
    cat.loc[cat.index[50], "psf_T_pix2"] = np.nan
    b = m.predict(cat)
    assert b.shape == (len(cat),) and np.isnan(b[50])
    assert np.all(np.isfinite(np.delete(b, 50)))


def test_data_mode_guard_and_truthless_chi_par_warning(small):
    cat, _ = small
    with pytest.raises(ValueError, match=r"\['chi_par'\].*mode='data'"):
        GBTBoost(features=["mag_w", "chi_par"]).fit_catalogue(cat)
    with pytest.warns(UserWarning, match="erase shape noise and shear"):
        GBTBoost(mode="simulation", max_iter=50).fit_catalogue(cat)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # nearly noise-free truth keeps improving for 50 iterations: that warning is expected
        warnings.filterwarnings("ignore", message=".*the budget, not early stopping")
        GBTBoost(mode="simulation", max_iter=50, min_samples_leaf=100).fit_catalogue(
            boost_catalogue(np.random.default_rng(1), 5000, truth_noise=0.01)[0])


def test_array_fit_drops_nonpositive_s():
    rng = np.random.default_rng(8)
    n = 20_000
    F = rng.normal(size=(n, len(SAFE_FEATURES)))
    s = rng.uniform(-0.01, 0.05, n)
    t = 1.2 * s + rng.normal(0, 0.26, n)
    m = GBTBoost(features=SAFE_FEATURES, max_iter=5).fit(F, t / s, sample_weight=s)
    assert m.metrics_["n_dropped"] == np.sum(s <= 0)
    assert m.metrics_["n_train"] == np.sum(s > 0)
    with pytest.raises(ValueError, match="shape"):
        GBTBoost(features=SAFE_FEATURES).fit(F[:, :3], t / s, sample_weight=s)


@pytest.mark.slow
def test_simulation_mode_with_truth_learns_the_chi_par_dependence():
    """With round-PSF truth the target has no shape noise: b_true(x) is recovered far better
    than from data alone, with chi_par among the features."""
    cat, b = boost_catalogue(np.random.default_rng(9), 50_000, truth_noise=0.01)
    m = GBTBoost(mode="simulation", max_iter=150, min_samples_leaf=200).fit_catalogue(cat)
    assert "chi_par" in m.features_
    rel, _ = recovery(m.predict, cat, b)
    print("simulation mode with truth: rel", rel)
    assert rel < 0.1, rel


@pytest.mark.parametrize("Model, kw", [(GBTBoost, {"max_iter": 10, "min_samples_leaf": 1000}),
                                       (NNBoost, {"max_epochs": 4})])
def test_training_is_deterministic(small, Model, kw):
    cat, _ = small
    b1 = Model(random_state=5, **kw).fit_catalogue(cat).predict(cat)
    b2 = Model(random_state=5, **kw).fit_catalogue(cat).predict(cat)
    b3 = Model(random_state=6, **kw).fit_catalogue(cat).predict(cat)
    np.testing.assert_array_equal(b1, b2)
    assert not np.array_equal(b1, b3)


def test_nn_starts_at_the_scalar_and_leaves_no_files(small, tmp_path, monkeypatch):
    """The last layer starts at zero, so b(x) = the scalar baseline before training; training
    writes nothing (no lightning_logs, no checkpoints) in the working directory."""
    import torch

    from bsm_ml.surrogate.nn import BoostNet
    net = BoostNet(3, (8, 8))
    net.baseline.fill_(1.23)
    assert torch.all(net(torch.randn(50, 3)) == torch.tensor(1.23))
    monkeypatch.chdir(tmp_path)
    NNBoost(max_epochs=1).fit_catalogue(small[0])
    assert list(tmp_path.iterdir()) == []


def test_validation_split_takes_whole_groups():
    """Early stopping is validated on whole fields (matched variants share galaxies and
    field-level features), about validation_fraction of the rows, reproducibly."""
    rng = np.random.default_rng(9)
    groups = rng.integers(0, 40, 5000).astype(str)
    m = GBTBoost(validation_fraction=0.2, random_state=3)
    tr, va = m._split(len(groups), groups)
    assert len(np.intersect1d(groups[tr], groups[va])) == 0
    assert sorted(np.r_[tr, va]) == list(range(len(groups)))
    assert 0.15 < len(va) / len(groups) < 0.3
    again = m._split(len(groups), groups)
    assert np.array_equal(again[1], va)
    with pytest.raises(ValueError, match="at least 2 groups"):
        m._split(10, np.zeros(10, dtype=str))
    tr_rows, va_rows = m._split(len(groups))          # no groups: rows
    assert abs(len(va_rows) - 1000) <= 1


def test_validation_by_field_on_a_catalogue(small):
    cat, _ = small
    m = GBTBoost(max_iter=5, validation_by="field_id").fit_catalogue(cat)
    assert m.metrics_["validation_split"] == "groups"
    with pytest.raises(ValueError, match="no_such_column"):
        GBTBoost(max_iter=5, validation_by="no_such_column").fit_catalogue(cat)


def test_training_domain_is_recorded_and_checked(small):
    """A model records each feature's training range and the set-up; predict warns, with the
    fraction of rows, on a catalogue outside them (larger galaxies, another weight width)."""
    cat, _ = small
    m = GBTBoost(max_iter=5, min_samples_leaf=1000).fit_catalogue(cat)
    F = feature_table(cat[training_rows(cat)], m.features_)
    for j, f in enumerate(m.features_):
        assert m.domain_["features"][f] == [F[:, j].min(), F[:, j].max()]
    assert m.domain_["setup"]["sigma_w_arcsec"] == [0.2]
    assert m.domain_["selection"]["mag_max"] == 24.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m.predict(cat)                      # its own catalogue: inside by construction
    big, _ = boost_catalogue(np.random.default_rng(301), 20_000, size_scale=3.0)
    big_rows = big[training_rows(big)]
    r_max = m.domain_["features"]["r_half_arcsec"][1]
    n_out = int(np.sum(big_rows["r_half_arcsec"].to_numpy() > r_max))
    assert 0.1 < np.mean(big_rows["r_half_arcsec"] > r_max) < 1
    with pytest.warns(UserWarning, match=r"\d+ of \d+ rows \([\d.e-]+%\) outside the "
                      "training range") as rec:
        m.predict(big)
    assert f"r_half_arcsec {n_out}" in str(rec[0].message)
    other = cat.assign(sigma_w_arcsec=0.3)
    with pytest.warns(UserWarning, match=rf"{len(cat)} of {len(cat)} rows \(100%\) have "
                      r"sigma_w_arcsec \['0.3'\]"):
        m.predict(other)


def test_wild_b_outside_the_training_selection_is_nan(small):
    """A b beyond the sane range on catalogue rows outside the training selection (a network
    extrapolating on flagged detections with |chi| of hundreds, as the ground network of
    2026-12-17 did on 6 of 39,931 held-out rows) is NaN with a warning naming the count; on
    rows inside the selection, or on a feature array, predict still refuses it."""
    cat, _ = small
    m = GBTBoost(max_iter=5, min_samples_leaf=1000).fit_catalogue(cat)
    own = m._predict_features
    j = m.features_.index("mag_w")
    m._predict_features = lambda F: np.where(F[:, j] > 26, 50.0, own(F))   # wild past 26
    faint = cat.index[:7]
    junk = cat.copy()
    junk.loc[faint, "mag_w"] = 27.0             # outside the selection (mag_w < 24.5)
    with pytest.warns(UserWarning, match=r"sane range \|b\| <= 10 for 7 of \d+ rows outside the "
                                         r"training selection \(min 50, max 50\): set to NaN"):
        b = m.predict(junk)
    assert np.isnan(b[:7]).all() and np.isfinite(b[7:]).all()
    np.testing.assert_array_equal(b[7:], m.predict(cat)[7:])
    with pytest.raises(ModelOutputError, match="sane range"):
        m.predict(feature_table(junk, m.features_))
    m._predict_features = lambda F: np.where(F[:, j] > 24, 50.0, own(F))   # wild inside it
    with pytest.raises(ModelOutputError, match="sane range"):
        m.predict(cat)


def test_nn_too_small_a_catalogue_is_the_scalar():
    """With shape noise, the ~1950-row training split of 3000 rows is smaller than one region
    resolving b to 0.1 (~2300 rows here): the network is the scalar b_sm of all rows,
    untrained, and says why; with
    per-galaxy truth (little noise) the same rows are enough and it trains."""
    cat, _ = boost_catalogue(np.random.default_rng(12), 3000)
    with pytest.warns(UserWarning, match="too small to learn"):
        m = NNBoost().fit_catalogue(cat)
    t, s, _ = null_target(cat[training_rows(cat)])
    keep = s > 0
    assert m.best_epoch_ == -1 and m.metrics_["scalar_fallback"]
    assert m.baseline_ == pytest.approx(np.sum(t[keep]) / np.sum(s[keep]), rel=1e-6)
    truth, _ = boost_catalogue(np.random.default_rng(12), 3000, truth_noise=0.01)
    m2 = NNBoost(mode="simulation", max_epochs=2).fit_catalogue(truth)
    assert m2.n_epochs_ >= 1


def test_gbt_subsample_fits_each_tree_on_a_fraction_of_the_training_split(small):
    """``subsample=0.5``: each tree is grown on half of the training rows (drawn anew per
    tree), so a leaf holding at least ``min_samples_leaf`` of the drawn rows holds about twice
    as many of all training rows (at least 1.8x: the binomial error of a 4000-row leaf is ~32
    rows, 12 of them from the bound); the fit is deterministic for a seed and beats the scalar
    on an independent catalogue."""
    cat, _ = small
    msl = 2000
    m = GBTBoost(min_samples_leaf=msl, subsample=0.5, max_iter=1).fit_catalogue(cat)
    assert m.n_trees_ == 1
    sub = cat[training_rows(cat)]
    _, s, _ = null_target(sub)
    F = feature_table(sub[s > 0], m.features_)
    tr, _ = m._split(len(F))
    _, counts = np.unique(m.predict(F[tr]), return_counts=True)
    assert len(counts) >= 2 and counts.min() >= 1.8 * msl, counts
    a = GBTBoost(min_samples_leaf=1000, subsample=0.5, max_iter=10, random_state=3)
    b1 = a.fit_catalogue(cat).predict(cat)
    np.testing.assert_array_equal(b1, a.fit_catalogue(cat).predict(cat))
    assert not np.array_equal(b1, GBTBoost(min_samples_leaf=1000, max_iter=10,
                                           random_state=3).fit_catalogue(cat).predict(cat))
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="subsample must be in"):
            GBTBoost(subsample=bad).fit_catalogue(cat)


def test_fit_says_when_its_budget_and_not_early_stopping_ended_it(small):
    """Two boosting iterations at a small learning rate are both still gains on the held-out
    split: the fit warns that the budget ended it; with room to stop early it does not."""
    cat, _ = small
    with pytest.warns(UserWarning, match="the budget, not early stopping, ended the fit; a "
                                         "larger max_iter"):
        short = GBTBoost(max_iter=2, learning_rate=0.05, min_samples_leaf=2000).fit_catalogue(cat)
    assert short.metrics_["early_stopping"]["stopped_at"] == 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        long = GBTBoost(max_iter=400, min_samples_leaf=2000).fit_catalogue(cat)
    assert long.metrics_["early_stopping"]["stopped_at"] < 400
    assert not any("budget, not early stopping" in str(w.message) for w in caught)
