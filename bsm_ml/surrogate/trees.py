"""Boosted regression trees as plain numpy arrays: structural checks and evaluation.

A tree is five arrays of one length (its nodes; node 0 is the root):

- ``feature`` (int64): the feature index a node splits on, -1 at a leaf;
- ``threshold`` (float64): rows with ``x[feature] <= threshold`` go left;
- ``left``, ``right`` (int64): child node indices, -1 at a leaf;
- ``value`` (float64): the leaf's contribution to b (0 at internal nodes).

A model file is untrusted input, so ``check_tree`` verifies everything evaluation relies on
(dtypes, lengths, every index in range, a single root, no cycle, every node reachable, finite
numbers, feature indices within the model's features) before a tree is evaluated: a bad file
is a clear error, never a crash, a hang or a read past an array.

Evaluation (``TreeEnsemble.predict``) is one compiled loop (numba, imported and compiled on the
first prediction; the machine code is cached on disk). A tree with m <= ``MAX_TABLE_BITS``
internal nodes is a lookup table: the m comparisons ``x[feature] <= threshold`` of a row form an
m-bit code, and the table (built once, by walking the tree for every code) gives the leaf value;
the comparisons are independent of each other, so the loop runs them for a block of rows at a
time in SIMD registers. A larger tree is walked, ``node = child[2 node + (not x[feature] <=
threshold)]`` for a fixed number of steps (its depth; a leaf is its own child). The kernel only
ever sees the ensemble's own read-only copies of arrays that ``check_tree`` validated when the
ensemble was built, and a row array of the checked shape: every index it follows is in range
and every walk ends. The sum runs baseline first, then tree by tree, in float64, so b is
bit-identical to a per-row walk in Python, to the earlier numpy evaluator (commit 2e7bb3a), and
between a fitted and a reloaded ensemble (and equal, to float rounding, to the predictions of the
scikit-learn GradientBoostingRegressor the trees were exported from). One thread.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

__all__ = ["Tree", "TreeEnsemble", "check_tree", "MAX_TABLE_BITS"]

#: Largest number of internal nodes of a tree evaluated through a lookup table (2**10 entries).
MAX_TABLE_BITS = 10
#: Rows evaluated together, tree by tree (their comparisons fill SIMD registers; the block's
#: columns of X stay in the L1 cache).
_BLOCK = 256

_FIELDS = ("feature", "threshold", "left", "right", "value")


@dataclasses.dataclass(frozen=True)
class Tree:
    """The node arrays of one tree (module docstring)."""

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    value: np.ndarray

    def to_lists(self) -> dict:
        return {f: getattr(self, f).tolist() for f in _FIELDS}


def _array(values, name, kind):
    """An int64 / float64 array from a list of JSON numbers, refusing anything else (bools,
    strings, nested lists, floats where integers are required)."""
    if isinstance(values, np.ndarray):
        ok = values.ndim == 1 and (values.dtype.kind in "iu" if kind == "int"
                                   else values.dtype.kind in "fiu")
        if not ok:
            raise ValueError(f"{name}: expected a 1-D {kind} array, got {values.dtype} "
                             f"{values.shape}")
        return values.astype(np.int64 if kind == "int" else np.float64)
    if not isinstance(values, list):
        raise ValueError(f"{name}: expected a list, got {type(values).__name__}")
    allowed = (int,) if kind == "int" else (int, float)
    bad = [v for v in values if type(v) not in allowed]
    if bad:
        raise ValueError(f"{name}: expected {kind} values, got {bad[0]!r}")
    return np.asarray(values, dtype=np.int64 if kind == "int" else np.float64).reshape(-1)


def check_tree(arrays, n_features: int) -> Tree:
    """A validated ``Tree`` from a mapping of the five node arrays (lists or arrays).

    Raises ValueError naming the first problem: a missing or mistyped array, arrays of
    different lengths, an index out of range, a node with one child, a feature index outside
    ``0 .. n_features - 1``, a node with two parents or none (other than the root), a cycle or
    an unreachable node, a non-finite threshold or value.
    """
    if not isinstance(arrays, dict) or set(arrays) != set(_FIELDS):
        got = sorted(arrays) if isinstance(arrays, dict) else type(arrays).__name__
        raise ValueError(f"tree must have exactly the arrays {list(_FIELDS)}, got {got}")
    a = {f: _array(arrays[f], f, "float" if f in ("threshold", "value") else "int")
         for f in _FIELDS}
    n = len(a["feature"])
    if n == 0 or any(len(v) != n for v in a.values()):
        raise ValueError(f"tree arrays must have one equal, non-zero length, got "
                         f"{ {f: len(v) for f, v in a.items()} }")
    for f in ("threshold", "value"):
        if not np.all(np.isfinite(a[f])):
            raise ValueError(f"tree {f} has non-finite entries (node "
                             f"{int(np.flatnonzero(~np.isfinite(a[f]))[0])})")
    leaf = a["left"] == -1
    if np.any(leaf != (a["right"] == -1)):
        raise ValueError("a tree node has exactly one child")
    if np.any(leaf != (a["feature"] == -1)):
        raise ValueError("tree leaves must have feature -1 and internal nodes a feature index")
    internal = ~leaf
    feats = a["feature"][internal]
    if np.any((feats < 0) | (feats >= n_features)):
        raise ValueError(f"tree feature index {int(feats[(feats < 0) | (feats >= n_features)][0])}"
                         f" outside the model's {n_features} features")
    children = np.concatenate([a["left"][internal], a["right"][internal]])
    if np.any((children < 1) | (children >= n)):
        raise ValueError(f"tree child index {int(children[(children < 1) | (children >= n)][0])}"
                         f" outside 1 .. {n - 1} (the root, node 0, is nobody's child)")
    if len(children) != n - 1 or len(np.unique(children)) != n - 1:
        raise ValueError("tree nodes must each have exactly one parent (node 0 none): "
                         f"{n} nodes, {len(children)} child links, "
                         f"{len(np.unique(children))} distinct children")
    # One parent each and n - 1 links: a tree exactly when every node is reachable from the root
    # (a cycle cannot pass through the root, which has no parent, so it would be a component
    # the root does not reach; the walk below visits each node at most once and ends).
    seen = np.zeros(n, bool)
    frontier = np.array([0])
    while frontier.size:
        seen[frontier] = True
        frontier = frontier[internal[frontier]]
        frontier = np.concatenate([a["left"][frontier], a["right"][frontier]])
    if not seen.all():
        raise ValueError(f"tree nodes {np.flatnonzero(~seen)[:5].tolist()} are not reachable "
                         "from the root (a cycle or a detached part)")
    return Tree(**a)


def _depth(tree: Tree) -> int:
    depth = np.zeros(len(tree.feature), np.int64)
    order = [0]
    for node in order:                       # breadth first: parents before children
        if tree.feature[node] >= 0:
            for child in (tree.left[node], tree.right[node]):
                depth[child] = depth[node] + 1
                order.append(int(child))
    return int(depth.max())


def _lookup_table(tree: Tree):
    """(features, thresholds, table) of a tree with m internal nodes: bit i of a row's code is
    ``x[features[i]] <= thresholds[i]``; ``table[code]`` is the leaf the row reaches."""
    internal = np.flatnonzero(tree.feature >= 0)
    bit = np.zeros(len(tree.feature), np.int64)
    bit[internal] = np.arange(len(internal))
    codes = np.arange(2 ** len(internal))
    node = np.zeros(len(codes), np.int64)
    for _ in range(_depth(tree)):
        inner = tree.feature[node] >= 0
        go_left = (codes >> bit[node]) & 1 == 1
        node = np.where(inner, np.where(go_left, tree.left[node], tree.right[node]), node)
    return tree.feature[internal], tree.threshold[internal], tree.value[node]


@dataclasses.dataclass(frozen=True)
class _Packed:
    """All trees of an ensemble in flat read-only arrays, the kernel's only input besides X.

    Per tree k: ``bits[k]`` = m >= 0 (a table tree: its comparisons are ``cmp_feature``,
    ``cmp_threshold`` [cmp_start[k] : + m], its leaves ``table`` [table_start[k] : + 2**m]) or -1
    (a walked tree: node 0 at ``root[k]`` of ``feature``, ``threshold``, ``child`` (two entries
    per node, left and right; a leaf's are itself) and ``value``, ``depth[k]`` steps).
    """

    bits: np.ndarray
    cmp_start: np.ndarray
    table_start: np.ndarray
    root: np.ndarray
    depth: np.ndarray
    cmp_feature: np.ndarray
    cmp_threshold: np.ndarray
    table: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    child: np.ndarray
    value: np.ndarray


def _pack(trees) -> _Packed:
    n = len(trees)
    per_tree = {k: np.full(n, -1 if k == "bits" else 0, np.int64)
                for k in ("bits", "cmp_start", "table_start", "root", "depth")}
    cmp_f, cmp_t, tables, feature, threshold, child, value = [], [], [], [], [], [], []
    n_cmp = n_table = n_nodes = 0
    for k, t in enumerate(trees):
        internal = t.feature >= 0
        if np.sum(internal) <= MAX_TABLE_BITS:
            f, thr, table = _lookup_table(t)
            per_tree["bits"][k], per_tree["cmp_start"][k] = len(f), n_cmp
            per_tree["table_start"][k] = n_table
            cmp_f.append(f)
            cmp_t.append(thr)
            tables.append(table)
            n_cmp, n_table = n_cmp + len(f), n_table + len(table)
            continue
        nodes = n_nodes + np.arange(len(t.feature))
        per_tree["root"][k], per_tree["depth"][k] = n_nodes, _depth(t)
        # a leaf compares x[0] with 0 and is its own child on both sides: the walk of a fixed
        # number of steps stays there
        feature.append(np.where(internal, t.feature, 0))
        threshold.append(np.where(internal, t.threshold, 0.0))
        child.append(np.column_stack([np.where(internal, n_nodes + t.left, nodes),
                                      np.where(internal, n_nodes + t.right, nodes)]).ravel())
        value.append(t.value)
        n_nodes += len(t.feature)

    def flat(parts, dtype):
        a = np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)
        a.flags.writeable = False
        return a

    for a in per_tree.values():
        a.flags.writeable = False
    return _Packed(**per_tree, cmp_feature=flat(cmp_f, np.int64),
                   cmp_threshold=flat(cmp_t, np.float64), table=flat(tables, np.float64),
                   feature=flat(feature, np.int64), threshold=flat(threshold, np.float64),
                   child=flat(child, np.int64), value=flat(value, np.float64))


@functools.cache
def _kernel():
    """The compiled evaluation loop (module docstring); numba is imported here, on the first
    prediction, so that importing bsm_ml (and ``bsm-ml --help``) does not pay for it."""
    import numba

    @numba.njit(cache=True, nogil=True, boundscheck=False)
    def evaluate(Xt, baseline, bits, cmp_start, table_start, root, depth, cmp_feature,
                 cmp_threshold, table, feature, threshold, child, value, out):
        n = Xt.shape[1]
        code = np.empty(_BLOCK, np.int32)
        acc = np.empty(_BLOCK)
        for a in range(0, n, _BLOCK):
            m = min(_BLOCK, n - a)
            for i in range(m):
                acc[i] = baseline
            for k in range(bits.shape[0]):
                if bits[k] >= 0:
                    c = cmp_start[k]
                    if bits[k] == 0:
                        for i in range(m):
                            code[i] = 0
                    else:      # the first comparison sets the code (one pass less)
                        t = cmp_threshold[c]
                        x = Xt[cmp_feature[c], a:a + m]
                        for i in range(m):
                            code[i] = np.int32(1) if x[i] <= t else np.int32(0)
                    for j in range(1, bits[k]):
                        t = cmp_threshold[c + j]
                        x = Xt[cmp_feature[c + j], a:a + m]
                        w = np.int32(1) << j
                        # a sum of selected powers of two, not a conditional store: the loop
                        # then compiles to SIMD compares and adds
                        for i in range(m):
                            code[i] += w if x[i] <= t else np.int32(0)
                    s = table_start[k]
                    for i in range(m):
                        acc[i] += table[s + code[i]]
                else:
                    for i in range(m):
                        node = root[k]
                        for _ in range(depth[k]):
                            node = child[2 * node + (not Xt[feature[node], a + i]
                                                     <= threshold[node])]
                        acc[i] += value[node]
            for i in range(m):
                out[a + i] = acc[i]

    return evaluate


class TreeEnsemble:
    """``b(x) = baseline + sum_k tree_k(x)``: validated trees and their evaluation (module
    docstring). ``trees``: a list of ``Tree`` or of mappings of its five arrays (as a model
    file holds them); each is checked here (``check_tree``; an error names the tree), whoever
    built it, and the evaluator works on the ensemble's own read-only copies."""

    def __init__(self, baseline: float, trees, n_features: int):
        if not np.isfinite(baseline):
            raise ValueError(f"tree ensemble baseline {baseline} is not finite")
        self.baseline = float(baseline)
        self.n_features = int(n_features)
        self.trees = []
        for k, tree in enumerate(trees):
            arrays = tree if isinstance(tree, dict) else {f: getattr(tree, f) for f in _FIELDS}
            try:
                self.trees.append(check_tree(arrays, self.n_features))
            except ValueError as err:
                raise ValueError(f"tree {k}: {err}") from err
        self._packed = _pack(self.trees)

    def leaf_range(self):
        """(lowest, highest) value of a leaf in any tree (0, 0 without trees): the largest step
        one tree adds to the baseline."""
        if not self.trees:
            return 0.0, 0.0
        leaves = np.concatenate([t.value[t.feature < 0] for t in self.trees])
        return float(leaves.min()), float(leaves.max())

    def predict(self, X) -> np.ndarray:
        """b for every row of X (n, n_features), float64; a NaN feature compares as false (the
        row goes right), as ``x <= threshold`` does."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"X must have shape (n, {self.n_features}), got {X.shape}")
        out = np.full(X.shape[0], self.baseline)
        if self.trees and X.shape[0]:
            p = self._packed
            _kernel()(np.ascontiguousarray(X.T), self.baseline,
                      *(getattr(p, f.name) for f in dataclasses.fields(p)), out)
        return out
