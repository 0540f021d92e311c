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
from bsm_ml.surrogate.features import SAFE_FEATURES, feature_table, null_target, training_rows
from bsm_ml.testing import boost_catalogue, recovery

#: features b_true depends on (through them or a correlated one): the scalar must fail there
DEPENDS = ("mag_w", "r_half_arcsec", "psf_r2_arcsec2", "abs_chi_perp")


def check_recovery(model, n, rel_max, heldout_var_factor=1.0):
    train, b_train = boost_catalogue(np.random.default_rng(100), n)
    test, b_test = boost_catalogue(np.random.default_rng(200), n)
    model.fit(train)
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
    """scikit-learn's init with weights s is sum t / sum s of the training split; with lr = 1
    and l2 = 0 every leaf of the first tree nulls sum (t - b s) exactly (to the float32 precision
    of scikit-learn's gradient sums: 1e-6 of the leaf's noise sqrt(sum t^2), where any other
    weighting leaves O(1) of it)."""
    cat, _ = small
    sub = cat[training_rows(cat)]
    t, s, _ = null_target(sub)
    m = GBTBoost(learning_rate=1.0, max_iter=1, min_samples_leaf=2000).fit(cat)
    tr, _ = m._split(len(t))
    assert m.metrics_["validation_split"] == "rows"
    assert m.baseline_ == pytest.approx(np.sum(t[tr]) / np.sum(s[tr]), rel=1e-12)
    F = feature_table(sub, m.features_)
    b = m.predict(F)
    leaves = np.unique(b[tr], return_inverse=True)[1]
    assert leaves.max() >= 3          # the tree did split
    r = t[tr] - b[tr] * s[tr]
    per_leaf = np.bincount(leaves, weights=r)
    scale = np.sqrt(np.bincount(leaves, weights=t[tr] ** 2))
    assert np.all(np.abs(per_leaf) < 1e-6 * scale)


def test_gbt_predict_equals_sklearn_and_independent_evaluator(small):
    """Our prediction (scikit-learn's compiled trees summed in its order) equals
    HistGradientBoostingRegressor.predict bit for bit, and a plain-Python walk of the stored
    node arrays agrees to rounding."""
    cat, _ = small
    m = GBTBoost(min_samples_leaf=1000).fit(cat)
    F = feature_table(cat[training_rows(cat)], m.features_)
    b = m.predict(F)
    np.testing.assert_array_equal(b, m.estimator_.predict(F))
    walk = np.full(len(F), m.baseline_)
    for tree in m.trees_:
        nd = tree.nodes
        node = np.zeros(len(F), dtype=int)
        while not np.all(nd["is_leaf"][node]):
            x = F[np.arange(len(F)), nd["feature_idx"][node]]
            go_left = np.where(np.isnan(x), nd["missing_go_to_left"][node] == 1,
                               x <= nd["num_threshold"][node])
            nxt = np.where(go_left, nd["left"][node], nd["right"][node])
            node = np.where(nd["is_leaf"][node] == 1, node, nxt)
        walk += nd["value"][node]
    np.testing.assert_allclose(b, walk, rtol=0, atol=1e-12)
    assert m.n_iter_ > 1


def test_predict_every_mcal_type_and_nan_rows(small):
    cat, _ = small
    m = GBTBoost(min_samples_leaf=1000, max_iter=20).fit(cat)
    cat = cat.copy()
    cat.loc[cat.index[:50], "mcal_type"] = "1m"
    cat.loc[cat.index[50], "psf_T_pix2"] = np.nan
    b = m.predict(cat)
    assert b.shape == (len(cat),) and np.isnan(b[50])
    assert np.all(np.isfinite(np.delete(b, 50)))


def test_data_mode_guard_and_truthless_chi_par_warning(small):
    cat, _ = small
    with pytest.raises(ValueError, match=r"\['chi_par'\].*mode='data'"):
        GBTBoost(features=["mag_w", "chi_par"]).fit(cat)
    with pytest.warns(UserWarning, match="erase shape noise and shear"):
        GBTBoost(mode="simulation", max_iter=2).fit(cat)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        GBTBoost(mode="simulation", max_iter=2).fit(boost_catalogue(
            np.random.default_rng(1), 5000, truth_noise=0.01)[0])


def test_array_fit_drops_nonpositive_s_and_needs_rows():
    rng = np.random.default_rng(8)
    n = 20_000
    F = rng.normal(size=(n, len(SAFE_FEATURES)))
    s = rng.uniform(-0.01, 0.05, n)
    t = 1.2 * s + rng.normal(0, 0.26, n)
    m = GBTBoost(max_iter=5).fit(F, t, s)
    assert m.metrics_["n_dropped"] == np.sum(s <= 0)
    assert m.metrics_["n_train"] == np.sum(s > 0)
    with pytest.raises(ValueError, match="usable training rows"):
        GBTBoost().fit(F[:500], t[:500], s[:500])
    with pytest.raises(ValueError, match="shape"):
        GBTBoost().fit(F[:, :3], t, s)


def test_simulation_mode_with_truth_learns_the_chi_par_dependence():
    """With round-PSF truth the target has no shape noise: b_true(x) is recovered far better
    than from data alone, with chi_par among the features."""
    cat, b = boost_catalogue(np.random.default_rng(9), 50_000, truth_noise=0.01)
    m = GBTBoost(mode="simulation", max_iter=150, min_samples_leaf=200).fit(cat)
    assert "chi_par" in m.features_
    rel, _ = recovery(m.predict, cat, b)
    print("simulation mode with truth: rel", rel)
    assert rel < 0.1, rel


@pytest.mark.parametrize("Model, kw", [(GBTBoost, {"max_iter": 10, "min_samples_leaf": 1000}),
                                       (NNBoost, {"max_epochs": 4})])
def test_training_is_deterministic(small, Model, kw):
    cat, _ = small
    b1 = Model(random_state=5, **kw).fit(cat).predict(cat)
    b2 = Model(random_state=5, **kw).fit(cat).predict(cat)
    b3 = Model(random_state=6, **kw).fit(cat).predict(cat)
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
    NNBoost(max_epochs=1).fit(small[0])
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
    m = GBTBoost(max_iter=5, validation_by="field_id").fit(cat)
    assert m.metrics_["validation_split"] == "groups"
    with pytest.raises(ValueError, match="no_such_column"):
        GBTBoost(max_iter=5, validation_by="no_such_column").fit(cat)
