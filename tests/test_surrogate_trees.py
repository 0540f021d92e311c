"""The compiled tree evaluator (bsm_ml/surrogate/trees.py) against independent evaluations:
a plain-Python walk of the node arrays and the numpy evaluator it replaced (commit 2e7bb3a),
on random trees of every shape, including ties at thresholds and trees too large for a
lookup table."""

import dataclasses
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bsm_ml.surrogate.trees import MAX_TABLE_BITS, Tree, TreeEnsemble, check_tree

N_FEATURES = 4
#: The last commit with the numpy lookup-table evaluator.
OLD_EVALUATOR = "2e7bb3a"


def random_tree(rng, n_leaves, n_features=N_FEATURES):
    """A tree grown by splitting random leaves, its nodes numbered in a random order (node 0
    the root); thresholds on a coarse grid, so that rows on the grid tie with them."""
    feature, threshold, left, right = [-1], [0.0], [-1], [-1]
    leaves = [0]
    while len(leaves) < n_leaves:
        node = leaves.pop(rng.integers(len(leaves)))
        feature[node] = int(rng.integers(n_features))
        threshold[node] = float(rng.integers(-4, 5)) / 2
        left[node], right[node] = len(feature), len(feature) + 1
        for _ in range(2):
            feature.append(-1)
            threshold.append(0.0)
            left.append(-1)
            right.append(-1)
            leaves.append(len(feature) - 1)
    n = len(feature)
    new = np.concatenate([[0], 1 + rng.permutation(n - 1)])       # old index -> new index
    arrays = {k: np.empty(n, np.int64) for k in ("feature", "left", "right")}
    arrays.update(threshold=np.empty(n), value=np.zeros(n))
    for old in range(n):
        arrays["feature"][new[old]] = feature[old]
        arrays["threshold"][new[old]] = threshold[old]
        arrays["left"][new[old]] = new[left[old]] if left[old] >= 0 else -1
        arrays["right"][new[old]] = new[right[old]] if right[old] >= 0 else -1
    leaf = arrays["feature"] < 0
    arrays["value"][leaf] = rng.normal(0, 0.1, leaf.sum())
    return check_tree(arrays, n_features)


def python_walk(baseline, trees, X):
    """b per row: a Python float sum, baseline first, then tree by tree."""
    out = []
    for x in X:
        b = baseline
        for t in trees:
            node = 0
            while t.feature[node] >= 0:
                node = t.left[node] if x[t.feature[node]] <= t.threshold[node] else t.right[node]
            b += t.value[node]
        out.append(b)
    return np.array(out)


def random_rows(rng, n):
    """Rows on the thresholds' grid (ties) and between it, and a few far outside."""
    X = np.where(rng.random((n, N_FEATURES)) < 0.3, rng.integers(-4, 5, (n, N_FEATURES)) / 2,
                 rng.normal(0, 1.5, (n, N_FEATURES)))
    X[:5] = [[-1e300, 1e300, 0.0, -0.0]] * 5
    return X


@pytest.fixture(scope="module")
def ensemble():
    rng = np.random.default_rng(19)
    # 1 leaf (a constant tree), the usual 8, the table limit and past it (walked trees)
    sizes = [1, 2, 8, 8, 3, MAX_TABLE_BITS + 1, MAX_TABLE_BITS + 2, 40, 8, 5]
    trees = [random_tree(rng, s) for s in sizes]
    assert any(np.sum(t.feature >= 0) > MAX_TABLE_BITS for t in trees)
    return TreeEnsemble(0.37, trees, N_FEATURES)


def test_equals_a_python_walk_bit_for_bit(ensemble):
    X = random_rows(np.random.default_rng(5), 1000)      # not a multiple of the row block
    np.testing.assert_array_equal(ensemble.predict(X), python_walk(0.37, ensemble.trees, X))


def test_input_layouts_and_sizes(ensemble):
    X = random_rows(np.random.default_rng(6), 300)
    b = ensemble.predict(X)
    np.testing.assert_array_equal(ensemble.predict(np.asfortranarray(X)), b)
    x32 = X[5:].astype(np.float32)                   # (not the +-1e300 rows)
    np.testing.assert_array_equal(ensemble.predict(x32), python_walk(0.37, ensemble.trees, x32))
    np.testing.assert_array_equal(ensemble.predict(X[::2]), b[::2])
    assert ensemble.predict(np.empty((0, N_FEATURES))).shape == (0,)
    np.testing.assert_array_equal(TreeEnsemble(1.5, [], N_FEATURES).predict(X), 1.5)
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        ensemble.predict(X[:, :3])


def test_nan_goes_right_as_in_the_walk():
    rng = np.random.default_rng(7)
    trees = [random_tree(rng, 8) for _ in range(5)] + [random_tree(rng, 30)]
    X = random_rows(rng, 200)
    X[rng.random(X.shape) < 0.2] = np.nan
    np.testing.assert_array_equal(TreeEnsemble(0.0, trees, N_FEATURES).predict(X),
                                  python_walk(0.0, trees, X))


def test_only_validated_private_arrays_reach_the_kernel():
    """A Tree built directly (not by check_tree) is checked by the ensemble, and changing the
    caller's arrays afterwards does not change what the ensemble evaluates."""
    rng = np.random.default_rng(8)
    tree = random_tree(rng, 8)
    bad = {f: getattr(tree, f).copy() for f in ("feature", "threshold", "left", "right", "value")}
    bad["left"][0] = 10 ** 6
    with pytest.raises(ValueError, match="child index 1000000"):
        TreeEnsemble(0.0, [Tree(**bad)], N_FEATURES)
    with pytest.raises(ValueError, match="feature index"):
        TreeEnsemble(0.0, [tree], int(tree.feature.max()))
    mine = Tree(**{f: getattr(tree, f).copy() for f in bad})
    ens = TreeEnsemble(0.0, [mine], N_FEATURES)
    X = random_rows(rng, 100)
    b = ens.predict(X)
    mine.left[:] = 10 ** 6
    mine.feature[mine.feature >= 0] = 99999
    np.testing.assert_array_equal(ens.predict(X), b)


def _old_evaluator():
    """bsm_ml/surrogate/trees.py at OLD_EVALUATOR, from the repository's history."""
    repo = Path(__file__).resolve().parents[1]
    try:
        source = subprocess.run(["git", "-C", str(repo), "show",
                                 f"{OLD_EVALUATOR}:bsm_ml/surrogate/trees.py"],
                                capture_output=True, text=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip(f"git history with commit {OLD_EVALUATOR} not available")
    spec = importlib.util.spec_from_loader("old_trees", loader=None)
    module = importlib.util.module_from_spec(spec)
    exec(compile(source, f"{OLD_EVALUATOR}:trees.py", "exec"), module.__dict__)
    sys.modules.pop("old_trees", None)
    return module


@pytest.mark.parametrize("shipped", [None, "euclid_gbt.json"])
def test_equals_the_numpy_evaluator_it_replaced(ensemble, shipped):
    old = _old_evaluator()
    if shipped is None:
        ens, X = ensemble, random_rows(np.random.default_rng(9), 5000)
    else:
        from bsm_ml.surrogate import load
        ens = load(Path(__file__).resolve().parents[1] / "models" / shipped).ensemble_
        # rows around the model's own thresholds, so that every branch is taken
        rng = np.random.default_rng(10)
        thr = [np.concatenate([[0.0]] + [t.threshold[t.feature == j] for t in ens.trees])
               for j in range(ens.n_features)]
        X = np.column_stack([rng.choice(t, 20000) * (1 + rng.normal(0, 1e-3, 20000))
                             for t in thr])
    trees = [old.Tree(**{f.name: getattr(t, f.name) for f in dataclasses.fields(old.Tree)}) for t in ens.trees]
    np.testing.assert_array_equal(ens.predict(X),
                                  old.TreeEnsemble(ens.baseline, trees, ens.n_features).predict(X))
