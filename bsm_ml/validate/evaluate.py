"""Held-out evaluation of b_sm(x) models against the scalar b_sm (docs/method.md 8, "Uses").

On simulated fields that no model saw (matched shear-sign, rotated and PSF-sign variants), each
boost -- the scalar b_sm of the training set and the per-row predictions of the models, on all
five mcal types -- corrects the same catalogue, and the estimators of ``bsm_ml.calibrate.shear_bias``
are computed:

- overall: m, c1, c2, c_psf1, c_psf2 (sky frame; c_psf from the PSF-sign difference) and
  c_par, c_perp: the mean corrected polarisation along and across each galaxy's PSF
  anisotropy (``features.psf_frame_view``) over all variants, divided by the response. The
  PSF-induced bias is along the PSF, with the same sign whatever the PSF's orientation, so
  c_par measures it on fields whose PSF ellipticities point every way (in the sky frame
  their leakages cancel); in a +e / -e pair the frame turns by 90 degrees, so the intrinsic
  shape enters chi_par with opposite signs and cancels, like the shear in the +g / -g pair.
- in quantile bins of catalogue columns (magnitude, size, noise, PSF ellipticity, ...): the
  same per bin, with chi^2 = sum over bins of (c_par / error)^2 against n_bins degrees of
  freedom (bins treated as independent: they hold different galaxies). A boost that is right
  everywhere gives chi^2 ~ dof; a scalar b_sm where the true boost varies with the column
  leaves a pattern (too little correction in some bins, too much in others) that the chi^2
  sees even when the overall c_par is zero.
- changes against the first boost (the scalar): Delta m, Delta c_psf overall and per bin.

Errors are bootstrap errors over fields (``bsm_ml.calibrate.response``) with ONE set of field
resampling weights for every boost and every binning, so the changes are paired: shape and
pixel noise, common to all boosts, cancel in Delta m. Bins are the quantile bins of
``bsm_ml.calibrate.boost_factor.bin_rows`` (each row binned on its own value in every mcal type).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from ..calibrate.boost_factor import bin_rows
from ..calibrate.response import (
    CHI_CORR,
    TRUE_G,
    bootstrap_error,
    bootstrap_weights,
    component,
    reduce_catalogue,
    shear_from_sums,
)
from ..calibrate.selection import Selection, select
from ..calibrate.shear_bias import bias_from_sums, estimate_reasons
from ..catalog import with_derived_columns
from ..surrogate.features import psf_frame_view
from ..surrogate.loss import quantile_bins

__all__ = ["evaluate_boosts", "correction_response", "truth_residuals", "ESTIMATES"]

#: The estimators reported per boost (and per bin).
ESTIMATES = ("m", "c1", "c2", "c_psf1", "c_psf2", "c_par", "c_perp", "R")


def _replicates(cat, view, b, selection, weights, fields, bin_index=None, n_bins=1,
                source=""):
    """Replicates (1 + n_boot, n_bins) of ESTIMATES; ``view`` is ``psf_frame_view(cat)``."""
    sums = reduce_catalogue(cat, b=b, selection=selection, bin_index=bin_index, n_bins=n_bins,
                            source=source)
    par = reduce_catalogue(view, b=b, selection=selection, bin_index=bin_index, n_bins=n_bins,
                           source=source)
    for s in (sums, par):
        if not np.array_equal(s.fields, fields):
            raise ValueError(f"{source}: a binning or boost left out whole fields; the paired "
                             "errors need every field in every reduction")
    est = bias_from_sums(sums.resampled(weights=weights), sums.classes, sums.step)
    out = {k: est[k] for k in ESTIMATES if k in est}
    # The response is frame independent: the sky-frame one divides the PSF-frame means.
    mean = shear_from_sums(par.resampled(weights=weights).sum(axis=-4), par.step).mean_of(
        "noshear")
    out["c_par"] = mean[..., 0] / est["R"]
    out["c_perp"] = mean[..., 1] / est["R"]
    return out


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
    quantities, plus per (column, boost) ``chi2`` and ``dof`` of c_par over the bins and its
    ``p_chi2`` (repeated on the column's rows). ``overall.attrs["reasons"]``: {estimate: why}
    for the estimates the catalogue's variants leave undefined (NaN), e.g. m without
    shear-sign variants (``bsm_ml.calibrate.shear_bias.estimate_reasons``).
    """
    if not b_rows:
        raise ValueError("evaluate_boosts: no boosts given")
    selected = select(cat, selection)
    for name, b in b_rows.items():
        if np.ndim(b) and np.shape(b) != (len(cat),):
            raise ValueError(f"evaluate_boosts: boost {name!r} has shape {np.shape(b)}, the "
                             f"catalogue {len(cat)} rows")
        # Rows the selection drops (flagged measurements) may have no features and no b.
        bad = ~np.isfinite(np.broadcast_to(b, (len(cat),))) & selected
        if bad.any():
            raise ValueError(f"evaluate_boosts: boost {name!r} is not finite in "
                             f"{int(bad.sum())} selected row(s) (non-finite features?)")
    cat = with_derived_columns(cat, bins, source)
    view = psf_frame_view(cat)
    names = list(b_rows)
    first = reduce_catalogue(cat, b=b_rows[names[0]], selection=selection, source=source)
    weights = bootstrap_weights(first.n_fields, n_boot, np.random.default_rng(seed))

    def table(reps, extra):
        rows = []
        for name in names:
            row = {**extra, "b": name}
            for est in ESTIMATES:
                r, r0 = reps[name][est], reps[names[0]][est]
                row[est], row[est + "_err"] = float(r[0]), float(bootstrap_error(r))
                row["d_" + est], row["d_" + est + "_err"] = float(r[0] - r0[0]), float(
                    bootstrap_error(r - r0))
            rows.append(row)
        return rows

    overall = {name: {k: v[..., 0] for k, v in _replicates(
        cat, view, b, selection, weights, first.fields, source=source).items()}
        for name, b in b_rows.items()}
    overall = pd.DataFrame(table(overall, {}))
    overall.attrs["reasons"] = estimate_reasons(bias_from_sums(first.data[None], first.classes,
                                                               first.step))

    binned = []
    for column, n in bins.items():
        values, index, edges, noshear = bin_rows(cat, column, n, selection=selection,
                                                 source=source)
        n_bins = edges.size - 1
        counts = np.bincount(index[noshear & (index >= 0)], minlength=n_bins)
        mean = (np.bincount(index[noshear & (index >= 0)],
                            weights=values[noshear & (index >= 0)], minlength=n_bins)
                / np.maximum(counts, 1))
        reps = {name: _replicates(cat, view, b, selection, weights, first.fields, index, n_bins,
                                  source) for name, b in b_rows.items()}
        for j in range(n_bins):
            rows = table({name: {k: v[..., j] for k, v in r.items()}
                          for name, r in reps.items()},
                         {"column": column, "bin": j, "lo": edges[j], "hi": edges[j + 1],
                          "mean": mean[j], "n": int(counts[j])})
            binned += rows
    binned = pd.DataFrame(binned)
    if len(binned):
        pulls = (binned["c_par"] / binned["c_par_err"]) ** 2
        grouped = pulls.groupby([binned["column"], binned["b"]])
        binned["chi2"] = grouped.transform("sum")
        binned["dof"] = grouped.transform("size")
        binned["p_chi2"] = stats.chi2.sf(binned["chi2"], binned["dof"])
    return overall, binned


def correction_response(cat: pd.DataFrame, b_rows: dict, *, selection: Selection = Selection(),
                        n_boot: int = 200, seed: int = 0,
                        source: str = "catalogue") -> pd.DataFrame:
    """Where a boost's Delta m comes from: the shear response of its change to the correction.

    Against the first boost b_0, a boost b changes every corrected polarisation by
    D = (b - b_0) P^sm p (per row, per mcal type; ``b`` per row when it is a model). The
    estimator of ``bsm_ml.calibrate.shear_bias`` then changes by

        Delta m_a ~ M - T_a,    M = (M_11 + M_22) / 2,

    with T_a = (<D_a>_noshear(+g) - <D_a>_noshear(-g)) / (g_a(+) - g_a(-)) / R the response
    of D to the true shear of the +-g variants, M_aa = (<D_a>_ap - <D_a>_am) / (2 step) / R the
    response that MetaCalibration measures (both pooled over the variants sheared along a,
    like the response of m_a), and R the response of b_0 (docs/method.md 5). A correction that
    MetaCalibration calibrates exactly has T_a = M_aa; m uses the mean response of the two
    components, so a D with M_11 != M_22 also moves m_a.

    Returns one row per boost after the first with, per component a: ``Ta``, ``Ma`` (M_aa),
    ``Mbara`` (M), each divided by R, ``dma_pred`` and ``dma`` (the exact change of m_a), with
    paired bootstrap errors over fields (``_err``, from ``seed``); NaN for a component without
    +-g variants.
    """
    names = list(b_rows)
    if len(names) < 2:
        raise ValueError("correction_response: needs a reference boost and at least one more")
    sums = {name: reduce_catalogue(cat, b=b, selection=selection, source=source)
            for name, b in b_rows.items()}
    ref = sums[names[0]]
    weights = bootstrap_weights(ref.n_fields, n_boot, np.random.default_rng(seed))
    ref_sums = ref.resampled(weights=weights)
    ref_est = bias_from_sums(ref_sums, ref.classes, ref.step)
    rows = []
    for name in names[1:]:
        data = sums[name].resampled(weights=weights)
        if data.shape != ref_sums.shape:
            raise ValueError(f"{source}: boost {name!r} selects other fields or classes")
        est = bias_from_sums(data, ref.classes, ref.step)
        d = component(ref_sums, CHI_CORR) - component(data, CHI_CORR)   # sums of D, (..., 2)
        n = component(ref_sums, ("n",))
        row = {"b": name}
        for a in (0, 1):
            sign = ref.classes[f"g{a + 1}_sign"].to_numpy()
            nan = np.full(len(ref_sums), np.nan)
            row[f"dm{a + 1}"] = est[f"m{a + 1}"][..., 0] - ref_est[f"m{a + 1}"][..., 0]
            if not ((sign > 0).any() and (sign < 0).any()):
                for key in (f"T{a + 1}", f"M{a + 1}", f"Mbar{a + 1}", f"dm{a + 1}_pred"):
                    row[key] = nan
                continue
            # The classes m_a uses, pooled as for its response.
            sheared = sign != 0
            R = shear_from_sums(ref_sums[:, sheared].sum(axis=1), ref.step).R[..., 0]
            mean = d[:, sheared].sum(axis=1) / n[:, sheared].sum(axis=1)  # (..., 5, n_bins, 2)
            m11 = (component(mean, mcal="1p")[:, 0, 0]
                   - component(mean, mcal="1m")[:, 0, 0]) / (2 * ref.step) / R
            m22 = (component(mean, mcal="2p")[:, 0, 1]
                   - component(mean, mcal="2m")[:, 0, 1]) / (2 * ref.step) / R
            g = {}
            for label, keep in (("+", sign > 0), ("-", sign < 0)):
                ns_ref = component(ref_sums[:, keep], mcal="noshear")[..., 0, :]
                ns_d = component(d[:, keep], mcal="noshear")[..., 0, a]
                nk = component(ns_ref, "n").sum(axis=1)
                g[label] = (ns_d.sum(axis=1) / nk, component(ns_ref, TRUE_G[a]).sum(axis=1) / nk)
            row[f"T{a + 1}"] = (g["+"][0] - g["-"][0]) / (g["+"][1] - g["-"][1]) / R
            row[f"M{a + 1}"] = (m11, m22)[a]
            row[f"Mbar{a + 1}"] = 0.5 * (m11 + m22)
            row[f"dm{a + 1}_pred"] = row[f"Mbar{a + 1}"] - row[f"T{a + 1}"]
        out = {"b": name}
        for key in ("T1", "M1", "Mbar1", "dm1_pred", "dm1", "T2", "M2", "Mbar2", "dm2_pred",
                    "dm2"):
            out[key], out[key + "_err"] = float(row[key][0]), float(bootstrap_error(row[key]))
        rows.append(out)
    return pd.DataFrame(rows)


def _clustered_bins(values, r, clusters, n_bins, *, rng: np.random.Generator | None = None,
                    n_flips: int = 1999):
    """Mean of ``r`` in quantile bins of ``values`` with errors clustered by ``clusters``.

    The variance of a bin mean is sum over clusters of (sum of r - c in the cluster)^2 / n^2,
    so rows that share a cluster (the variants of one galaxy, the galaxies of one field) count
    as correlated. Bins as in loss.binned_null_chi2 (loss.quantile_bins).

    ``p`` compares chi^2 = sum (c / sigma)^2 with the chi^2 distribution, which assumes each
    sigma is known. A bin of a field-level column (noise_sigma, the PSF) holds few whole
    fields, whose sums can be heavy-tailed, so sigma is itself noisy and that ``p`` is too
    small (tests/test_validate_evaluate.py: 20% instead of 5% at six fields per bin). With ``rng``,
    ``p_flip`` is the sign-flip (restricted wild cluster bootstrap, Rademacher weights) p-value
    of the same statistic: under the null hypothesis (zero mean residual in every bin, cluster
    sums symmetric about zero) flipping the sign of every row of a cluster together leaves the
    distribution of the data unchanged, so the rank of the observed chi^2 among ``n_flips``
    recomputed ones is an exact test whatever the number of clusters or their tails."""
    edges, idx = quantile_bins(values, n_bins)
    n_bins = len(edges) - 1
    n = np.bincount(idx, minlength=n_bins).astype(float)
    code, _ = pd.factorize(clusters)
    n_clusters = code.max() + 1
    sums = np.zeros((n_clusters, n_bins))
    np.add.at(sums, (code, idx), r)
    counts = np.zeros((n_clusters, n_bins))
    np.add.at(counts, (code, idx), 1.0)

    def statistic(cluster_sums):  # cluster_sums: (..., clusters, bins)
        c = cluster_sums.sum(axis=-2) / np.maximum(n, 1)
        dev = cluster_sums - counts * c[..., None, :]
        sigma = np.sqrt((dev**2).sum(axis=-2)) / np.maximum(n, 1)
        return c, sigma, np.sum((c / sigma) ** 2, axis=-1)

    c, sigma, chi2 = statistic(sums)
    out = {"edges": edges, "c": c, "sigma": sigma, "n": n, "chi2": float(chi2),
           "ndof": n_bins, "p": float(stats.chi2.sf(chi2, n_bins)), "p_flip": np.nan}
    if rng is not None:
        flips = rng.choice([-1.0, 1.0], size=(n_flips, n_clusters))
        chunk = max(1, 2**22 // sums.size)  # bounded memory for many fields
        exceed = sum(int(np.sum(statistic(f[:, :, None] * sums[None])[2] >= chi2))
                     for f in np.array_split(flips, -(-n_flips // chunk)))
        out["p_flip"] = float((1 + exceed) / (1 + n_flips))
    return out


def truth_residuals(cat: pd.DataFrame, boosts: dict, *, bins: dict, response: float,
                    selection: Selection = Selection(), source: str = "catalogue",
                    rng: np.random.Generator | None = None):
    """Per-galaxy residual PSF leakage of each boost with the simulation truth of the PSF-sign
    variants (``truth.psf_sign_truth``): r = t - b s along the PSF, t = (chi - chi_round)_par
    (features.null_target), over the selected noshear rows with a matched pair, in shear units
    (divided by ``response``).

    The intrinsic shape, the shear and the pixel noise the pair shares cancel in t, so this is
    the null condition itself, measured galaxy by galaxy on fields no model saw: far more
    precise than the catalogue-level c_par, whose bins are noisy because galaxies migrate
    between bins from variant to variant. ``boosts``: name -> float or a model with
    ``predict(catalogue)``.

    Errors are clustered by field (the rows of a field, among them the four shear-sign and
    rotated variants of each galaxy, are correlated; treating rows as independent gave chi^2
    several times larger on the held-out set).

    Returns (overall, binned): ``overall`` per boost the mean residual ``c_truth`` and its error,
    ``n``; ``binned`` per (column, boost, bin) ``c``, ``sigma``, ``n``, ``lo``, ``hi`` and the
    column's ``chi2``, ``ndof``, ``p`` and, with ``rng``, the sign-flip ``p_flip`` of
    ``_clustered_bins`` (calibrated for bins that hold few fields).
    """
    from ..surrogate.features import null_target, training_rows
    from ..surrogate.truth import psf_sign_truth

    rows = psf_sign_truth(cat)
    rows = with_derived_columns(rows, bins, source)
    t, s, _ = null_target(rows)
    keep = training_rows(rows, selection) & rows["psf_pair"].to_numpy() & np.isfinite(t) & \
        np.isfinite(s)
    if not keep.any():
        raise ValueError(f"{source}: no selected noshear row has a PSF-sign pair")
    overall, binned = [], []
    for name, boost in boosts.items():
        b = np.broadcast_to(boost, len(rows)) if np.ndim(boost) == 0 and not hasattr(
            boost, "predict") else boost.predict(rows)
        r = (t - b * s)[keep] / response
        fields = rows["field_id"].to_numpy()[keep]
        one = _clustered_bins(np.zeros(r.size), r, fields, 1)
        overall.append({"b": name, "c_truth": float(one["c"][0]),
                        "c_truth_err": float(one["sigma"][0]), "n": int(r.size)})
        for column, n_bins in bins.items():
            res = _clustered_bins(rows[column].to_numpy(float)[keep], r, fields, n_bins,
                                  rng=rng)
            for j in range(res["ndof"]):
                binned.append({"column": column, "b": name, "bin": j, "lo": res["edges"][j],
                               "hi": res["edges"][j + 1], "c": res["c"][j],
                               "sigma": res["sigma"][j], "n": int(res["n"][j]),
                               "chi2": res["chi2"], "ndof": res["ndof"], "p": res["p"],
                               "p_flip": res["p_flip"]})
    return pd.DataFrame(overall), pd.DataFrame(binned)
