"""Gradient-boosted b_sm(x): histogram boosting of small trees on the leaf-exact target
(docs/method.md 8, loss.py), in numpy.

Target ``y = t / s`` with sample weight ``s`` and squared error: the gradient and hessian of
row i are ``s_i (b - y_i) = b s_i - t_i`` and ``s_i``, so a leaf update is
``lr * sum (t - b s) / (sum s + l2)``: with lr = 1 and l2 = 0 every leaf satisfies the null
condition ``sum (t - b s) = 0`` exactly, and the starting value (the weighted mean of y on the
training split) is ``sum t / sum s``, the scalar b_sm. The weights also tame the target: where
s is small, y = t / s has an enormous, heavy-tailed scatter, but its weight is small and the
split gains ``(sum (t - b s))^2 / sum s`` stay bounded.

The learner is scikit-learn's histogram gradient boosting, written out so that the trees are
ours (``trees.py``: plain arrays, validated on load, evaluated in numpy) and no private
scikit-learn internals are needed: features are binned once into at most ``max_bins`` quantile
bins (of a seeded subsample of 200,000 rows); each tree grows best-first to ``max_leaf_nodes``
leaves, every split maximising ``G_L^2 / (H_L + l2) + G_R^2 / (H_R + l2)`` (G, H: sums of
gradient and hessian) with at least ``min_samples_leaf`` rows per child; a split at bin k
sends ``x <= edge_k`` left, the same comparison the evaluator makes. Early stopping follows the
weighted squared error ``sum s (y - b)^2 / sum s`` on the held-out split with scikit-learn's
rule (stop when none of the last ``n_iter_no_change`` iterations improved on the loss before
them); if the final ensemble is worse there than the scalar b_sm, the best prefix is kept
instead (0 trees: the scalar).

Shape noise is ~0.26 per galaxy against s ~ 0.01-0.1, so b is resolved to ~0.26 / (s sqrt(N))
in a region of N galaxies: leaves need hundreds to thousands of galaxies, so
``min_samples_leaf="auto"`` sets the leaf size from the noise of the training target
(``auto_min_samples_leaf``, resolution chosen by cross-validation by fields, models/README.md).
"""

from __future__ import annotations

import heapq

import numpy as np

from .base import BoostModel
from .trees import Tree, TreeEnsemble

__all__ = ["GBTBoost", "auto_min_samples_leaf", "AUTO_DELTA_B"]

_BIN_SUBSAMPLE = 200_000
_MIN_HESSIAN = 1e-3      # as scikit-learn's min_hessian_to_split: no child of ~zero total weight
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
    gives leaves of tens to hundreds of rows. A catalogue smaller than two such leaves cannot be split: the
    model is the scalar b_sm."""
    t, s = np.asarray(t, float), np.asarray(s, float)
    r = t - (np.sum(t) / np.sum(s)) * s
    n = (np.sqrt(np.mean(r * r)) / (np.mean(s) * delta_b)) ** 2
    return int(max(np.ceil(n), 20))


def _bin_edges(x, max_bins, rng):
    """At most ``max_bins - 1`` increasing edges: midpoints between the distinct values when
    there are few, else quantiles (of a seeded subsample of the rows)."""
    if len(x) > _BIN_SUBSAMPLE:
        x = x[rng.choice(len(x), _BIN_SUBSAMPLE, replace=False)]
    distinct = np.unique(x)
    if len(distinct) <= max_bins:
        edges = 0.5 * (distinct[:-1] + distinct[1:])
    else:
        edges = np.quantile(x, np.linspace(0.0, 1.0, max_bins + 1)[1:-1])
    return np.unique(edges)


class _Grower:
    """Grows one tree best-first on binned features (module docstring)."""

    def __init__(self, codes, edges, min_samples_leaf, max_leaf_nodes, l2):
        self.codes, self.edges = codes, edges
        self.n_bins = max(len(e) for e in edges) + 1
        self.msl, self.max_leaves, self.l2 = min_samples_leaf, max_leaf_nodes, l2

    def _hist(self, rows, grad, hess):
        nb = self.n_bins
        G = np.stack([np.bincount(c[rows], weights=grad[rows], minlength=nb) for c in self.codes])
        H = np.stack([np.bincount(c[rows], weights=hess[rows], minlength=nb) for c in self.codes])
        N = np.stack([np.bincount(c[rows], minlength=nb) for c in self.codes])
        return G, H, N

    def _best_split(self, G, H, N):
        """(gain, feature, bin) of the best split of a node with histograms G, H, N, or None."""
        g_tot, h_tot, n_tot = G[0].sum(), H[0].sum(), N[0].sum()
        gl, hl, nl = (np.cumsum(a, axis=1)[:, :-1] for a in (G, H, N))
        gr, hr, nr = g_tot - gl, h_tot - hl, n_tot - nl
        ok = ((nl >= self.msl) & (nr >= self.msl) & (hl >= _MIN_HESSIAN)
              & (hr >= _MIN_HESSIAN))
        for j, e in enumerate(self.edges):      # only bins that exist for this feature
            ok[j, len(e):] = False
        if not ok.any():
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = gl ** 2 / (hl + self.l2) + gr ** 2 / (hr + self.l2) \
                - g_tot ** 2 / (h_tot + self.l2)
        gain = np.where(ok, gain, -np.inf)
        j, k = np.unravel_index(int(np.argmax(gain)), gain.shape)
        if not gain[j, k] > 0:
            return None
        return float(gain[j, k]), int(j), int(k)

    def grow(self, rows, grad, hess, learning_rate):
        """(Tree, list of (rows, leaf value)) for the training ``rows``."""
        nodes = [{"rows": rows, "hist": self._hist(rows, grad, hess)}]
        heap, leaves = [], {0}

        def push(i):
            split = self._best_split(*nodes[i]["hist"])
            if split is not None:
                heapq.heappush(heap, (-split[0], i, split[1], split[2]))

        push(0)
        while heap and len(leaves) < self.max_leaves:
            _, i, j, k = heapq.heappop(heap)
            node = nodes[i]
            r = node["rows"]
            go_left = self.codes[j][r] <= k
            parts = (r[go_left], r[~go_left])
            small = 0 if len(parts[0]) <= len(parts[1]) else 1
            h_small = self._hist(parts[small], grad, hess)
            h_large = tuple(p - s for p, s in zip(node["hist"], h_small))
            hists = (h_small, h_large) if small == 0 else (h_large, h_small)
            node.update(feature=j, threshold=float(self.edges[j][k]),
                        children=(len(nodes), len(nodes) + 1))
            leaves.discard(i)
            for part, hist in zip(parts, hists):
                leaves.add(len(nodes))
                nodes.append({"rows": part, "hist": hist})
                push(len(nodes) - 1)
            del node["rows"], node["hist"]
        n = len(nodes)
        arr = {"feature": np.full(n, -1, np.int64), "threshold": np.zeros(n),
               "left": np.full(n, -1, np.int64), "right": np.full(n, -1, np.int64),
               "value": np.zeros(n)}
        out = []
        for i, node in enumerate(nodes):
            if "children" in node:
                arr["feature"][i], arr["threshold"][i] = node["feature"], node["threshold"]
                arr["left"][i], arr["right"][i] = node["children"]
            else:
                r = node["rows"]
                v = -learning_rate * grad[r].sum() / (hess[r].sum() + self.l2)
                arr["value"][i] = v
                out.append((r, v))
        return Tree(**arr), out


class GBTBoost(BoostModel):
    """b_sm(x) as boosted trees (module docstring; ``BoostModel`` for fit / predict / score).

    Parameters
    ----------
    mode : "data" or "simulation" (``BoostModel``).
    features : feature names (``features.FEATURES``); None = the mode's default.
    learning_rate : shrinkage of every leaf update.
    max_iter : boosting iterations at most (the budget early stopping works within).
    max_leaf_nodes : leaves per tree.
    min_samples_leaf : fewest training rows in a leaf; "auto" = ``auto_min_samples_leaf`` of
        the training split (leaves resolving b to ``AUTO_DELTA_B``).
    l2_regularization : added to the hessian sum of every leaf and split.
    max_bins : quantile bins per feature (<= 256).
    validation_fraction : held-out fraction for early stopping (seeded split).
    validation_by : None (split rows) or a catalogue column (e.g. ``"field_id"``) whose groups
        go to the validation split whole (``BoostModel.fit``).
    n_iter_no_change : early-stopping patience in iterations.
    random_state : int seed (split and binning subsample).

    Learned attributes: ``ensemble_`` (``trees.TreeEnsemble``), ``baseline_`` (the scalar
    b_sm of the training split), ``n_iter_`` (boosting iterations run, >= 1), ``n_trees_`` (trees kept: 0 = the scalar),
    ``validation_loss_`` (held-out loss after 0, 1, ... trees), ``min_samples_leaf_``,
    ``features_``, ``metrics_``, ``data_hash_``, ``domain_``.
    """

    kind = "gbt"

    def __init__(self, mode="data", features=None, *, learning_rate=0.1, max_iter=500,
                 max_leaf_nodes=8, min_samples_leaf="auto", l2_regularization=0.0, max_bins=255,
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

    def _check_params(self):
        if not 2 <= int(self.max_bins) <= 256:
            raise ValueError(f"max_bins must be in 2 .. 256, got {self.max_bins}")
        if int(self.max_leaf_nodes) < 2:
            raise ValueError(f"max_leaf_nodes must be >= 2, got {self.max_leaf_nodes}")
        if not self.learning_rate > 0 or self.l2_regularization < 0:
            raise ValueError("learning_rate must be > 0 and l2_regularization >= 0")
        msl = self.min_samples_leaf
        if not (msl == "auto" or (isinstance(msl, (int, np.integer)) and msl >= 1)):
            raise ValueError(f"min_samples_leaf must be 'auto' or an integer >= 1, got {msl!r}")

    def _fit_features(self, F, y, w, split):
        self._check_params()
        tr, va = split
        msl = (auto_min_samples_leaf(y[tr] * w[tr], w[tr]) if self.min_samples_leaf == "auto"
               else int(self.min_samples_leaf))
        rng = np.random.default_rng(self.random_state)
        edges = [_bin_edges(F[tr, j], int(self.max_bins), rng) for j in range(F.shape[1])]
        codes = [np.searchsorted(e, F[:, j], side="left").astype(np.uint8)
                 for j, e in enumerate(edges)]
        grower = _Grower(codes, edges, msl, int(self.max_leaf_nodes),
                         float(self.l2_regularization))
        baseline = float(np.sum(w[tr] * y[tr]) / np.sum(w[tr]))
        pred = np.full(len(F), baseline)
        trees, losses = [], []

        def val_loss():
            return float(np.sum(w[va] * (y[va] - pred[va]) ** 2) / np.sum(w[va]))

        losses.append(val_loss())
        n_wait = int(self.n_iter_no_change)
        for _ in range(int(self.max_iter)):
            grad = w * (pred - y)
            tree, leaves = grower.grow(tr, grad, w, float(self.learning_rate))
            if len(leaves) == 1:
                break                                    # no split left that helps
            for rows, v in leaves:
                pred[rows] += v
            pred[va] += TreeEnsemble(0.0, [tree], F.shape[1]).predict(F[va])
            trees.append(tree)
            losses.append(val_loss())
            # scikit-learn's rule: stop when none of the last n_iter_no_change losses is below
            # the one before them (by _TOL)
            if len(losses) > n_wait and not any(
                    v < losses[-n_wait - 1] - _TOL for v in losses[-n_wait:]):
                break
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
