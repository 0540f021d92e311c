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

Evaluation (``TreeEnsemble.predict``) is numpy only. A tree with m internal nodes is a lookup
table: the m comparisons ``x[feature] <= threshold`` of a row form an m-bit code, and the table
(built once, by walking the tree for every code) gives the leaf value. Rows are processed in
chunks that stay in the CPU cache, with preallocated buffers. Trees with more than
``MAX_TABLE_BITS`` internal nodes are walked level by level instead. The sum runs baseline
first, then tree by tree, so a fitted and a reloaded ensemble give bit-identical b (and the
same b as scikit-learn's HistGradientBoostingRegressor for the same trees).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Tree", "TreeEnsemble", "check_tree", "MAX_TABLE_BITS"]

#: Largest number of internal nodes of a tree evaluated through a lookup table (2**10 entries).
MAX_TABLE_BITS = 10
_CHUNK = 16384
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


class TreeEnsemble:
    """``b(x) = baseline + sum_k tree_k(x)``: validated trees and their evaluation (module
    docstring). ``trees``: a list of ``Tree`` (from ``check_tree``)."""

    def __init__(self, baseline: float, trees, n_features: int):
        if not np.isfinite(baseline):
            raise ValueError(f"tree ensemble baseline {baseline} is not finite")
        self.baseline = float(baseline)
        self.trees = list(trees)
        self.n_features = int(n_features)
        self._tables = [(_lookup_table(t) if np.sum(t.feature >= 0) <= MAX_TABLE_BITS
                         else (t, _depth(t))) for t in self.trees]

    def value_range(self):
        """(lowest, highest) b any row can get: the baseline plus each tree's extreme leaves."""
        lo = self.baseline + sum(float(np.min(t.value[t.feature < 0])) for t in self.trees)
        hi = self.baseline + sum(float(np.max(t.value[t.feature < 0])) for t in self.trees)
        return lo, hi

    def predict(self, X) -> np.ndarray:
        """b for every row of X (n, n_features), finite float64 values expected."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"X must have shape (n, {self.n_features}), got {X.shape}")
        Xt = np.ascontiguousarray(X.T)
        out = np.empty(X.shape[0])
        size = min(_CHUNK, max(X.shape[0], 1))
        bits, cmp_, shifted = (np.empty(size, np.intp), np.empty(size, bool),
                               np.empty(size, np.intp))
        for a in range(0, X.shape[0], _CHUNK):
            xs = Xt[:, a:a + _CHUNK]
            c = xs.shape[1]
            b = np.full(c, self.baseline)
            for entry in self._tables:
                if isinstance(entry[0], Tree):
                    b += _walk(entry[0], entry[1], xs)
                    continue
                feats, thresholds, table = entry
                code = bits[:c]
                code[:] = 0
                for i in range(len(feats)):
                    np.less_equal(xs[feats[i]], thresholds[i], out=cmp_[:c])
                    np.left_shift(cmp_[:c], i, out=shifted[:c], dtype=np.intp)
                    np.bitwise_or(code, shifted[:c], out=code)
                b += table[code]
            out[a:a + c] = b
        return out


def _walk(tree: Tree, depth: int, xs) -> np.ndarray:
    """Leaf values of the rows (columns of ``xs``, shape (n_features, c)), level by level."""
    c = xs.shape[1]
    node = np.zeros(c, np.int64)
    cols = np.arange(c)
    feature = np.maximum(tree.feature, 0)
    for _ in range(depth):
        inner = tree.feature[node] >= 0
        go_left = xs[feature[node], cols] <= tree.threshold[node]
        node = np.where(inner, np.where(go_left, tree.left[node], tree.right[node]), node)
    return tree.value[node]
