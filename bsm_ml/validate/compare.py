"""Data-trained against simulation-trained b_sm(x): the comparison that validates simulations
(docs/method.md 8, "Uses").

A model trained on the observed catalogue (no truth: the null-additive-bias condition alone)
and one trained on simulations are both evaluated on the observed galaxies (the ``noshear``
rows passing the science selection), so they are compared on the data's feature distribution;
a significant difference points at unrealistic simulations or at another source of additive
bias along the PSF direction (e.g. detector effects), which the data-trained b absorbs (b
absorbs anything along s) and the simulation-trained b does not.

Binned comparison
-----------------
Every feature is cut into ``n_bins`` quantile bins of the data's evaluation rows (repeated
edges of exposure-level features merged); per bin, ``b_data`` and ``b_sim`` are the means of
the two models' predictions over the data rows in the bin, weighted by s (the polarisation
the PSF anisotropy induces at b = 1, features.py), and ``delta = b_data - b_sim``. The weight
is the one of the null condition: the additive bias a model leaves in a bin is
<t> - <b s>, so ``delta_chi = delta <s>`` is the difference of the two models' mean corrected
polarisation along the PSF in that bin (divide by the response for shear units), and rows
with small s, where b is least constrained and matters least, do not dominate the noise (an
unweighted mean over rows had 1.5x larger bootstrap errors in the tests). An extra entry
``feature="all"`` holds the means over all evaluation rows (the global offset). The stacked
vector of deltas (all entries of all features; a galaxy is in one bin of every feature, so the
entries are strongly correlated) is what the overall test uses.

Errors
------
``error_method="refit"``: each model is refitted ``n_boot`` times on bootstrap resamples of
its own training catalogue (fields, ``field_id``, drawn with replacement; rows if there are
fewer than ``MIN_FIELDS`` fields) and re-evaluated on the same data rows. A resample is given
to the model as weights, not as repeated rows: a field drawn k times has its t and s scaled by
k, which for the trees is exactly the k-weighted fit (target t/s unchanged, sample weight k s;
loss.py) and for the network multiplies the group sums by k; repeated rows would instead land
on both sides of the model's own train/validation split and defeat its early stopping. The
two models' replicates are independent, so ``delta_err = sqrt(b_data_err^2 + b_sim_err^2)``
and the covariance of the deltas is the sum of the two replicate covariances.

``error_method="evaluation"`` (saved models without their training data): the evaluation rows
themselves are resampled by field (paired for the two models). This is the catalogue's own
sampling noise only: the models' estimation noise is not included, the errors are lower
bounds and the p-value is too small; the report says so.

The overall p-value
-------------------
The statistic is the largest studentised delta, ``T = max_j |delta_j| / delta_err_j`` over the
stacked vector. A chi^2 ``delta^T C^-1 delta`` is not usable: the vector (1 + n_features x
n_bins, about 40 entries) is longer than the number of replicates, so the bootstrap covariance
C is singular, and a pseudo-inverse or shrinkage estimate has no known reference distribution
(even Hotelling's T^2, which needs n_boot > dimension, is far from chi^2 there). T needs only
the per-entry errors; its null distribution depends on the correlations between entries and on
the noise of errors estimated from ``n_boot`` replicates (|delta_j| / delta_err_j is
t-distributed, not Gaussian, and the maximum amplifies the heavier tails). Both are simulated
(a parametric bootstrap of the whole procedure): draws of delta and of ``n_boot`` replicates
from a Gaussian with the bootstrap covariance (exactly the replicates' span), the errors
re-estimated from the simulated replicates, T recomputed; p = (1 + #{T* >= T}) / (1 + n_mc).
This is the single-step max-T test (Westfall & Young), so the same null gives per-bin
family-wise adjusted p-values ``p_adj`` and per-feature ones (the smallest over the feature's
bins). ``features_driving`` are the features with adjusted p < ``alpha``, most significant
first. ``p_global`` is the same simulated null for the global entry alone: the pre-specified
test of an offset the same everywhere (a detector-like bias), which the maximum over ~40
entries dilutes (in the 1e5-galaxy detector example the overall p ranged 0.002-0.05 over two
realisations). The test is checked for uniform p on null comparisons in
tests/test_validate_compare.py.

Additive bias
-------------
With all five mcal types in the data catalogue, the residual additive bias each model leaves
on it: b = the model's prediction for every row (all five catalogues corrected, so the
response includes the model), reduced with ``bsm_ml.calibrate.reduce_catalogue``:
c_a = <chi_corr,a>_noshear / R (sky frame; the mean shear of a large sample is zero) and the
component along the PSF anisotropy, c_par = <chi_par - b s>_noshear / R, the one the boost
nulls (with PSF directions that vary over the survey c_1, c_2 average the leakage away, c_par
does not). Errors: bootstrap over fields with the same resamples for both models, so the
difference c(b_sim) - c(b_data) has a paired error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
from sklearn.base import clone

from ..calibrate.response import reduce_catalogue, shear_from_sums
from ..calibrate.selection import Selection
from ..catalog import MCAL_TYPES
from ..surrogate.base import BoostModel, data_hash
from ..surrogate.features import (
    FEATURES,
    TRUTH_COLUMNS,
    check_features,
    feature_table,
    null_target,
    psf_frame_view,
    training_rows,
)
from ..surrogate.loss import quantile_bins

__all__ = ["compare", "compare_models", "CompareReport", "TrainingSet", "additive_bias",
           "studentised_null", "MIN_FIELDS"]

#: Fewest distinct fields for a field bootstrap; below it rows are resampled.
MIN_FIELDS = 10


# -- training data and its bootstrap ----------------------------------------------------------
@dataclasses.dataclass
class TrainingSet:
    """The arrays a model trains on, with the bootstrap unit of every row.

    F : (n, n_features) features in ``features`` order; t, s : the null target and the
    PSF-induced polarisation (features.null_target); unit : int code of each row's field (or
    row, see ``by``); n_units; by : "field" or "row"; source : a name for messages.
    """

    F: np.ndarray
    t: np.ndarray
    s: np.ndarray
    unit: np.ndarray
    n_units: int
    by: str
    features: tuple
    source: str

    @classmethod
    def from_catalogue(cls, cat: pd.DataFrame, features, *, selection: Selection = Selection(),
                       as_data: bool, source: str = "catalogue") -> "TrainingSet":
        """Training rows of ``cat`` (``features.training_rows``) with usable values (finite,
        s > 0: the rows ``BoostModel.fit`` keeps). ``as_data``: ignore the simulation-truth
        columns chi_round1/2, so t = chi_par as on observed data."""
        sub = cat[training_rows(cat, selection)]
        if as_data:
            sub = sub.drop(columns=[c for c in TRUTH_COLUMNS if c in sub.columns])
        t, s, _ = null_target(sub)
        F = feature_table(sub, features)
        good = np.all(np.isfinite(F), axis=1) & np.isfinite(t) & (s > 0)
        if not good.any():
            raise ValueError(f"{source}: no usable training rows (selected noshear rows with "
                             "finite features and s > 0)")
        field = sub["field_id"].astype("string")
        field = field.mask(field.isna() | (field == ""), sub["exposure_id"].astype("string"))
        unit, names = pd.factorize(field[good], sort=True)
        by = "field"
        if len(names) < MIN_FIELDS:
            unit, by = np.arange(int(good.sum())), "row"
        return cls(F=F[good], t=t[good], s=s[good], unit=np.asarray(unit),
                   n_units=int(unit.max()) + 1, by=by, features=tuple(features), source=source)

    def hash(self) -> str:
        """``base.data_hash`` of the arrays: equals a model's ``data_hash_`` if it was fitted
        on exactly these rows."""
        return data_hash(self.F, self.t, self.s)

    def fit(self, proto: BoostModel, weights=None, random_state=None) -> BoostModel:
        """A clone of ``proto`` fitted on these rows; ``weights``: bootstrap count per unit
        (module docstring: t and s scaled by the count, rows of weight 0 left out)."""
        model = clone(proto)
        if random_state is not None:
            model.set_params(random_state=int(random_state))
        if weights is None:
            return model.fit(self.F, self.t, self.s)
        k = np.asarray(weights, float)[self.unit]
        keep = k > 0
        return model.fit(self.F[keep], k[keep] * self.t[keep], k[keep] * self.s[keep])

    def resample(self, rng: np.random.Generator) -> np.ndarray:
        """Bootstrap counts per unit (multinomial, units drawn with replacement)."""
        return rng.multinomial(self.n_units, np.full(self.n_units, 1.0 / self.n_units))


# -- binning on the data ----------------------------------------------------------------------
@dataclasses.dataclass
class _Bins:
    """Quantile bins of each feature of the evaluation rows and the weight of every row;
    entry 0 of the stacked vector is "all"."""

    index: list          # per feature: bin of every evaluation row
    n_bins: list         # per feature: number of bins
    weight: np.ndarray   # s of every row (module docstring)
    table: pd.DataFrame  # feature, bin, lo, hi, mean, n, s_mean (one row per entry)

    @classmethod
    def of(cls, F: np.ndarray, names, n_bins: int, s: np.ndarray) -> "_Bins":
        rows = [{"feature": "all", "bin": 0, "lo": np.nan, "hi": np.nan, "mean": np.nan,
                 "n": len(F), "s_mean": float(np.mean(s))}]
        index, counts = [], []
        for j, name in enumerate(names):
            x = F[:, j]
            e, idx = quantile_bins(x, n_bins)
            nb = len(e) - 1
            n = np.bincount(idx, minlength=nb)
            mean = np.bincount(idx, weights=x, minlength=nb) / np.maximum(n, 1)
            s_mean = np.bincount(idx, weights=s, minlength=nb) / np.maximum(n, 1)
            index.append(idx)
            counts.append(nb)
            rows += [{"feature": name, "bin": k, "lo": e[k], "hi": e[k + 1],
                      "mean": mean[k], "n": int(n[k]), "s_mean": s_mean[k]}
                     for k in range(nb)]
        return cls(index=index, n_bins=counts, weight=np.asarray(s, float),
                   table=pd.DataFrame(rows))

    def means(self, b: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
        """The stacked vector of s-weighted mean b (times the bootstrap weights ``w``): all
        rows, then every bin of every feature."""
        w = self.weight if w is None else w * self.weight
        out = [np.atleast_1d(np.sum(w * b) / np.sum(w))]
        for idx, nb in zip(self.index, self.n_bins):
            with np.errstate(invalid="ignore", divide="ignore"):
                out.append(np.bincount(idx, weights=w * b, minlength=nb)
                           / np.bincount(idx, weights=w, minlength=nb))
        return np.concatenate(out)


# -- the max-T test ---------------------------------------------------------------------------
def _studentised(delta, sd):
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.abs(delta) / sd
    return np.where(np.isfinite(t), t, np.where(np.abs(delta) > 0, np.inf, 0.0))


def studentised_null(reps, n_mc: int, rng: np.random.Generator,
                     batch: int = 1000) -> np.ndarray:
    """Null draws (n_mc, G) of ``|delta_j| / sd_j``; their row maxima are draws of T (module
    docstring).

    ``reps``: list of replicate arrays (n_boot, G) whose covariances add up to that of delta
    (two independent ones for refits, one paired one for the evaluation bootstrap); sd is
    re-estimated in every draw from simulated replicates of each, as the real procedure does.
    """
    factors = []
    for r in reps:
        n = len(r)
        factors.append((r - r.mean(axis=0)) / np.sqrt(n - 1))     # cov = A^T A
    out = []
    for start in range(0, n_mc, batch):
        m = min(batch, n_mc - start)
        delta = np.zeros((m, factors[0].shape[1]))
        var = np.zeros_like(delta)
        for a in factors:
            n = a.shape[0]
            delta += rng.standard_normal((m, n)) @ a
            sim = rng.standard_normal((m, n, n)) @ a             # n simulated replicates
            var += sim.var(axis=1, ddof=1)
        out.append(_studentised(delta, np.sqrt(var)))
    return np.concatenate(out)


# -- additive bias ----------------------------------------------------------------------------
def additive_bias(cat: pd.DataFrame, b_rows: dict, *, selection: Selection = Selection(),
                  n_boot: int = 200, seed: int = 0) -> pd.DataFrame:
    """Residual additive bias of ``cat`` for each per-row boost in ``b_rows`` (name -> array
    of len(cat)), and the difference of the last two (module docstring).

    Returns one row per name (and ``"<last> - <first>"``) with c1, c2, c_par, R and their
    bootstrap errors over fields (``n_boot`` resamples, the same for every b).
    """
    view = psf_frame_view(cat)
    reps = {}
    for name, b in b_rows.items():
        sky = reduce_catalogue(cat, b=b, selection=selection, source="data catalogue")
        par = reduce_catalogue(view, b=b, selection=selection, source="data catalogue")
        est = shear_from_sums(sky.resampled(n_boot, np.random.default_rng(seed)).sum(1),
                              sky.step)
        est_par = shear_from_sums(par.resampled(n_boot, np.random.default_rng(seed)).sum(1),
                                  par.step)
        R = est.R[:, 0]
        reps[name] = {"c1": est.gamma[:, 0, 0], "c2": est.gamma[:, 0, 1],
                      "c_par": est_par.mean[:, 0, 0, 0] / R, "R": R}
    names = list(reps)
    if len(names) >= 2:
        a, b = names[0], names[-1]
        reps[f"{b} - {a}"] = {k: reps[b][k] - reps[a][k] for k in ("c1", "c2", "c_par")}
    rows = []
    for name, r in reps.items():
        row = {"b": name}
        for k, v in r.items():
            row[k], row[k + "_err"] = float(v[0]), float(np.std(v[1:], ddof=1))
        rows.append(row)
    return pd.DataFrame(rows)


# -- the report -------------------------------------------------------------------------------
@dataclasses.dataclass
class CompareReport:
    """The comparison of a data-trained and a simulation-trained b(x) (module docstring).

    Attributes
    ----------
    p_value : overall p-value of "the two b(x) agree on the data's feature distribution".
    p_global : p-value of the global entry alone (the pre-specified test of an offset, more
        powerful than the overall test against a difference that is the same everywhere).
    statistic : T, the largest |delta| / delta_err (the "all" row included).
    table : DataFrame, one row per bin: feature ("all" first), bin, lo, hi, mean (of the
        feature in the bin), n (data rows), s_mean (<s>), b_data, b_data_err, b_sim,
        b_sim_err (s-weighted means), delta, delta_err, delta_chi, delta_chi_err (delta <s>),
        significance (delta / delta_err), p_adj (family-wise adjusted), significant
        (p_adj < alpha).
    features_driving : features with a significant bin, most significant first.
    additive_bias : DataFrame (``additive_bias``) or None without the five mcal types.
    error_method : "refit" or "evaluation" (module docstring).
    n_boot, n_mc, alpha, n_eval (data rows compared), notes (list of str).
    model_data, model_sim : the two (point-estimate) models.
    """

    p_value: float
    p_global: float
    statistic: float
    table: pd.DataFrame
    features_driving: list
    feature_p: dict
    additive_bias: pd.DataFrame | None
    error_method: str
    n_boot: int
    n_mc: int
    alpha: float
    n_eval: int
    notes: list
    model_data: BoostModel = dataclasses.field(repr=False)
    model_sim: BoostModel = dataclasses.field(repr=False)

    @property
    def global_delta(self) -> dict:
        """delta, delta_err, significance of the mean over all data rows."""
        row = self.table.iloc[0]
        return {k: float(row[k]) for k in ("b_data", "b_sim", "delta", "delta_err",
                                           "significance", "s_mean")}

    def summary(self) -> str:
        """Plain-text verdict (also the head of the Markdown report)."""
        return "\n".join(_summary_lines(self))

    def __str__(self) -> str:
        return self.summary()

def fmt(x, spec=".4f"):
    return "nan" if not np.isfinite(x) else format(x, spec)


def _summary_lines(rep: CompareReport) -> list:
    g = rep.global_delta
    bins = rep.table.iloc[1:]
    n_pos = int(np.sum(bins["delta"] > 0))
    lines = [f"overall: p = {rep.p_value:.3g} (max |delta|/sigma = {rep.statistic:.2f} over "
             f"{len(rep.table)} bins; {rep.n_mc} null draws), errors: {rep.error_method} "
             f"bootstrap, n_boot = {rep.n_boot}, {rep.n_eval} data rows",
             f"global: b_data = {g['b_data']:.4f}, b_sim = {g['b_sim']:.4f}, delta = "
             f"{g['delta']:+.4f} +- {g['delta_err']:.4f} ({g['significance']:+.1f} sigma, "
             f"p = {rep.p_global:.3g}); delta > 0 in {n_pos} of {len(bins)} feature bins"]
    if rep.p_value < rep.alpha:
        drive = ", ".join(f"{f} (p_adj {rep.feature_p[f]:.2g})" for f in rep.features_driving)
        lines.append(f"verdict: the two b(x) DIFFER at alpha = {rep.alpha}; features driving "
                     f"it: {drive or 'none singly (the global offset)'}")
        sig = rep.table[rep.table["significant"]]
        # after the overall test rejects (gatekeeping), the pre-specified global entry is
        # judged on its own
        offset = rep.p_global < rep.alpha
        one_sign = np.all(sig["delta"] > 0) or np.all(sig["delta"] < 0)
        if offset and one_sign:
            more = g["delta"] > 0
            lines.append(
                f"  a global offset (delta {'> 0' if more else '< 0'} in every significant "
                f"bin): the data need a {'larger' if more else 'smaller'} boost than the "
                f"simulations predict, i.e. the observed catalogue carries "
                f"{'more' if more else 'less'} additive bias along the PSF direction than the "
                "simulations: unrealistic simulations or another source of additive bias "
                "along the PSF (e.g. detector effects); the data-trained model absorbs it, "
                "the simulation-trained one does not")
        else:
            lines.append("  a dependence on the features above that the simulations do not "
                         "reproduce (population or realism mismatch along them)"
                         + ("; also a global offset" if offset else
                            "; the global offset is not significant"))
    else:
        lines.append(f"verdict: no significant difference at alpha = {rep.alpha}")
    if rep.additive_bias is not None:
        R = float(rep.additive_bias["R"].iloc[0])
        lines.append(f"implied c_par(b_sim) - c_par(b_data) from the b(x) difference: "
                     f"{g['delta'] * g['s_mean'] / R:+.2e} +- "
                     f"{g['delta_err'] * g['s_mean'] / R:.1e} ({rep.error_method} errors)")
        c = rep.additive_bias.set_index("b")
        pulls = {k: c.loc[k, "c_par"] / c.loc[k, "c_par_err"] for k in ("data model",
                                                                          "sim model")}
        if abs(pulls["sim model"]) > 3:
            c_sim, c_data = c.loc["sim model", "c_par"], c.loc["data model", "c_par"]
            lines.append(f"  the simulation-trained b leaves c_par = {c_sim:+.2e} "
                         f"({pulls['sim model']:+.1f} sigma) on the data, the data-trained b "
                         f"{c_data:+.2e} ({pulls['data model']:+.1f} sigma)")
        lines.append("additive bias on the data catalogue (c_par: along the PSF anisotropy; "
                     "the difference's error holds the models fixed):")
        for _, r in rep.additive_bias.iterrows():
            lines.append(f"  b = {r['b']:14s} c1 = {r['c1']:+.2e} +- {r['c1_err']:.1e}  "
                         f"c2 = {r['c2']:+.2e} +- {r['c2_err']:.1e}  c_par = "
                         f"{r['c_par']:+.2e} +- {r['c_par_err']:.1e}")
    lines += [f"note: {n}" for n in rep.notes]
    return lines


# -- the comparison ---------------------------------------------------------------------------
def _prototype(model, seed) -> BoostModel:
    if isinstance(model, str):
        if model == "gbt":
            from ..surrogate.gbt import GBTBoost
            return GBTBoost(mode="data", random_state=seed)
        if model == "nn":
            from ..surrogate.nn import NNBoost
            return NNBoost(mode="data", random_state=seed)
        raise ValueError(f"compare: model must be 'gbt', 'nn' or a BoostModel, got {model!r}")
    if not isinstance(model, BoostModel):
        raise ValueError(f"compare: model must be 'gbt', 'nn' or a BoostModel, got "
                         f"{type(model).__name__}")
    if model.mode != "data":
        raise ValueError(f"compare: the model must have mode='data' (both sides use the safe "
                         f"features), got mode={model.mode!r}")
    return model


def compare(data_catalogue: pd.DataFrame, sim_catalogue: pd.DataFrame, *, model="gbt",
            n_boot: int = 20, seed: int = 0, n_bins: int = 5,
            selection: Selection = Selection(), alpha: float = 0.01,
            n_mc: int = 5000) -> CompareReport:
    """Train b(x) on data and on simulations and compare them on the data (module docstring).

    Parameters
    ----------
    data_catalogue : observed catalogue (schema of bsm_ml.catalog). Treated strictly as data:
        simulation-truth columns chi_round1/2, if present, are ignored. With all five
        mcal types the additive bias each model leaves on it is computed too.
    sim_catalogue : simulated catalogue (its truth columns, if any, are used as in
        ``BoostModel.fit``).
    model : "gbt", "nn", or an unfitted BoostModel with mode="data" (its parameters are used
        for both fits); both models use the same, safe, features.
    n_boot : bootstrap refits of each model (>= 2; 20 or more for a good error estimate).
    seed : seeds the bootstrap, the refits' random states, the null simulation and (for
        model="gbt"/"nn") the models.
    n_bins : quantile bins per feature; selection : the science selection (training and
        evaluation rows); alpha : level of ``features_driving`` and of the verdict;
        n_mc : null draws of the max-T statistic.
    """
    proto = _prototype(model, seed)
    features = check_features(proto.features, "data")
    train_d = TrainingSet.from_catalogue(data_catalogue, features, selection=selection,
                                         as_data=True, source="data catalogue")
    train_s = TrainingSet.from_catalogue(sim_catalogue, features, selection=selection,
                                         as_data=False, source="simulation catalogue")
    model_d, model_s = train_d.fit(proto), train_s.fit(proto)
    return compare_models(model_d, model_s, data_catalogue, train=(train_d, train_s),
                          n_boot=n_boot, seed=seed, n_bins=n_bins, selection=selection,
                          alpha=alpha, n_mc=n_mc)


def compare_models(model_data: BoostModel, model_sim: BoostModel, catalogue: pd.DataFrame, *,
                   train: tuple | None = None, n_boot: int = 20, seed: int = 0, n_bins: int = 5,
                   selection: Selection = Selection(), alpha: float = 0.01,
                   n_mc: int = 5000) -> CompareReport:
    """Compare two fitted models on the observed ``catalogue`` (module docstring).

    ``train``: None (errors from the evaluation rows only, ``error_method="evaluation"``) or
    (TrainingSet of the data model, TrainingSet of the simulation model): the models are
    refitted ``n_boot`` times on bootstrap resamples of these (clones of the fitted models'
    parameters). Other parameters as in ``compare``.
    """
    if n_boot < 2:
        raise ValueError(f"compare: n_boot must be >= 2 to estimate errors, got {n_boot}")
    if not 0 < alpha < 1:
        raise ValueError(f"compare: alpha must be in (0, 1), got {alpha}")
    rng = np.random.default_rng(seed)
    notes = []
    data = catalogue.drop(columns=[c for c in TRUTH_COLUMNS if c in catalogue.columns])
    if len(data.columns) < len(catalogue.columns):
        notes.append("the data catalogue's simulation-truth columns (chi_round1/2) were "
                     "ignored: it is treated strictly as data")

    # Evaluation rows: the data's selected noshear rows with finite features and predictions.
    names = tuple(f for f in FEATURES if f in set(model_data.features_) | set(model_sim.features_))
    sub = data[training_rows(data, selection)]
    F_bins = feature_table(sub, names)
    F_d, F_s = feature_table(sub, model_data.features_), feature_table(sub, model_sim.features_)
    b_d, b_s = model_data.predict(F_d), model_sim.predict(F_s)
    _, s_eval, _ = null_target(sub)
    ok = (np.all(np.isfinite(F_bins), axis=1) & np.isfinite(b_d) & np.isfinite(b_s)
          & (s_eval > 0))
    if ok.sum() < 10 * n_bins:
        raise ValueError(f"compare: only {int(ok.sum())} usable data rows to compare on "
                         "(selected noshear rows with finite features and s > 0)")
    if (~ok).any():
        notes.append(f"{int((~ok).sum())} selected data rows without finite features or "
                     "with s <= 0 (no information on b) left out")
    F_bins, F_d, F_s, b_d, b_s = F_bins[ok], F_d[ok], F_s[ok], b_d[ok], b_s[ok]
    bins = _Bins.of(F_bins, names, n_bins, s_eval[ok])
    point_d, point_s = bins.means(b_d), bins.means(b_s)

    if train is not None:
        error_method = "refit"
        for ts, m, label in zip(train, (model_data, model_sim), ("data", "simulation")):
            if tuple(ts.features) != tuple(m.features_):
                raise ValueError(f"compare: the {label} training set has features "
                                 f"{list(ts.features)}, the model {list(m.features_)}")
            if ts.hash() != m.data_hash_:
                notes.append(f"the {label} training catalogue does not reproduce the {label} "
                             "model's data hash (other rows or selection): the errors "
                             "describe refits on the catalogue given")
            if ts.by == "row":
                notes.append(f"{ts.source}: fewer than {MIN_FIELDS} fields, rows resampled")
        reps = []
        for ts, m, F in zip(train, (model_data, model_sim), (F_d, F_s)):
            r = np.empty((n_boot, len(point_d)))
            for k in range(n_boot):
                refit = ts.fit(m, ts.resample(rng), random_state=rng.integers(2**31))
                r[k] = bins.means(refit.predict(F))
            reps.append(r)
        err_d, err_s = (np.std(r, axis=0, ddof=1) for r in reps)
        sd = np.sqrt(err_d**2 + err_s**2)
        null_reps = reps
    else:
        error_method = "evaluation"
        notes.append("errors from resampling the evaluation rows only (no training data): "
                     "the models' estimation noise is not included; errors are lower bounds "
                     "and the p-value is too small")
        field = sub["field_id"].astype("string")[ok]
        unit, units = pd.factorize(field, sort=True)
        if len(units) < MIN_FIELDS:
            unit = np.arange(len(unit))
            notes.append(f"data catalogue: fewer than {MIN_FIELDS} fields, rows resampled")
        n_units = int(unit.max()) + 1
        rd, rs = np.empty((n_boot, len(point_d))), np.empty((n_boot, len(point_d)))
        for k in range(n_boot):
            w = rng.multinomial(n_units, np.full(n_units, 1.0 / n_units))[unit].astype(float)
            rd[k], rs[k] = bins.means(b_d, w), bins.means(b_s, w)
        err_d, err_s = np.std(rd, axis=0, ddof=1), np.std(rs, axis=0, ddof=1)
        sd = np.std(rd - rs, axis=0, ddof=1)
        null_reps = [rd - rs]

    delta = point_d - point_s
    t = _studentised(delta, sd)
    null_t = studentised_null(null_reps, n_mc, rng)
    null = null_t.max(axis=1)
    statistic = float(t.max())
    p_value = float((1 + np.sum(null >= statistic)) / (1 + n_mc))
    p_global = float((1 + np.sum(null_t[:, 0] >= t[0])) / (1 + n_mc))
    p_adj = (1 + np.sum(null[None, :] >= t[:, None], axis=1)) / (1 + n_mc)

    table = bins.table.copy()
    table["b_data"], table["b_data_err"] = point_d, err_d
    table["b_sim"], table["b_sim_err"] = point_s, err_s
    table["delta"], table["delta_err"] = delta, sd
    table["delta_chi"] = delta * table["s_mean"]
    table["delta_chi_err"] = sd * table["s_mean"]
    with np.errstate(invalid="ignore", divide="ignore"):
        table["significance"] = delta / sd
    table["p_adj"] = p_adj
    table["significant"] = p_adj < alpha
    feature_p = {f: float(table.loc[table["feature"] == f, "p_adj"].min()) for f in names}
    order = sorted(names, key=lambda f: (feature_p[f], -float(
        t[(table["feature"] == f).to_numpy()].max())))
    driving = [f for f in order if feature_p[f] < alpha]

    types = set(data["mcal_type"].unique())
    if set(MCAL_TYPES) <= types:
        bias = additive_bias(data, {"data model": model_data.predict(data),
                                    "sim model": model_sim.predict(data)},
                             selection=selection, n_boot=max(n_boot, 100),
                             seed=int(rng.integers(2**31)))
    else:
        bias = None
        notes.append(f"additive bias not computed: the data catalogue lacks mcal type(s) "
                     f"{sorted(set(MCAL_TYPES) - types)}")
    return CompareReport(p_value=p_value, p_global=p_global, statistic=statistic, table=table,
                         features_driving=driving, feature_p=feature_p, additive_bias=bias,
                         error_method=error_method, n_boot=n_boot, n_mc=n_mc, alpha=alpha,
                         n_eval=int(ok.sum()), notes=notes, model_data=model_data,
                         model_sim=model_sim)
