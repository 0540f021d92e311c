"""The b_sm models as scikit-learn estimators: check_estimator, cross-validation by fields with
GroupKFold and metadata routing, the score as the weighted null residual, training_sample.

check_estimator: the checks that cannot pass are listed with the reason (``GBT_NOT_APPLICABLE``:
one; ``NN_NOT_APPLICABLE``: two); every other check passes. Two properties of both models
make the rest pass and are part of the design: rows with a non-finite
feature are dropped in fit and get NaN in predict (the ``allow_nan`` tag, so scikit-learn does
not demand an error for NaN input), and a model fitted on unnamed columns is a generic
regressor (the sane range of b and the training-domain warnings apply to boost models, whose
features are named in the feature schema).
"""

import warnings

import numpy as np
import pandas as pd
import pytest
import sklearn
from sklearn.base import clone
from sklearn.metrics import r2_score
from sklearn.model_selection import GroupKFold, cross_val_score
from sklearn.utils.estimator_checks import check_estimator

from bsm_ml.surrogate import GBTBoost, NNBoost, training_sample
from bsm_ml.surrogate.features import SAFE_FEATURES, feature_table, null_target, training_rows
from bsm_ml.testing import boost_catalogue

#: check_estimator checks the trees cannot pass, and why.
GBT_NOT_APPLICABLE = {
    # Weight 2 is not the same as a repeated row: min_samples_leaf counts rows (a leaf needs
    # that many galaxies, whatever their weights s) and the early-stopping split is drawn over
    # rows, so a repeated row changes both (scikit-learn's GradientBoostingRegressor, which
    # fits the trees, also counts min_samples_leaf in rows).
    "check_sample_weight_equivalence_on_dense_data",
}
#: check_estimator checks the network cannot pass, and why.
NN_NOT_APPLICABLE = {
    # As for the trees: the early-stopping split, the batches and the random quantile groups of
    # the loss are drawn over rows (nn.py), so a repeated row changes them.
    "check_sample_weight_equivalence_on_dense_data",
    # The loss constrains sums of residuals over random quantile cells of ~1e3 galaxies, not
    # per-row errors (docs/method.md 8): on the check's 200 noiseless rows in the few epochs a
    # test can afford it does not reach R^2 > 0.5 per row.
    "check_regressors_train",
}


@pytest.fixture(scope="module")
def sample():
    cat, _ = boost_catalogue(np.random.default_rng(11), 30_000)
    return cat, training_sample(cat)


def _failures(estimator):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = check_estimator(estimator, on_fail=None)
    return {r["check_name"]: str(r["exception"]) for r in results
            if r["status"] == "failed"}


@pytest.mark.slow
def test_check_estimator_gbt():
    # Explicit small leaves: the default leaf ("auto") resolves b to 0.1 on its own, which on
    # the check's ~200 noiseless rows of unit variance means ~100 rows per leaf, so the model
    # stays close to its scalar and check_regressors_train (R^2 > 0.5) could not pass; with
    # the scalar the weight-equivalence check would pass vacuously. Leaves of 5 rows make
    # every check meaningful.
    assert set(_failures(GBTBoost(min_samples_leaf=5))) == GBT_NOT_APPLICABLE


@pytest.mark.slow
def test_check_estimator_nn():
    assert set(_failures(NNBoost(max_epochs=3))) == NN_NOT_APPLICABLE


def test_training_sample_is_the_catalogue_fit(sample):
    """training_sample gives the rows, y = t / s and weights s that fit_catalogue trains on:
    both forms give the same model."""
    cat, (X, y, w, g) = sample
    sub = cat[training_rows(cat)]
    t, s, _ = null_target(sub)
    keep = s > 0
    assert list(X.columns) == list(SAFE_FEATURES) and len(X) == keep.sum()
    np.testing.assert_array_equal(w, s[keep])
    np.testing.assert_allclose(y * w, t[keep], rtol=1e-12)
    np.testing.assert_array_equal(X.to_numpy(), feature_table(sub, SAFE_FEATURES)[keep])
    assert g.shape == (len(X),) and len(np.unique(g)) == cat["field_id"].nunique()
    a = GBTBoost(max_iter=20).fit(X, y, sample_weight=w)
    b = GBTBoost(max_iter=20).fit_catalogue(cat)
    np.testing.assert_array_equal(a.predict(cat), b.predict(cat))
    assert a.data_hash_ == b.data_hash_


def test_score_is_the_weighted_null_residual(sample):
    """score = 1 - sum (t - b s)^2 / s / sum (t - b0 s)^2 / s, b0 = sum t / sum s of the
    scored rows: 0 for that scalar, > 0 for a model that removes part of the residual."""
    cat, (X, y, w, g) = sample
    m = GBTBoost().fit(X, y, sample_weight=w)
    t, s = y * w, w
    b = m.predict(X)
    b0 = np.sum(t) / np.sum(s)
    expected = 1 - np.sum((t - b * s) ** 2 / s) / np.sum((t - b0 * s) ** 2 / s)
    assert m.score(X, y, sample_weight=w) == pytest.approx(expected, rel=1e-9)
    assert expected > 0
    assert r2_score(y, np.full(len(y), b0), sample_weight=w) == pytest.approx(0, abs=1e-12)


def test_group_kfold_cross_validation_by_fields(sample):
    """cross_val_score with GroupKFold over the fields: sample weights routed to fit and score
    (metadata routing), groups to the splitter and to fit (the early-stopping split by fields).
    Each fold's score equals the same fit and weighted score done by hand on the fold, whose
    held-out fields are not among the training ones."""
    cat, (X, y, w, g) = sample
    cv = GroupKFold(n_splits=4)
    with sklearn.config_context(enable_metadata_routing=True):
        model = GBTBoost(max_iter=20).set_fit_request(sample_weight=True, groups=True) \
            .set_score_request(sample_weight=True)
        scores = cross_val_score(model, X, y, cv=cv, params={"sample_weight": w, "groups": g})
        for k, (tr, te) in enumerate(cv.split(X, y, g)):
            assert not set(g[tr]) & set(g[te])
            m = clone(model).fit(X.iloc[tr], y[tr], sample_weight=w[tr], groups=g[tr])
            assert m.metrics_["validation_split"] == "groups"
            assert scores[k] == m.score(X.iloc[te], y[te], sample_weight=w[te])
    assert scores.shape == (4,) and np.all(np.isfinite(scores))
    # without routing: groups reach the splitter; fit gets the weights as a fit parameter
    s2 = cross_val_score(GBTBoost(max_iter=20), X, y, groups=g, cv=cv,
                         params={"sample_weight": w})
    assert np.all(np.isfinite(s2))


def test_estimator_basics(sample):
    cat, (X, y, w, g) = sample
    m = GBTBoost(max_iter=5, min_samples_leaf=500)
    assert clone(m).get_params() == m.get_params()
    with pytest.raises(ValueError, match="min_samples_leaf"):
        GBTBoost(min_samples_leaf=0).fit(X, y, sample_weight=w)
    # a generic (unnamed) problem: any width, no catalogue, b not range checked
    rng = np.random.default_rng(0)
    Xg = rng.normal(size=(400, 3))
    yg = 50 * Xg[:, 0] + rng.normal(size=400)
    mg = GBTBoost(min_samples_leaf=20).fit(Xg, yg)
    assert mg.features_ == ("x0", "x1", "x2") and not mg.schema_features_
    assert np.max(np.abs(mg.predict(Xg))) > 10
    with pytest.raises(ValueError, match="unnamed features"):
        mg.predict(cat)
    # named by a DataFrame of schema columns
    mn = GBTBoost(max_iter=5).fit(pd.DataFrame(X), y, sample_weight=w)
    assert mn.features_ == tuple(SAFE_FEATURES) and mn.schema_features_
