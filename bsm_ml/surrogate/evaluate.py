"""Held-out evaluation of b_sm(x) models against the scalar b_sm (method.md 8, "Uses").

On simulated fields that no model saw (matched shear-sign, rotated and PSF-sign variants), each
boost -- the scalar b_sm of the training set and the per-row predictions of the models, on all
five mcal types -- corrects the same catalogue, and the estimators of ``bsm_ml.calibrate.bias``
are computed:

- overall: m, c1, c2 and c_psf1, c_psf2 (the PSF-induced additive bias, from the PSF-sign
  difference: the quantity b is fixed by);
- in quantile bins of catalogue columns (magnitude, size, noise, PSF ellipticity, ...): c_psf
  per bin, with chi^2 = sum over bins and both components of (c_psf / error)^2 against
  2 x n_bins degrees of freedom. A boost that is right everywhere gives chi^2 ~ dof; a scalar
  b_sm where the true boost varies with the column leaves a pattern (too little correction in
  some bins, too much in others) that the chi^2 sees even when the overall c_psf is zero.
- changes against the first boost (the scalar): Delta m, Delta c_psf overall and per bin.

Errors are bootstrap errors over fields (``bsm_ml.calibrate.response``) with ONE set of field
resampling weights for every boost and every binning, so the changes are paired: shape and
pixel noise, common to all boosts, cancel in Delta m. Bins are the quantile bins of
``bsm_ml.calibrate.boost.bin_rows`` (each row binned on its own value in every mcal type).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from ..calibrate.bias import bias_from_sums
from ..calibrate.boost import bin_rows
from ..calibrate.response import _std, bootstrap_weights, reduce_catalogue
from ..calibrate.selection import Selection
from ..catalog import with_derived_columns

__all__ = ["evaluate_boosts", "plot_evaluation", "ESTIMATES"]

#: The estimators reported per boost (and per bin).
ESTIMATES = ("m", "c1", "c2", "c_psf1", "c_psf2")


def _replicates(cat, b, selection, weights, fields, bin_index=None, n_bins=1, source=""):
    sums = reduce_catalogue(cat, b=b, selection=selection, bin_index=bin_index, n_bins=n_bins,
                            source=source)
    if not np.array_equal(sums.fields, fields):
        raise ValueError(f"{source}: a binning or boost left out whole fields; the paired "
                         "errors need every field in every reduction")
    est = bias_from_sums(sums.resampled(weights=weights), sums.classes, sums.step)
    return {k: est[k] for k in ESTIMATES}, sums


def evaluate_boosts(cat: pd.DataFrame, b_rows: dict, *, bins: dict,
                    selection: Selection = Selection(), n_boot: int = 200, seed: int = 0,
                    source: str = "catalogue"):
    """m and c of ``cat`` for every boost in ``b_rows``, overall and in bins (module docstring).

    Parameters
    ----------
    cat : held-out catalogue with the five mcal types and matched variants.
    b_rows : name -> float or per-row array of len(cat); the first is the reference of the
        changes (the scalar b_sm).
    bins : column -> number of quantile bins (columns of the catalogue or
        ``bsm_ml.catalog.DERIVED_COLUMNS``).

    Returns
    -------
    (overall, binned): ``overall`` one row per boost with ESTIMATES, their ``_err``, and
    ``d_<est>``, ``d_<est>_err`` (change against the first boost, paired errors); ``binned``
    one row per (column, bin, boost) with ``lo``, ``hi``, ``mean``, ``n`` and the same
    quantities, plus per (column, boost) ``chi2`` and ``dof`` of c_psf over the bins and its
    ``p_chi2`` (repeated on the column's rows).
    """
    if not b_rows:
        raise ValueError("evaluate_boosts: no boosts given")
    for name, b in b_rows.items():
        if np.ndim(b) and np.shape(b) != (len(cat),):
            raise ValueError(f"evaluate_boosts: boost {name!r} has shape {np.shape(b)}, the "
                             f"catalogue {len(cat)} rows")
        if not np.all(np.isfinite(b)):
            raise ValueError(f"evaluate_boosts: boost {name!r} has non-finite values "
                             "(non-finite features?)")
    cat = with_derived_columns(cat, bins, source)
    names = list(b_rows)
    first = reduce_catalogue(cat, b=b_rows[names[0]], selection=selection, source=source)
    weights = bootstrap_weights(first.n_fields, n_boot, np.random.default_rng(seed))

    def table(reps, extra):
        rows = []
        for name in names:
            row = {**extra, "b": name}
            for est in ESTIMATES:
                r, r0 = reps[name][est], reps[names[0]][est]
                row[est], row[est + "_err"] = float(r[0]), float(_std(r))
                row["d_" + est], row["d_" + est + "_err"] = float(r[0] - r0[0]), float(
                    _std(r - r0))
            rows.append(row)
        return rows

    overall = {name: {k: v[..., 0] for k, v in _replicates(
        cat, b, selection, weights, first.fields, source=source)[0].items()}
        for name, b in b_rows.items()}
    overall = pd.DataFrame(table(overall, {}))

    binned = []
    for column, n in bins.items():
        values, index, edges, noshear = bin_rows(cat, column, n, selection=selection,
                                                 source=source)
        n_bins = edges.size - 1
        counts = np.bincount(index[noshear & (index >= 0)], minlength=n_bins)
        mean = (np.bincount(index[noshear & (index >= 0)],
                            weights=values[noshear & (index >= 0)], minlength=n_bins)
                / np.maximum(counts, 1))
        reps = {name: _replicates(cat, b, selection, weights, first.fields, index, n_bins,
                                  source)[0] for name, b in b_rows.items()}
        for j in range(n_bins):
            rows = table({name: {k: v[..., j] for k, v in r.items()}
                          for name, r in reps.items()},
                         {"column": column, "bin": j, "lo": edges[j], "hi": edges[j + 1],
                          "mean": mean[j], "n": int(counts[j])})
            binned += rows
    binned = pd.DataFrame(binned)
    if len(binned):
        pulls = ((binned["c_psf1"] / binned["c_psf1_err"]) ** 2
                 + (binned["c_psf2"] / binned["c_psf2_err"]) ** 2)
        grouped = pulls.groupby([binned["column"], binned["b"]])
        binned["chi2"] = grouped.transform("sum")
        binned["dof"] = 2 * grouped.transform("size")
        binned["p_chi2"] = stats.chi2.sf(binned["chi2"], binned["dof"])
    return overall, binned


def plot_evaluation(binned: pd.DataFrame, overall: pd.DataFrame, path, *,
                    allocation: float = 5.2e-5, title: str | None = None) -> None:
    """c_psf1 and c_psf2 per bin of every column for each boost (1-sigma error bars), with the
    shape-measurement allocation |c| < ``allocation`` shaded; chi^2 / dof in the legend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = list(dict.fromkeys(binned["column"]))
    fig, axes = plt.subplots(2, len(columns), figsize=(3.3 * len(columns), 5.2),
                             squeeze=False, sharey="row")
    names = list(overall["b"])
    for k, column in enumerate(columns):
        t = binned[binned["column"] == column]
        for row, est in enumerate(("c_psf1", "c_psf2")):
            ax = axes[row, k]
            ax.axhspan(-allocation, allocation, color="0.85", lw=0)
            ax.axhline(0, color="0.5", lw=0.6)
            for i, name in enumerate(names):
                u = t[t["b"] == name]
                shift = (i - (len(names) - 1) / 2) * 0.03 * (u["mean"].max() - u["mean"].min())
                ax.errorbar(u["mean"] + shift, u[est], u[est + "_err"], fmt="o-", ms=3,
                            capsize=2, color=f"C{i}",
                            label=f"{name}: chi2 {u['chi2'].iloc[0]:.0f}/{u['dof'].iloc[0]}")
            ax.set_xlabel(column)
            if k == 0:
                ax.set_ylabel(est)
            if row == 0:
                ax.legend(fontsize=6)
    ref = names[0]
    d = "; ".join(f"{n} - {ref}: dm = {r['d_m']:.1e} +- {r['d_m_err']:.1e}"
                  for n, r in overall.set_index("b").iloc[1:].iterrows())
    fig.suptitle((title or "held-out residual PSF leakage") + (f"\n{d}" if d else ""),
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
