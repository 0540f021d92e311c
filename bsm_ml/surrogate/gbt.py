"""Gradient-boosted b_sm(x): scikit-learn's GradientBoostingRegressor on the leaf-exact target
(docs/method.md 8, loss.py), its fitted trees exported into the project's validated arrays.

Target ``y = t / s`` with sample weight ``s`` and squared error: the initial value is the
weighted mean of y on the training split, ``sum t / sum s``, the scalar b_sm, and each tree
fits the residual ``y - b`` with weights s, so a leaf's value is ``sum (t - b s) / sum s``
over its rows: with learning rate 1 every leaf satisfies the null condition
``sum (t - b s) = 0`` exactly. A split maximises the decrease of the weighted squared error,
``G_L^2 / H_L + G_R^2 / H_R - G^2 / H`` with G = sum (t - b s), H = sum s of the rows on each
side. The weights also tame the target: where s is small, y = t / s has an enormous,
heavy-tailed scatter, but its weight is small and the gains stay bounded.

Each tree grows best-first to ``max_leaf_nodes`` leaves (no depth limit) with at least
``min_samples_leaf`` rows per leaf, splits at midpoints between the (float32) training values
of a feature, and rows with ``x <= threshold`` go left. The fitted trees are read through
scikit-learn's public tree arrays (``estimators_[i, 0].tree_``: children_left,
children_right, feature, threshold, value) into ``trees.Tree`` with the learning rate folded
into the leaf values, and the model predicts with ``trees.TreeEnsemble`` (numpy; the same
arrays a model file stores). Early stopping follows the weighted squared error
``sum s (y - b)^2 / sum s`` on the held-out split (``BoostModel``: rows or whole fields),
evaluated through the exported trees after every iteration (GradientBoostingRegressor's
public ``monitor``), with scikit-learn's rule: stop when none of the last ``n_iter_no_change``
iterations improved on the loss before them by more than 1e-7. If the final ensemble is worse
there than the scalar b_sm, the best prefix is kept instead (0 trees: the scalar).

Shape noise is ~0.26 per galaxy against s ~ 0.01-0.1, so b is resolved to ~0.26 / (s sqrt(N))
in a region of N galaxies: leaves need hundreds to thousands of galaxies, so
``min_samples_leaf="auto"`` sets the leaf size from the noise of the training target
(``auto_min_samples_leaf``, resolution chosen by cross-validation by fields, models/README.md).
The learner was chosen over a numpy histogram boosting by the measurement in
benchmarks/learner.md.
"""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import GradientBoostingRegressor

from .base import BoostModel
from .trees import Tree, TreeEnsemble

__all__ = ["GBTBoost", "auto_min_samples_leaf", "AUTO_DELTA_B", "export_tree"]

_TOL = 1e-7              # as scikit-learn's tol: the smallest held-out loss decrease that counts


#: Resolution of b a leaf must reach on its own (``auto_min_samples_leaf``); chosen by
#: cross-validation by fields (models/README.md, "Defaults").
AUTO_DELTA_B = 0.1


def auto_min_samples_leaf(t, s, delta_b: float = AUTO_DELTA_B) -> int:
    """The default leaf size: the number of rows whose leaf value b = sum t / sum s has a
    noise of ``delta_b``, ``N = (rms(t - b0 s) / (mean(s) delta_b))^2`` with b0 the scalar
    (at least 20). It scales with the noise of the target, not with the catalogue: shape noise
    0.26 and s ~ 0.03 give ~7500 rows at delta_b = 0.1 (data; ~2400 on the synthetic catalogue
    of bsm_ml.testing, where s is larger); per-galaxy simulation truth, with far less noise,
    gives leaves of tens to hundreds of rows. A catalogue smaller than two such leaves cannot
    be split: the model is the scalar b_sm."""
    t, s = np.asarray(t, float), np.asarray(s, float)
    r = t - (np.sum(t) / np.sum(s)) * s
    n = (np.sqrt(np.mean(r * r)) / (np.mean(s) * delta_b)) ** 2
    return int(max(np.ceil(n), 20))


def export_tree(tree_, scale: float = 1.0) -> Tree:
    """A ``trees.Tree`` from a fitted scikit-learn regression tree (``DecisionTreeRegressor
    .tree_``, single output), its leaf values multiplied by ``scale`` (the learning rate of a
    boosting stage). Only the public node arrays are read; leaves get feature -1 and threshold
    0 (scikit-learn marks them with -2)."""
    left = np.asarray(tree_.children_left, np.int64)
    leaf = left == -1
    value = np.asarray(tree_.value, np.float64).reshape(len(left), -1)
    if value.shape[1] != 1:
        raise ValueError(f"export_tree: a single-output tree expected, got {value.shape[1]}")
    return Tree(feature=np.where(leaf, -1, np.asarray(tree_.feature, np.int64)),
                threshold=np.where(leaf, 0.0, np.asarray(tree_.threshold, np.float64)),
                left=left, right=np.asarray(tree_.children_right, np.int64),
                value=np.where(leaf, scale * value[:, 0], 0.0))


class GBTBoost(BoostModel):
    """b_sm(x) as boosted trees (module docstring; ``BoostModel`` for fit / predict / score).

    Parameters
    ----------
    mode : "data" or "simulation" (``BoostModel``).
    features : feature names (``features.FEATURES``); None = the mode's default.
    learning_rate : shrinkage of every leaf value.
    max_iter : boosting iterations at most (the budget early stopping works within).
    max_leaf_nodes : leaves per tree.
    min_samples_leaf : fewest training rows in a leaf; "auto" = ``auto_min_samples_leaf`` of
        the training split (leaves resolving b to ``AUTO_DELTA_B``).
    validation_fraction : held-out fraction for early stopping (seeded split).
    validation_by : None (split rows) or a catalogue column (e.g. ``"field_id"``) whose groups
        go to the validation split whole (``BoostModel.fit``).
    n_iter_no_change : early-stopping patience in iterations.
    subsample : fraction of the training split each tree is fitted on (drawn anew per tree;
        < 1 is stochastic gradient boosting, about ``subsample`` x the CPU per tree; a leaf
        then nulls its drawn rows, not all of them); the held-out split is never used. 0.5
        scored below the default 1 at 5e5 rows in cross-validation by fields
        (training/diagnostics/recovery_plan.md).
    random_state : int seed (the split; scikit-learn's tie-breaking between equal splits).

    Learned attributes: ``ensemble_`` (``trees.TreeEnsemble``), ``baseline_`` (the scalar
    b_sm of the training split), ``n_iter_`` (boosting iterations run, >= 1), ``n_trees_``
    (trees kept: 0 = the scalar), ``validation_loss_`` (held-out loss after 0, 1, ... trees),
    ``min_samples_leaf_``, ``features_``, ``metrics_``, ``data_hash_``, ``domain_``.
    """

    kind = "gbt"

    def __init__(self, mode="data", features=None, *, learning_rate=0.1, max_iter=500,
                 max_leaf_nodes=8, min_samples_leaf="auto", validation_fraction=0.2,
                 validation_by=None, n_iter_no_change=20, subsample=1.0, random_state=0):
        self.mode = mode
        self.features = features
        self.learning_rate = learning_rate
        self.max_iter = max_iter
        self.max_leaf_nodes = max_leaf_nodes
        self.min_samples_leaf = min_samples_leaf
        self.validation_fraction = validation_fraction
        self.validation_by = validation_by
        self.n_iter_no_change = n_iter_no_change
        self.subsample = subsample
        self.random_state = random_state

    def _check_params(self):
        if int(self.max_leaf_nodes) < 2:
            raise ValueError(f"max_leaf_nodes must be >= 2, got {self.max_leaf_nodes}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if int(self.max_iter) < 1 or int(self.n_iter_no_change) < 1:
            raise ValueError("max_iter and n_iter_no_change must be >= 1")
        if not 0 < self.subsample <= 1:
            raise ValueError(f"subsample must be in (0, 1], got {self.subsample}")
        msl = self.min_samples_leaf
        if not (msl == "auto" or (isinstance(msl, (int, np.integer)) and msl >= 1)):
            raise ValueError(f"min_samples_leaf must be 'auto' or an integer >= 1, got {msl!r}")

    def _fit_features(self, F, y, w, split):
        self._check_params()
        tr, va = split
        msl = (auto_min_samples_leaf(y[tr] * w[tr], w[tr]) if self.min_samples_leaf == "auto"
               else int(self.min_samples_leaf))
        lr, n_wait = float(self.learning_rate), int(self.n_iter_no_change)
        baseline = float(np.sum(w[tr] * y[tr]) / np.sum(w[tr]))
        pred_va = np.full(len(va), baseline)
        trees = []

        def val_loss():
            return float(np.sum(w[va] * (y[va] - pred_va) ** 2) / np.sum(w[va]))

        losses = [val_loss()]

        def monitor(i, est, _locals):
            """After iteration i: export its tree, update the held-out loss; True = stop."""
            tree = export_tree(est.estimators_[i, 0].tree_, lr)
            if len(tree.feature) == 1:
                return True                              # no split left that helps
            pred_va[:] += TreeEnsemble(0.0, [tree], F.shape[1]).predict(F[va])
            trees.append(tree)
            losses.append(val_loss())
            # scikit-learn's rule: stop when none of the last n_iter_no_change losses is below
            # the one before them (by _TOL)
            return len(losses) > n_wait and not any(
                v < losses[-n_wait - 1] - _TOL for v in losses[-n_wait:])

        if 2 * msl <= len(tr):
            GradientBoostingRegressor(
                loss="squared_error", learning_rate=lr, n_estimators=int(self.max_iter),
                max_leaf_nodes=int(self.max_leaf_nodes), max_depth=None, min_samples_leaf=msl,
                subsample=float(self.subsample), random_state=self.random_state).fit(F[tr], y[tr], sample_weight=w[tr],
                                                    monitor=monitor)
        # Never worse than the scalar on the held-out split: if the last ensemble is, keep the
        # best prefix instead (0 trees: the scalar b_sm).
        best = len(trees) if losses[-1] < losses[0] else int(np.argmin(losses))
        if best == 0:          # the scalar b_sm: of all the rows, none being needed to validate
            baseline = float(np.sum(w * y) / np.sum(w))
        self.min_samples_leaf_ = msl
        self.baseline_ = baseline
        self.ensemble_ = TreeEnsemble(baseline, trees[:best], F.shape[1])
        self.n_iter_ = max(len(trees), 1)   # an iteration that found no split still ran
        self.n_trees_ = best
        self.validation_loss_ = losses
        stop = {"budget": int(self.max_iter), "stopped_at": best, "run": len(trees),
                "unit": "iterations"}
        if best == 0 and 2 * msl > len(tr):
            stop["reason"] = (f"a leaf needs {msl} rows (min_samples_leaf) and the training "
                              f"split has {len(tr)}: the catalogue is too small to split")
        return stop

    def _predict_features(self, F):
        return self.ensemble_.predict(F)
