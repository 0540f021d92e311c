"""Gradient-boosted b_sm(x): scikit-learn's HistGradientBoostingRegressor on the leaf-exact
target (docs/method.md 8, loss.py).

Target ``y = t / s`` with sample weight ``s`` and squared error: the gradient and hessian of
row i are ``s_i (b - y_i) = b s_i - t_i`` and ``s_i``, so a leaf update is
``lr * sum (t - b s) / (sum s + l2)``: with lr = 1 and l2 = 0 every leaf satisfies the null
condition ``sum (t - b s) = 0`` exactly, and the starting value (scikit-learn's init, the
weighted mean of y) is ``sum t / sum s``, the scalar b_sm. The weights also tame the target:
where s is small, y = t / s has an enormous, heavy-tailed scatter, but its weight is small and
the split gains ``(sum (t - b s))^2 / sum s`` stay bounded.

Shape noise is ~0.26 per galaxy against s ~ 0.01-0.1, so b is resolved to
~0.26 / (s sqrt(N)) in a region of N galaxies: leaves need thousands of galaxies
(``min_samples_leaf``), trees stay small, and early stopping on a held-out split ends boosting
once the noise is being fitted.
"""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import HistGradientBoostingRegressor

from .base import BoostModel
from .loss import leaf_target

__all__ = ["GBTBoost"]


def _n_threads():
    from sklearn.utils._openmp_helpers import _openmp_effective_n_threads
    return _openmp_effective_n_threads()


class GBTBoost(BoostModel):
    """b_sm(x) as boosted trees (see the module docstring and ``BoostModel`` for fit/predict).

    Parameters
    ----------
    mode : "data" or "simulation" (``BoostModel``).
    features : feature names (``features.FEATURES``); None = the mode's default.
    learning_rate, max_iter, max_leaf_nodes, min_samples_leaf, l2_regularization, max_bins :
        passed to HistGradientBoostingRegressor (min_samples_leaf counts galaxies).
    validation_fraction : held-out fraction for early stopping (seeded split).
    validation_by : None (split rows) or a catalogue column (e.g. ``"field_id"``) whose groups
        go to the validation split whole (``BoostModel.fit``).
    n_iter_no_change : early-stopping patience in iterations.
    random_state : int seed (split and binning subsample).

    Learned attributes: ``baseline_`` (starting value, = scalar b_sm of the training split),
    ``trees_`` (scikit-learn TreePredictor objects, one per iteration), ``n_iter_``,
    ``features_``, ``metrics_``, ``data_hash_``, ``feature_schema_``; ``estimator_`` is the
    fitted scikit-learn regressor (None for a model loaded from disk; prediction never uses it).
    """

    kind = "gbt"

    def __init__(self, mode="data", features=None, *, learning_rate=0.1, max_iter=500,
                 max_leaf_nodes=8, min_samples_leaf=2000, l2_regularization=0.0, max_bins=255,
                 validation_fraction=0.2, validation_by=None, n_iter_no_change=20, random_state=0):
        self.mode = mode
        self.features = features
        self.learning_rate = learning_rate
        self.max_iter = max_iter
        self.max_leaf_nodes = max_leaf_nodes
        self.min_samples_leaf = min_samples_leaf
        self.l2_regularization = l2_regularization
        self.max_bins = max_bins
        self.validation_fraction = validation_fraction
        self.validation_by = validation_by
        self.n_iter_no_change = n_iter_no_change
        self.random_state = random_state

    def _fit_features(self, F, t, s, split):
        y, w = leaf_target(t, s)
        tr, va = split
        est = HistGradientBoostingRegressor(
            loss="squared_error", learning_rate=self.learning_rate, max_iter=self.max_iter,
            max_leaf_nodes=self.max_leaf_nodes, min_samples_leaf=self.min_samples_leaf,
            l2_regularization=self.l2_regularization, max_bins=self.max_bins,
            early_stopping=True, n_iter_no_change=self.n_iter_no_change, scoring="loss",
            random_state=self.random_state)
        est.fit(F[tr], y[tr], sample_weight=w[tr], X_val=F[va], y_val=y[va],
                sample_weight_val=w[va])
        self.estimator_ = est
        self.baseline_ = float(est._baseline_prediction[0, 0])
        self.trees_ = [predictors[0] for predictors in est._predictors]
        self.n_iter_ = len(self.trees_)

    def _predict_features(self, F):
        # The sum in scikit-learn's order (baseline, then tree by tree) with its own compiled
        # tree evaluator, so a fitted and a reloaded model give bit-identical b.
        F = np.ascontiguousarray(F, dtype=np.float64)
        bitsets = np.zeros((0, 8), dtype=np.uint32)
        f_idx_map = np.zeros(F.shape[1], dtype=np.uint32)
        n_threads = _n_threads()
        b = np.full(len(F), self.baseline_)
        for tree in self.trees_:
            b += tree.predict(F, bitsets, f_idx_map, n_threads)
        return b
