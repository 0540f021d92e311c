"""The null-additive-bias losses (docs/method.md sections 7-8), in numpy and torch, shared by all
models.

With t_i the polarisation along the PSF direction (chi_par, or its PSF-induced part with
simulation truth) and s_i the polarisation the PSF induces at b = 1 (features.py), the residual
after the correction is ``r_i = t_i - b(x_i) s_i``. The condition: ``sum_{i in g} r_i = 0`` in
every region g of feature space.

- ``null_scalar``: the one b that nulls the whole sample, ``b = sum t / sum s``.
- ``group_null_loss``: ``L = sum_g (sum_{i in g} r_i)^2 / sum_{i in g} var_i``, a chi^2 of the
  group mean residuals (about one per group when the condition holds).
- The leaf-exact weighted form used by the trees: least squares on ``y = t / s`` with weight
  ``w = s``, ``sum_i s_i (y_i - b)^2 = sum_i (t_i - b s_i)^2 / s_i``. Its stationary point for a
  constant b in a region is ``sum_i s_i (y_i - b) = sum_i (t_i - b s_i) = 0``, i.e. the null
  condition exactly (b = sum t / sum s, the s-weighted mean of y). Note that weight s^2 would give
  the ordinary least-squares b = sum s t / sum s^2 instead, which is not the null condition.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

__all__ = ["null_scalar", "leaf_target", "group_null_loss", "group_null_loss_torch",
           "binned_null_chi2", "quantile_bins"]


def null_scalar(t, s) -> float:
    """The scalar boost nulling the mean residual of a sample: ``sum t / sum s`` (docs/method.md 7)."""
    total = float(np.sum(s))
    if not total > 0:
        raise ValueError(f"null_scalar: sum of s is {total}, must be > 0")
    return float(np.sum(t)) / total


def leaf_target(t, s):
    """(y, w) = (t / s, s): target and sample weight of the leaf-exact least squares (module
    docstring). Requires s > 0 (rows with s <= 0 carry no information on b; drop them)."""
    s = np.asarray(s, float)
    if np.any(~(s > 0)):
        raise ValueError("leaf_target: s must be > 0 for every row (drop the others first)")
    return np.asarray(t, float) / s, s


def group_null_loss(r, groups, var) -> float:
    """``sum_g (sum_{i in g} r_i)^2 / sum_{i in g} var_i`` over the integer labels ``groups``
    (numpy). Groups with zero total variance are skipped."""
    groups = np.asarray(groups)
    num = np.bincount(groups, weights=r) ** 2
    den = np.bincount(groups, weights=var)
    use = den > 0
    return float(np.sum(num[use] / den[use]))


def group_null_loss_torch(r, groups, var, n_groups: int):
    """Torch version of ``group_null_loss`` (differentiable in r; pass ``var`` detached)."""
    import torch
    num = torch.zeros(n_groups, dtype=r.dtype, device=r.device).index_add_(0, groups, r)
    den = torch.zeros(n_groups, dtype=r.dtype, device=r.device).index_add_(0, groups, var)
    use = den > 0
    return torch.sum(num[use] ** 2 / den[use])


def quantile_bins(values, n_bins: int):
    """(edges, index): ``n_bins`` quantile bins of ``values`` and the bin of every value.

    Repeated edges (features with few distinct values, e.g. exposure-level ones) are merged,
    so there may be fewer bins; a constant column is one bin with edges (v, v). The outer
    edges are the extremes and every value is in a bin.
    """
    values = np.asarray(values, float)
    edges = np.unique(np.quantile(values, np.linspace(0.0, 1.0, n_bins + 1)))
    if edges.size < 2:
        edges = np.repeat(edges, 2)
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, edges.size - 2)
    return edges, idx


def binned_null_chi2(values, r, n_bins: int = 20) -> dict:
    """Residual additive bias in ``n_bins`` quantile bins of ``values``: the test of the null
    condition in one feature.

    Per bin: mean residual ``c``, its error ``sigma = std(r) / sqrt(n)``; ``chi2 = sum (c /
    sigma)^2`` with one degree of freedom per bin (the condition fixes every bin mean to zero)
    and its p-value. Features with few distinct values (exposure-level ones) get fewer bins:
    repeated quantile edges are merged. Returns a dict with arrays ``edges``, ``c``,
    ``sigma``, ``n`` and scalars ``chi2``, ``ndof``, ``p``.
    """
    values, r = np.asarray(values, float), np.asarray(r, float)
    edges, idx = quantile_bins(values, n_bins)
    n_bins = len(edges) - 1
    n = np.bincount(idx, minlength=n_bins).astype(float)
    if np.any(n < 2):
        raise ValueError(f"binned_null_chi2: a quantile bin has fewer than 2 rows (n={n})")
    c = np.bincount(idx, weights=r, minlength=n_bins) / n
    var = (np.bincount(idx, weights=r * r, minlength=n_bins) - n * c * c) / (n - 1)
    sigma = np.sqrt(var / n)
    chi2 = float(np.sum((c / sigma) ** 2))
    return {"edges": edges, "c": c, "sigma": sigma, "n": n, "chi2": chi2, "ndof": n_bins,
            "p": float(stats.chi2.sf(chi2, n_bins))}
