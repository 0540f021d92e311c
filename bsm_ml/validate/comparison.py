"""The data's b_sm(x) against a simulation-trained one: the comparison that validates
simulations (docs/method.md 8, "Uses").

The question is whether the b(x) learned on simulations is right for the observed galaxies
(the ``noshear`` rows passing the science selection), on the data's feature distribution. A
significant difference points at unrealistic simulations or at another source of additive
bias along the PSF direction (e.g. detector effects), which a data-trained b absorbs (b
absorbs anything along s) and the simulation-trained b does not.

Binned comparison
-----------------
Every feature of the two models is cut into ``n_bins`` quantile bins of the data's evaluation
rows (repeated edges of exposure-level features merged), except a feature that selects on
the galaxy's own chi_par (a simulation model's ``chi_par``: the null condition does not hold
in its bins, docs/method.md 8); an extra entry ``feature="all"`` holds all rows (the global
offset). In every entry j:

- ``b_data = sum t / sum s`` over the data rows: the null condition sum (t - b s) = 0 solved
  in the entry (t = chi_par, s the polarisation the PSF anisotropy induces at b = 1,
  features.py), i.e. the data-trained boost at the resolution of the bins. It needs no model:
  a data-trained model's s-weighted mean in the entry estimates the same quantity (its leaves
  solve the same condition) but adds its fitting noise and smoothing bias.
- ``b_sim = <b_s>_s + r_sim``: the simulation model's s-weighted mean over the data rows
  (evaluated where the data are), plus its own residual on its simulations in the same bin,
  r_sim = sum (t - b_s s) / sum s over the simulation rows. The correction makes b_sim the
  simulations' null-condition boost in the entry, carried to the data's distribution inside
  it by the model, so the model's smoothing bias (the trees' shrinkage where s is small, early
  stopping) cancels: it is in <b_s> and, with the opposite sign, in r_sim.

So ``delta = b_data - b_sim = r_data - r_sim``, the difference between the simulation model's
mean residual per unit s on the data and on the simulations. The weight s is the one of the
null condition: ``delta_chi = delta <s>`` is the difference in residual polarisation along
the PSF in the entry (divide by the response for shear units). The two models' own s-weighted
means over the data rows are reported as ``b_data_model`` and ``b_sim_model``.

Errors
------
Both terms are ratios of sums over independent catalogues; their errors are clustered by
field (``field_id``; rows if there are fewer than ``MIN_FIELDS`` fields): each field's
linearised influence u_f = (Y_f - R S_f) / S on an entry's ratio R = Y / S, and
var = n / (n - 1) sum u_f^2 (``ratio_estimate``), the covariance of the entries from the same
influences. The simulation model is held fixed: its estimation noise enters only through the
model's change between the data's and the simulations' distributions inside a bin, which is
left out; the null calibration (docs/compare.md) is the check that this is harmless. The
simulation side's influences are those of its own null-condition ratio (t against s), not of
the model's in-sample residual, which a model that can pick out single fields (through
exposure-level features) shrinks below the real noise. Refitting the models on
bootstrap resamples, the former method, gave 20 replicates, so errors with 19 degrees of
freedom, heavy t tails under the maximum over ~40 entries, and a simulated p-value floored at
1 / (n_mc + 1): a 0.24 difference in b on 3e5 galaxies came out at p = 0.002-0.008.

The simulation rows are the model's training catalogue or, for a shipped model, its training
table (``bsm_ml.surrogate.training_table``: the rows its fit used, with their features,
target, weight and field; the same numbers as the catalogue they came from). Without either
r_sim is unknown: b_sim is the model's mean, the model's own error is not included, and the
report says so (``error_method="data only"``). The data side's error is always included.

The p-values
------------
The bins' statistic is the largest studentised delta, ``T = max_j |delta_j| / delta_err_j`` over the
stacked vector (the entries overlap: a galaxy is in one bin of every feature). Its null
distribution is simulated (``studentised_null``): every field of both catalogues gets two
independent Gaussian weights z, z', delta* = sum z u has the entries' covariance and
var* = sum g u^2 (g independent, of mean 1 and variance 2/3) the noise of the real error
estimate (so errors from few or unequal fields give t-like tails), T* recomputed;
p = (1 + #{T* >= T}) / (1 + n_mc). Where fewer than 10 of the n_mc draws reach
T, the simulation cannot resolve p, and the analytic tail is used instead when smaller: the
Bonferroni bound sum_j P(|t_nu_j| >= T), Student's t with the Satterthwaite degrees of
freedom of each entry's variance, nu_j = 3 var_j^2 / sum_f u_fj^4 (both catalogues' fields); the
union bound is tight in the far tail, so p-values of 1e-10 are reachable without 1e10 draws.
This is the single-step max-T test (Westfall & Young), so the same null gives per-entry
family-wise adjusted p-values ``p_adj`` and per-feature ones (the smallest over the feature's
bins). ``features_driving`` are the features with adjusted p < ``alpha``, most significant
first. ``p_global`` is the same for the global entry alone: the pre-specified test of an
offset the same everywhere (a detector-like bias), which the maximum over ~40 entries dilutes.

The smooth test
---------------
The maximum over ~40 bins pays for not knowing where a difference is; a difference of b that
varies smoothly with the features (a size dependence the simulations lack) spreads over many
bins, each seeing it weakly. The smooth test projects the difference onto a few smooth basis
functions instead: the constant and the Legendre polynomials P_1 .. P_degree of each binned
feature's rank among the data rows, q in [-1, 1] (``SmoothBasis``; ranks make the basis bounded
whatever the feature's distribution, and the data's ranks are used for the simulation rows
too). On each side, the residual per unit s of the simulation model, e / s with e = t - b_s s,
is fitted by weighted least squares with weights s^2 (``projection_estimate``: sum s x (e - s
x^T beta) = 0, the null condition with a b linear in the basis; s^2 is the weight of the
matched filter for t = b s + noise, where the bins' ratios sum t / sum s weight every galaxy
alike). The statistic is W = (beta_data - beta_sim)^T V^-1 (beta_data - beta_sim), V the sum
of the two sides' clustered covariances (each field's linearised influence psi_f on beta, the
same error model as the bins'); the basis is orthonormalised on the data first, dropping
directions the rows do not constrain, so K, the number of components, may be below
1 + degree x n_features. Its null distribution is simulated like the max-T's (``wald_null``:
Gaussian field weights for the difference, independent Gamma(3/2) ones for the covariance, so
the noise of a covariance estimated from the fields is included); beyond the simulation's
resolution, Hotelling's T^2 tail with the Satterthwaite degrees of freedom of the covariance
along the observed difference (``wald_tail``). Without the simulation catalogue the data's
projection alone is tested (as b_sim is then the model's mean). Where the data's and the
simulations' feature distributions differ, a part of the model's smoothing bias outside the
basis projects differently on the two sides; the bins' marginal means share this (a bin of one
feature averages over the others' distribution), and the shifted-null study of
docs/compare.md is the check.

The min-p smooth test: the overall p-value
------------------------------------------
Every component the smooth test carries costs power: a difference along one feature uses
two of its K = 1 + n_features components, and the others add chi^2 noise (and covariance
noise: with ~100 fields per side Hotelling's tail is far above chi^2_K at p ~ 1e-6). The
family ``smooth_family`` holds smaller models: the constant alone, and the constant with
P_1 .. P_d of one feature's rank, d = 1 .. degree; each model S has its own Wald statistic
W_S (the same projection and errors, on its own orthonormalised basis) and its own p_S
(Hotelling's tail with the Satterthwaite degrees of freedom of its covariance).

- The **min-p smooth test** (``p_value``): the statistic is the smallest p_S over the family
  and the full model, and its null the same minimum over every simulated null draw (all the
  models' statistics from the same field weights, so their dependence is exact); beyond the
  simulation's resolution, Bonferroni over the models (M min p_S, tight when the smallest p
  is far below the others). An offset is tested with 1 component, a difference along one
  feature with 2, a combination of features by the full model, at the price of the factor M.
- The **selected smooth test** (``p_selected``; Ledwina 1994, Kallenberg & Ledwina 1997): the
  Schwarz rule picks the family model with the largest W_S - K_S log n (n data rows), the
  statistic is its W, and its null the same rule on every null draw; beyond the draws the
  sum of the models' Hotelling tails (a union bound, as {W_selected >= w} lies in the union
  of the {W_S >= w}). At large W its tail is that of the 2-component models whatever the rule
  picks, so it gains little over the full test.

The min-p test was chosen on separate synthetic pairs among the max-T, the smooth test, the
selected test of degree 1 and <= 2, and two combinations (docs/compare.md, second selection):
at the same calibration it had the largest mean power (0.40 at alpha = 0.01 over a linear
size term, a tanh one and an offset, against 0.33 for the smooth test and 0.20 for the max-T).
``p_bins`` (max-T) stays beside it and gives the per-bin adjusted p-values and
``features_driving``: a difference confined to one bin is its domain.

Power: the minimum detectable difference of an entry, at 80% power, is
``mde = (z_{1 - alpha / (2 G)} + z_0.8) delta_err`` for the family-wise test over G entries
(``z_{1 - alpha / 2}`` for the global entry alone); the report states the smallest, and warns
when it exceeds the ``delta_b`` the caller wants to see. Calibration (null rejection rate at
0.05 over 100 null pairs) and the power curve are in docs/compare.md
(training/compare_power.py, tests/test_validate_compare.py).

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
from scipy import stats
from sklearn.base import clone

from ..calibrate.response import reduce_catalogue, shear_from_sums
from ..calibrate.selection import Selection
from ..catalog import MCAL_TYPES
from ..surrogate.base import BoostModel, data_hash
from ..surrogate.features import (
    CHI_PAR_FEATURES,
    FEATURES,
    TRUTH_COLUMNS,
    check_features,
    feature_table,
    null_target,
    psf_frame_view,
    training_rows,
)
from ..surrogate.loss import quantile_bins
from ..surrogate.training_table import TrainingTable, field_labels

__all__ = ["compare", "compare_models", "CompareReport", "TrainingSet", "additive_bias",
           "ratio_estimate", "studentised", "studentised_null", "tail_p", "simulated_or_tail",
           "fmt", "MIN_FIELDS"]

#: Fewest distinct fields for errors clustered by field; below it rows are the units.
MIN_FIELDS = 10


# -- training data ----------------------------------------------------------------------------
@dataclasses.dataclass
class TrainingSet:
    """The arrays a model trains on.

    F : (n, n_features) features in ``features`` order; t, s : the null target and the
    PSF-induced polarisation (features.null_target); source : a name for messages.
    """

    F: np.ndarray
    t: np.ndarray
    s: np.ndarray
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
        return cls(F=F[good], t=t[good], s=s[good], features=tuple(features), source=source)

    def hash(self) -> str:
        """``base.data_hash`` of the arrays: equals a model's ``data_hash_`` if it was fitted
        on exactly these rows."""
        return data_hash(self.F, self.t / self.s, self.s)

    def fit(self, proto: BoostModel) -> BoostModel:
        """A clone of ``proto`` fitted on these rows (target t / s, sample weight s)."""
        model = clone(proto).set_params(features=self.features)
        return model.fit(self.F, self.t / self.s, sample_weight=self.s)


# -- binning on the data ----------------------------------------------------------------------
@dataclasses.dataclass
class _Bins:
    """Quantile bins of each feature of the data's evaluation rows; entry 0 of the stacked
    vector is "all". Rows of another catalogue are put in the same bins (``index``)."""

    edges: list          # per feature: bin edges (data quantiles)
    table: pd.DataFrame  # feature, bin, lo, hi, mean, n, s_mean (one row per entry)

    @classmethod
    def of(cls, F: np.ndarray, names, n_bins: int, s: np.ndarray) -> "_Bins":
        rows = [{"feature": "all", "bin": 0, "lo": np.nan, "hi": np.nan, "mean": np.nan,
                 "n": len(F), "s_mean": float(np.mean(s))}]
        edges = []
        for j, name in enumerate(names):
            x = F[:, j]
            e, idx = quantile_bins(x, n_bins)
            nb = len(e) - 1
            n = np.bincount(idx, minlength=nb)
            mean = np.bincount(idx, weights=x, minlength=nb) / np.maximum(n, 1)
            s_mean = np.bincount(idx, weights=s, minlength=nb) / np.maximum(n, 1)
            edges.append(e)
            rows += [{"feature": name, "bin": k, "lo": e[k], "hi": e[k + 1],
                      "mean": mean[k], "n": int(n[k]), "s_mean": s_mean[k]}
                     for k in range(nb)]
        return cls(edges=edges, table=pd.DataFrame(rows))

    def index(self, F: np.ndarray) -> list:
        """Per feature, the bin of every row of ``F`` (values beyond the data's extremes go
        to the end bins, as in ``loss.quantile_bins``)."""
        return [np.clip(np.searchsorted(e, F[:, j], side="right") - 1, 0, e.size - 2)
                for j, e in enumerate(self.edges)]

    def unit_sums(self, F, y, w, unit, n_units):
        """(Y, W): per unit (field) and stacked entry, the sums of ``y`` and of ``w`` over the
        rows of ``F`` in the entry, shape (n_units, n_entries)."""
        Y, W = [np.bincount(unit, weights=y, minlength=n_units)[:, None]], \
            [np.bincount(unit, weights=w, minlength=n_units)[:, None]]
        for idx, e in zip(self.index(F), self.edges):
            nb = e.size - 1
            key = unit * nb + idx
            Y.append(np.bincount(key, weights=y, minlength=n_units * nb).reshape(n_units, nb))
            W.append(np.bincount(key, weights=w, minlength=n_units * nb).reshape(n_units, nb))
        return np.hstack(Y), np.hstack(W)

    def means(self, F, b, w):
        """The stacked vector of ``w``-weighted means of ``b`` over the rows of ``F``."""
        unit = np.zeros(len(F), dtype=np.int64)
        Y, W = self.unit_sums(F, w * b, w, unit, 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return Y[0] / W[0]


def ratio_estimate(Y: np.ndarray, S: np.ndarray):
    """(R, u): the ratio R = sum Y / sum S of every entry (columns) over the units (rows), and
    each unit's linearised influence on it, u = (Y - R S) / sum S, scaled so that
    sum over units of u^2 is the clustered variance of R (with the n / (n - 1) correction).
    Entries without weight give R = NaN and u = 0."""
    n = len(Y)
    Yt, St = Y.sum(axis=0), S.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        R = np.where(St > 0, Yt / St, np.nan)
        u = np.where(St > 0, (Y - np.nan_to_num(R) * S) / St, 0.0)
    return R, u * np.sqrt(n / max(n - 1, 1))


# -- the max-T test ---------------------------------------------------------------------------
def studentised(delta, sd):
    """|delta| / sd, with 0 where both vanish or delta is undefined, inf where only sd does."""
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.abs(delta) / sd
    return np.where(np.isfinite(t), t, np.where(np.abs(np.nan_to_num(delta)) > 0, np.inf, 0.0))


#: Above this many units (e.g. rows when a catalogue has too few fields) a side's variance
#: counts as known in the null simulation (its degrees of freedom are that large).
_WILD_MAX_UNITS = 2000


def studentised_null(influences, n_mc: int, rng: np.random.Generator,
                     batch: int = 500) -> np.ndarray:
    """Null draws (n_mc, G) of ``|delta_j| / sd_j`` (module docstring); their row maxima are
    draws of T.

    ``influences``: per independent catalogue, its units' influence on the entries, (n_units,
    G) (``ratio_estimate``). A draw gives every unit a Gaussian weight z and an independent
    weight g: delta* = sum z u (the covariance of the entries), var* = sum g u^2, g of mean 1
    and variance 2/3 (Gamma(3/2)): for Gaussian unit noise of variance sigma_f^2 the real
    estimate sum u^2 has variance 2 sum sigma_f^4 and sum u^4 estimates 3 sum sigma_f^4, so
    var* has the real estimate's noise, and errors from few or unequal fields give t-like
    tails (the Satterthwaite degrees of freedom nu = 3 (sum u^2)^2 / sum u^4, n for n equal
    units).
    """
    out = []
    for start in range(0, n_mc, batch):
        m = min(batch, n_mc - start)
        G = influences[0].shape[1]
        delta, var = np.zeros((m, G)), np.zeros((m, G))
        for u in influences:
            if len(u) > _WILD_MAX_UNITS:
                vals, vecs = np.linalg.eigh(u.T @ u)
                delta += rng.standard_normal((m, G)) @ (vecs * np.sqrt(np.clip(vals, 0, None))).T
                var += np.sum(u * u, axis=0)
                continue
            delta += rng.standard_normal((m, len(u))) @ u
            # an independent draw for the variance: for Gaussian noise the mean and the
            # variance estimate are independent (the same z in both would make the ratio a
            # self-normalised sum, whose tails are lighter than the t distribution's)
            var += rng.gamma(1.5, 1 / 1.5, (m, len(u))) @ (u * u)
        out.append(studentised(delta, np.sqrt(var)))
    return np.concatenate(out)


def tail_p(t, dof):
    """Two-sided tail P(|t_dof| >= t) of Student's t (the single-entry reference)."""
    return 2.0 * stats.t.sf(t, dof)


def simulated_or_tail(t, null, analytic):
    """p-value of ``t`` against simulated ``null`` draws: (1 + #{null >= t}) / (1 + n), or the
    ``analytic`` one where fewer than ``_MIN_EXCEED`` draws exceed t and it is smaller (the
    simulation cannot resolve p below ~10 / n; its floor is 1 / (n + 1))."""
    t = np.atleast_1d(t)
    null = np.sort(null)
    k = null.size - np.searchsorted(null, t, side="left")
    p = (1.0 + k) / (1.0 + null.size)
    return np.where(k < _MIN_EXCEED, np.minimum(p, np.asarray(analytic, float)), p)


#: Fewest null draws beyond the observed statistic for the simulated p-value to be used.
_MIN_EXCEED = 10


# -- the smooth test --------------------------------------------------------------------------
#: Degree of the smooth test's polynomials (chosen on separate synthetic pairs, docs/compare.md).
SMOOTH_DEGREE = 1


@dataclasses.dataclass
class SmoothBasis:
    """Low-order polynomials of every feature's rank among the data rows: the basis of the
    smooth test (module docstring).

    The rank q in [-1, 1] (mid-rank of the value among the data's, so q is uniform on the data
    and values beyond the data's extremes go to +-1) makes the polynomials bounded whatever the
    feature's distribution; column 0 is the constant, then the Legendre polynomial P_d(q) of
    every feature for d = 1 .. ``degree``.
    """

    sorted_values: list   # per feature, the data rows' sorted values
    degree: int

    @classmethod
    def of(cls, F: np.ndarray, degree: int) -> "SmoothBasis":
        return cls(sorted_values=[np.sort(F[:, j]) for j in range(F.shape[1])], degree=degree)

    def ranks(self, F: np.ndarray) -> np.ndarray:
        out = np.empty(F.shape)
        for j, v in enumerate(self.sorted_values):
            lo = np.searchsorted(v, F[:, j], side="left")
            hi = np.searchsorted(v, F[:, j], side="right")
            out[:, j] = (lo + hi) / v.size - 1.0
        return out

    def design(self, F: np.ndarray) -> np.ndarray:
        """(n, 1 + degree x n_features): the basis functions at the rows of ``F``."""
        q = self.ranks(F)
        cols = [np.ones((len(F), 1))]
        for d in range(1, self.degree + 1):
            cols.append(np.polynomial.legendre.legval(q, [0.0] * d + [1.0]))
        return np.hstack(cols)


def projection_estimate(X: np.ndarray, e: np.ndarray, s: np.ndarray, unit: np.ndarray,
                        n_units: int):
    """(beta, psi): the weighted least-squares projection of the residual per unit s, e / s,
    onto the basis ``X`` with weights s^2 (sum s X (e - s X beta) = 0: the null condition
    with a b that is linear in the basis), and every unit's linearised influence on beta,
    psi_f = H^-1 sum_{i in f} s_i X_i (e_i - s_i X_i beta), H = sum s^2 X X^T, scaled so that
    sum_f psi_f psi_f^T is the clustered covariance of beta (n / (n - 1) correction), shape
    (n_units, K)."""
    H = (X * (s * s)[:, None]).T @ X
    beta = np.linalg.solve(H, X.T @ (s * e))
    r = s * (e - s * (X @ beta))
    score = np.column_stack([np.bincount(unit, weights=X[:, k] * r, minlength=n_units)
                             for k in range(X.shape[1])])
    psi = np.linalg.solve(H, score.T).T
    return beta, psi * np.sqrt(n_units / max(n_units - 1, 1))


def wald(diff: np.ndarray, V: np.ndarray) -> np.ndarray:
    """diff^T V^-1 diff for a batch of vectors (..., K) and matrices (..., K, K)."""
    x = np.linalg.solve(V, diff[..., None])[..., 0]
    return np.sum(diff * x, axis=-1)


def wald_null(influences, n_mc: int, rng: np.random.Generator, blocks=None,
              batch: int = 500) -> np.ndarray:
    """Null draws (n_mc,) of the Wald statistic of the smooth test, with the same error model
    as ``studentised_null``: per unit a Gaussian weight z for the difference (sum z psi) and
    an independent Gamma(3/2) weight g of mean 1 and variance 2/3 for its covariance
    (sum g psi psi^T), so the noise of a covariance estimated from the fields is included.

    ``blocks``: column slices of the influences, one Wald statistic each from the same draws
    (the models of the selected smooth test, jointly); the result is then (n_mc, n_blocks).
    The draws of a first block are those of the block alone (the same random stream)."""
    K = influences[0].shape[1]
    single = blocks is None
    blocks = [slice(0, K)] if single else blocks
    out = []
    for start in range(0, n_mc, batch):
        m = min(batch, n_mc - start)
        diff = np.zeros((m, K))
        V = [np.zeros((m, u.shape[1], u.shape[1])) for u in (influences[0][:, b] for b in blocks)]
        for u in influences:
            if len(u) > _WILD_MAX_UNITS:
                vals, vecs = np.linalg.eigh(u.T @ u)
                diff += rng.standard_normal((m, K)) @ (vecs * np.sqrt(np.clip(vals, 0, None))).T
                for Vb, b in zip(V, blocks):
                    Vb += u[:, b].T @ u[:, b]
                continue
            diff += rng.standard_normal((m, len(u))) @ u
            g = rng.gamma(1.5, 1 / 1.5, (m, len(u)))
            for Vb, b in zip(V, blocks):
                Vb += np.einsum("mf,fk,fl->mkl", g, u[:, b], u[:, b])
        out.append(np.column_stack([wald(diff[:, b], Vb) for Vb, b in zip(V, blocks)]))
    W = np.concatenate(out)
    return W[:, 0] if single else W


def wald_tail(W, K: int, nu: float):
    """P(W' >= W) for Hotelling's T^2 with ``K`` dimensions and a covariance of ``nu`` degrees
    of freedom, W' ~ nu K / (nu - K + 1) F(K, nu - K + 1) (chi^2_K for an infinite nu); 1 where
    nu <= K (the tail is then left to the simulation). ``W`` may be an array."""
    if nu <= K:
        return np.ones(np.shape(W)) if np.ndim(W) else 1.0
    if not np.isfinite(nu):
        return stats.chi2.sf(W, K)
    d2 = nu - K + 1
    return stats.f.sf(np.asarray(W) * d2 / (nu * K), K, d2)


def smooth_family(names, degree: int) -> list:
    """The models of the selected smooth test, as (name, columns of ``SmoothBasis.design``):
    the constant alone, and for every feature the constant with P_1 .. P_d of its rank,
    d = 1 .. ``degree`` (module docstring)."""
    nf = len(names)
    family = [("constant", (0,))]
    for j, name in enumerate(names):
        for d in range(1, degree + 1):
            family.append((f"{name} (degree {d})" if degree > 1 else name,
                           (0,) + tuple(1 + (k - 1) * nf + j for k in range(1, d + 1))))
    return family


def _orthonormal(X: np.ndarray, s: np.ndarray) -> np.ndarray:
    """T with X T orthonormal under the weights s^2 on these rows; directions the rows do not
    constrain are dropped (T has fewer columns)."""
    _, sv, vt = np.linalg.svd(X * s[:, None], full_matrices=False)
    keep = sv > 1e-8 * sv[0]
    return vt[keep].T / sv[keep]


def _satterthwaite(diff, V, influences) -> float:
    """Degrees of freedom of the covariance along the observed difference (``smooth_test``)."""
    a = np.linalg.solve(V, diff)
    u = np.concatenate([x @ a for x in influences])
    return float(3 * np.sum(u**2) ** 2 / np.sum(u**4)) if np.any(u) else np.inf


def smooth_test(F, e, s, unit, n_units, sim=None, *, degree: int, n_mc: int,
                rng: np.random.Generator, names=None) -> dict:
    """The smooth test (module docstring): the difference of the two sides' projections of
    the residual per unit s onto ``SmoothBasis.of(F, degree)``, and its Wald statistic; and
    the selected smooth test on the same null draws.

    ``F, e, s, unit, n_units``: the data rows' features (the binned ones), residuals
    e = t - b_sim s of the simulation model, s, and error units; ``sim``: the same tuple for
    the simulation rows, or None (data only: the projection of the data's residual alone).
    The basis is orthonormalised on the data rows (weights s^2), and directions the rows do
    not constrain (a constant feature, collinear ranks) are dropped, so K, the number of
    directions kept, may be below 1 + degree x n_features. Returns W, K, nu (Satterthwaite
    degrees of freedom of the covariance along the observed difference), p (simulated, or the
    Hotelling tail beyond the simulation's resolution), beta (data - simulation, in the
    orthonormal basis) and its covariance V; and ``selected``: the model of ``smooth_family``
    (features named by ``names``) that the Schwarz rule picks, max W_S - K_S log n over the
    data's n rows, with its W, K and p (the same rule applied to every null draw; beyond the
    simulation's resolution the sum of the family's Hotelling tails, a union bound), and
    every model's W (``W_models``).
    """
    names = [f"feature {j}" for j in range(F.shape[1])] if names is None else list(names)
    basis = SmoothBasis.of(F, degree)
    X = basis.design(F)
    X_sim = basis.design(sim[0]) if sim is not None else None
    family = [("all", tuple(range(X.shape[1])))] + smooth_family(names, degree)
    models, psi_d, psi_s, blocks, col = [], [], [], [], 0
    for name, cols in family:
        T = _orthonormal(X[:, cols], s)
        if name != "all" and T.shape[1] < len(cols):
            continue  # a feature the rows do not constrain adds nothing to the constant
        beta, psi = projection_estimate(X[:, cols] @ T, e, s, unit, n_units)
        influences = [psi]
        if sim is not None:
            _, s_e, s_s, s_unit, s_units = sim
            beta_s, psi_sim = projection_estimate(X_sim[:, cols] @ T, s_e, s_s, s_unit,
                                                  s_units)
            beta = beta - beta_s
            influences.append(psi_sim)
            psi_s.append(psi_sim)
        psi_d.append(psi)
        V = sum(u.T @ u for u in influences)
        K = T.shape[1]
        models.append({"name": name, "beta": beta, "V": V, "K": K, "W": float(wald(beta, V)),
                       "nu": _satterthwaite(beta, V, influences)})
        blocks.append(slice(col, col + K))
        col += K
    influences = [np.hstack(psi_d)] + ([np.hstack(psi_s)] if sim is not None else [])
    null = wald_null(influences, n_mc, rng, blocks=blocks)
    full = models[0]
    p = float(simulated_or_tail(full["W"], null[:, 0],
                                wald_tail(full["W"], full["K"], full["nu"]))[0])
    # the Schwarz rule on the observed statistics and on every null draw
    fam = models[1:]
    penalty = np.log(len(F)) * np.array([m["K"] for m in fam])
    pick = int(np.argmax([m["W"] for m in fam] - penalty))
    W_sel = fam[pick]["W"]
    null_fam = null[:, 1:]
    null_sel = null_fam[np.arange(len(null_fam)), np.argmax(null_fam - penalty, axis=1)]
    union = min(1.0, sum(float(wald_tail(W_sel, m["K"], m["nu"])) for m in fam))
    p_sel = float(simulated_or_tail(W_sel, null_sel, union)[0])
    # the smallest of every model's own p-value (the full one included), against the same
    # statistic on the null draws; beyond them, Bonferroni over the models
    p_models = np.array([float(wald_tail(m["W"], m["K"], m["nu"])) for m in models])
    null_p = np.column_stack([wald_tail(null[:, k], m["K"], m["nu"])
                              for k, m in enumerate(models)])
    best = int(np.argmin(p_models))
    q = max(float(p_models[best]), 1e-300)
    p_min = float(simulated_or_tail(-np.log(q), -np.log(np.maximum(null_p.min(axis=1),
                                                                   1e-300)),
                                    min(1.0, len(models) * q))[0])
    return {"W": full["W"], "K": full["K"], "nu": full["nu"], "p": p, "beta": full["beta"],
            "V": full["V"],
            "selected": {"model": fam[pick]["name"], "W": W_sel, "K": fam[pick]["K"],
                         "p": p_sel, "W_models": {m["name"]: m["W"] for m in fam}},
            "min_p": {"model": models[best]["name"], "W": models[best]["W"],
                      "K": models[best]["K"], "p": p_min}}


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
    """The comparison of the data's b(x) with a simulation-trained one (module docstring).

    Attributes
    ----------
    p_value : overall p-value of "the simulation-trained b(x) is right for the data": the
        min-p smooth test's (module docstring).
    p_bins : p-value of the max-T test over the bins.
    p_smooth, smooth_chi2, smooth_dof, smooth_degree : the smooth test's p-value, Wald
        statistic W, number of components K and polynomial degree.
    p_selected, selected_model, selected_chi2, selected_dof : the selected smooth test's
        p-value, the model the Schwarz rule picked (a feature's name or "constant"), its W
        and its number of components.
    p_min, min_p_model : the min-p smooth test's p-value and the model of the smallest p
        ("all" for the full smooth test).
    p_global : p-value of the global entry alone (the pre-specified test of an offset, more
        powerful than the overall test against a difference that is the same everywhere).
    statistic : T, the largest |delta| / delta_err (the "all" row included).
    table : DataFrame, one row per entry: feature ("all" first), bin, lo, hi, mean (of the
        feature in the bin), n (data rows), s_mean (<s>); b_data, b_data_err (the data's
        boost in the bin: the null condition solved there); b_sim, b_sim_err (the simulation
        model on the data rows, with its residual on the simulations); b_data_model,
        b_sim_model (the two models' s-weighted means over the data rows, for reference);
        delta, delta_err, dof, delta_chi, delta_chi_err (delta <s>), significance
        (delta / delta_err), p_adj (family-wise adjusted), significant (p_adj < alpha), mde
        (minimum detectable |delta| in the entry).
    features_driving : features with a significant bin, most significant first.
    feature_p : per feature, its smallest p_adj.
    min_detectable : {"global": mde of the offset test, "bins": smallest mde of a feature bin,
        "where": that bin} (80% power; module docstring).
    additive_bias : DataFrame (``additive_bias``) or None without the five mcal types.
    error_method : "catalogues" (both catalogues resampled) or "data only" (no simulation
        catalogue: the simulation model's own error is not included).
    n_mc, alpha, n_eval (data rows compared), n_sim (simulation rows), delta_b (the difference
    the caller wants to see, or None), notes (list of str); model_data, model_sim.
    """

    p_value: float
    p_bins: float
    p_smooth: float
    smooth_chi2: float
    smooth_dof: int
    smooth_degree: int
    p_selected: float
    selected_model: str
    selected_chi2: float
    selected_dof: int
    p_min: float
    min_p_model: str
    p_global: float
    statistic: float
    table: pd.DataFrame
    features_driving: list
    feature_p: dict
    min_detectable: dict
    additive_bias: pd.DataFrame | None
    error_method: str
    n_mc: int
    alpha: float
    n_eval: int
    n_sim: int
    delta_b: float | None
    notes: list
    model_data: BoostModel | None = dataclasses.field(repr=False)
    model_sim: BoostModel = dataclasses.field(repr=False)

    @property
    def global_delta(self) -> dict:
        """delta, delta_err, significance of the mean over all data rows."""
        row = self.table.iloc[0]
        return {k: float(row[k]) for k in ("b_data", "b_sim", "delta", "delta_err",
                                           "significance", "s_mean", "mde")}

    def summary(self) -> str:
        """Plain-text verdict (also the head of the Markdown report)."""
        return "\n".join(_summary_lines(self))

    def __str__(self) -> str:
        return self.summary()


def fmt(x, spec=".4f"):
    """``format(x, spec)``, or "undefined" for a non-finite x (never "nan")."""
    return "undefined" if not np.isfinite(x) else format(x, spec)


def _summary_lines(rep: CompareReport) -> list:
    g = rep.global_delta
    bins = rep.table.iloc[1:]
    n_pos = int(np.sum(bins["delta"] > 0))
    md = rep.min_detectable
    lines = [f"overall: p = {rep.p_value:.3g}, the min-p smooth test (smallest p of the "
             f"constant, each feature's degree-{rep.smooth_degree} polynomials of its rank, "
             f"and all of them, here: {rep.min_p_model}); all features' smooth test: "
             f"p = {rep.p_smooth:.3g} (W = {rep.smooth_chi2:.1f} for K = {rep.smooth_dof}); "
             f"the bins' max-T: p = {rep.p_bins:.3g} (max |delta|/sigma = "
             f"{rep.statistic:.2f} over "
             f"{len(rep.table)} entries); {rep.n_mc} null draws, analytic tails beyond; errors: "
             f"{rep.error_method}, {rep.n_eval} data rows"
             + (f", {rep.n_sim} simulation rows" if rep.n_sim else ""),
             f"global: b_data = {g['b_data']:.4f}, b_sim = {g['b_sim']:.4f}, delta = "
             f"{g['delta']:+.4f} +- {g['delta_err']:.4f} ({g['significance']:+.1f} sigma, "
             f"p = {rep.p_global:.3g}); delta > 0 in {n_pos} of {len(bins)} feature bins",
             f"minimum detectable Delta b (80% power): {fmt(md['global'], '.3f')} as a global "
             f"offset (alpha = {rep.alpha}), {fmt(md['bins'], '.3f')} in the best-measured "
             f"feature bin ({md['where']}, family-wise alpha = {rep.alpha})"]
    if rep.delta_b is not None and not min(md["global"], md["bins"]) <= rep.delta_b:
        lines.append(f"WARNING: this sample has no power for Delta b = {rep.delta_b:g}: no "
                     f"entry can detect less than {min(md['global'], md['bins']):.3f}; a "
                     "non-significant result says nothing about a difference that small")
    if rep.p_value < rep.alpha:
        drive = ", ".join(f"{f} (p_adj {rep.feature_p[f]:.2g})" for f in rep.features_driving)
        lines.append(f"verdict: the two b(x) DIFFER at alpha = {rep.alpha}; features driving "
                     f"it: {drive or 'no bin singly significant (a trend spread over the bins)'}")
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
        lines.append(f"verdict: no significant difference at alpha = {rep.alpha} (differences "
                     "below the minimum detectable Delta b above could not have been seen)")
    if rep.additive_bias is not None:
        c = rep.additive_bias.set_index("b")
        if "R" in c and np.isfinite(c["R"].iloc[0]):
            R = float(c["R"].iloc[0])
            lines.append(f"implied c_par(b_sim) - c_par(b_data) from the b(x) difference: "
                         f"{g['delta'] * g['s_mean'] / R:+.2e} +- "
                         f"{g['delta_err'] * g['s_mean'] / R:.1e}")
        if "data model" in c.index and "sim model" in c.index:
            pulls = {k: c.loc[k, "c_par"] / c.loc[k, "c_par_err"] for k in ("data model",
                                                                              "sim model")}
            if abs(pulls["sim model"]) > 3:
                c_sim, c_data = c.loc["sim model", "c_par"], c.loc["data model", "c_par"]
                lines.append(f"  the simulation-trained b leaves c_par = {c_sim:+.2e} "
                             f"({pulls['sim model']:+.1f} sigma) on the data, the data-trained "
                             f"b {c_data:+.2e} ({pulls['data model']:+.1f} sigma)")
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
            seed: int = 0, n_bins: int = 5, selection: Selection = Selection(),
            alpha: float = 0.01, n_mc: int = 5000, delta_b: float | None = None,
            n_boot: int = 200, smooth_degree: int = SMOOTH_DEGREE) -> CompareReport:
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
    seed : seeds the models (for model="gbt"/"nn"), the null simulation and the bootstrap of
        the additive bias.
    n_bins : quantile bins per feature; selection : the science selection (training and
        evaluation rows); alpha : level of ``features_driving`` and of the verdict;
        n_mc : null draws of the max-T statistic; delta_b : the difference in b the caller
        wants to be able to see (the report warns when the sample cannot); n_boot : field
        resamples for the errors of the additive bias.
    """
    proto = _prototype(model, seed)
    features = check_features(proto.features, "data")
    train_d = TrainingSet.from_catalogue(data_catalogue, features, selection=selection,
                                         as_data=True, source="data catalogue")
    train_s = TrainingSet.from_catalogue(sim_catalogue, features, selection=selection,
                                         as_data=False, source="simulation catalogue")
    model_d, model_s = train_d.fit(proto), train_s.fit(proto)
    return compare_models(model_d, model_s, data_catalogue, sim_catalogue=sim_catalogue,
                          seed=seed, n_bins=n_bins, selection=selection, alpha=alpha,
                          n_mc=n_mc, delta_b=delta_b, n_boot=n_boot,
                          smooth_degree=smooth_degree)


def _rows(cat: pd.DataFrame, names, selection: Selection, source: str):
    """(rows, F, t, s, unit, n_units, by, n_bad): the selected noshear rows of ``cat`` with
    finite features ``names`` and s > 0, their feature table, null target, s, error unit
    (``by`` = "field", or "row" with fewer than MIN_FIELDS fields), and the number of
    selected rows left out."""
    sub = cat[training_rows(cat, selection)]
    F = feature_table(sub, names)
    t, s, _ = null_target(sub)
    ok = np.all(np.isfinite(F), axis=1) & np.isfinite(t) & (s > 0)
    unit, n_units, by = _units(field_labels(sub)[ok])
    return sub[ok], F[ok], t[ok], s[ok], unit, n_units, by, int((~ok).sum())


def _units(labels):
    """(unit, n_units, by): every row's error unit, its field (``labels``), or the row itself
    with fewer than MIN_FIELDS fields."""
    unit, units = pd.factorize(labels, sort=True)
    if len(units) < MIN_FIELDS:
        return np.arange(len(unit)), len(unit), "row"
    return np.asarray(unit), int(len(unit) and unit.max() + 1), "field"


def _simulation_rows(sim, model_sim: BoostModel, names, selection: Selection, notes: list):
    """(F, F_model, t, s, unit, n_units, by) of the simulation side: the rows of the model's
    training catalogue or of its training table (``surrogate.training_table``), their features
    ``names`` (binned) and the model's own (predicted on)."""
    if isinstance(sim, TrainingTable):
        sim.check_model(model_sim)
        missing = [f for f in names if f not in sim.X.columns]
        if missing:
            raise ValueError(f"{sim.source}: the training table has no column(s) {missing}: the "
                             "data model uses feature(s) the simulation model was not trained "
                             "on, so its rows cannot be binned by them")
        if sim.selection != selection:
            notes.append(f"the training table's rows are those of the model's selection "
                         f"{sim.selection.to_dict()}, not of the comparison's "
                         f"{selection.to_dict()}")
        unit, n_units, by = _units(pd.Series(sim.group))
        return (sim.X[list(names)].to_numpy(np.float64),
                sim.X[list(model_sim.features_)].to_numpy(np.float64),
                sim.y * sim.sample_weight, sim.sample_weight, unit, n_units, by)
    ts = TrainingSet.from_catalogue(sim, model_sim.features_, selection=selection,
                                    as_data=False, source="simulation catalogue")
    if ts.hash() != getattr(model_sim, "data_hash_", None):
        # A model fitted against the per-galaxy truth had targets that a catalogue without
        # its truth columns cannot give: say which file does.
        truth = ((getattr(model_sim, "metrics_", None) or {}).get("simulation_truth")
                 and not set(TRUTH_COLUMNS) <= set(sim.columns))
        notes.append("the simulation catalogue does not reproduce the simulation model's "
                     "data hash (other rows or selection): its residuals are those of the "
                     "catalogue given" + ("; the model was fitted with the per-galaxy "
                                          f"simulation truth ({', '.join(TRUTH_COLUMNS)}), "
                                          "which this catalogue does not carry: pass the "
                                          "model's training table (train --training-table) "
                                          "instead" if truth else ""))
    sub, F, t, s, unit, n_units, by, _ = _rows(sim, names, selection, "simulation catalogue")
    return F, feature_table(sub, model_sim.features_), t, s, unit, n_units, by


def compare_models(model_data: BoostModel | None, model_sim: BoostModel,
                   catalogue: pd.DataFrame, *,
                   sim_catalogue: pd.DataFrame | TrainingTable | None = None,
                   seed: int = 0, n_bins: int = 5, selection: Selection = Selection(),
                   alpha: float = 0.01, n_mc: int = 5000, delta_b: float | None = None,
                   n_boot: int = 200, smooth_degree: int = SMOOTH_DEGREE) -> CompareReport:
    """Compare the observed ``catalogue``'s b(x) with a fitted simulation model (module
    docstring).

    ``model_data``: the model trained on the data (for the reference column b_data_model and
    the additive bias it leaves; None: left out). ``sim_catalogue``: the simulation model's
    training catalogue or its ``TrainingTable`` (its residual in every bin and that residual's
    error; a table of another model is refused, TrainingTableError), or None (the simulation
    model's own error is then not included: "data only"). Other parameters as in ``compare``.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"compare: alpha must be in (0, 1), got {alpha}")
    if n_mc < 100:
        raise ValueError(f"compare: n_mc must be >= 100 null draws, got {n_mc}")
    if delta_b is not None and not delta_b > 0:
        raise ValueError(f"compare: delta_b must be > 0, got {delta_b}")
    if n_boot < 2:
        raise ValueError(f"compare: n_boot (additive-bias resamples) must be >= 2, got {n_boot}")
    if not (isinstance(smooth_degree, (int, np.integer)) and smooth_degree >= 1):
        raise ValueError(f"compare: smooth_degree must be an integer >= 1, got {smooth_degree!r}")
    rng = np.random.default_rng(seed)
    notes = []
    data = catalogue.drop(columns=[c for c in TRUTH_COLUMNS if c in catalogue.columns])
    if len(data.columns) < len(catalogue.columns):
        notes.append("the data catalogue's simulation-truth columns (chi_round1/2) were "
                     "ignored: it is treated strictly as data")
    models = [m for m in (model_data, model_sim) if m is not None]
    used = set().union(*(m.features_ for m in models))
    # Bins that select on the galaxy's own chi_par break the null condition on the data (its
    # intrinsic mean is not zero there, docs/method.md 8): such features are not binned.
    names = tuple(f for f in FEATURES if f in used and f not in CHI_PAR_FEATURES)
    if not names:
        raise ValueError(f"compare: the models' features {sorted(used)} have none to bin the "
                         "data by (features that select on chi_par cannot be binned)")
    if used & set(CHI_PAR_FEATURES):
        notes.append(f"feature(s) {sorted(used & set(CHI_PAR_FEATURES))} not binned: bins of "
                     "the galaxy's own chi_par break the null condition on the data")

    # Data side: the null condition solved in every entry, b_data = sum t / sum s.
    sub, F, t, s, unit, n_units, by, n_bad = _rows(data, names, selection, "data catalogue")
    if len(F) < 10 * n_bins:
        raise ValueError(f"compare: only {len(F)} usable data rows to compare on "
                         "(selected noshear rows with finite features and s > 0)")
    if n_bad:
        notes.append(f"{n_bad} selected data rows without finite features or with s <= 0 "
                     "(no information on b) left out")
    if by == "row":
        notes.append(f"data catalogue: fewer than {MIN_FIELDS} fields, rows resampled")
    bins = _Bins.of(F, names, n_bins, s)
    b_data, u_data = ratio_estimate(*bins.unit_sums(F, t, s, unit, n_units))
    b_s = model_sim.predict(feature_table(sub, model_sim.features_))
    sim_on_data = bins.means(F, b_s, s)
    data_model = (bins.means(F, model_data.predict(feature_table(sub, model_data.features_)),
                             s) if model_data is not None else np.full(len(b_data), np.nan))
    influences = [u_data]

    # Simulation side: the model on the data rows plus its own residual on its simulations.
    n_sim = 0
    if sim_catalogue is not None:
        error_method = "catalogues"
        s_F, s_Fm, s_t, s_s, s_unit, s_units, s_by = _simulation_rows(
            sim_catalogue, model_sim, names, selection, notes)
        if s_by == "row":
            notes.append(f"simulation catalogue: fewer than {MIN_FIELDS} fields, rows "
                         "resampled")
        n_sim = len(s_F)
        b_hat, u_sim = ratio_estimate(*bins.unit_sums(s_F, s_t, s_s, s_unit, s_units))
        b_s_sim = model_sim.predict(s_Fm)
        sim_resid = b_hat - bins.means(s_F, b_s_sim, s_s)
        empty = ~np.isfinite(sim_resid)
        if empty.any():
            notes.append(f"{int(empty.sum())} entries have no simulation rows (the data reach "
                         "beyond the simulations there): their difference is undefined")
        b_sim = sim_on_data + sim_resid
        influences.append(u_sim)
    else:
        error_method = "data only"
        b_sim = sim_on_data
        u_sim = np.zeros((1, len(b_data)))
        notes.append("no simulation catalogue: the simulation model's own estimation error is "
                     "not included (errors are lower bounds, the p-value too small unless the "
                     "simulations are far larger than the data), and its bias in a bin is not "
                     "corrected by its residual on the simulations")

    delta = b_data - b_sim
    var_d, var_s = np.sum(u_data**2, axis=0), np.sum(u_sim**2, axis=0)
    sd = np.sqrt(var_d + var_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        # Satterthwaite (studentised_null): var(sum u^2) = 2 sum sigma^4 ~ 2/3 sum u^4
        dof = 3 * (var_d + var_s) ** 2 / (np.sum(u_data**4, axis=0) + np.sum(u_sim**4, axis=0))
    dof = np.where(np.isfinite(dof), np.maximum(dof, 1.0), 1.0)
    t_obs = studentised(delta, sd)
    defined = np.isfinite(delta) & (sd > 0)
    t_obs = np.where(defined, t_obs, 0.0)
    null_t = studentised_null(influences, n_mc, rng)
    null_t[:, ~defined] = 0.0
    null = null_t.max(axis=1)
    statistic = float(t_obs.max())

    def bonferroni(x):
        return np.sum(tail_p(np.asarray(x, float)[:, None], dof[None, defined]), axis=1)

    p_bins = float(simulated_or_tail(statistic, null, bonferroni([statistic]))[0])
    # The smooth test, with its own stream of the seed (the max-T draws above stay the same).
    sim_rows = ((s_F, s_t - b_s_sim * s_s, s_s, s_unit, s_units)
                if sim_catalogue is not None else None)
    smooth = smooth_test(F, t - b_s * s, s, unit, n_units, sim_rows, degree=smooth_degree,
                         n_mc=n_mc, rng=np.random.default_rng([seed, 1]), names=names)
    selected = smooth["selected"]
    p_value = smooth["min_p"]["p"]  # the overall test (docs/compare.md: why this one)
    p_global = float(simulated_or_tail(t_obs[0], null_t[:, 0], tail_p(t_obs[0], dof[0]))[0])
    p_adj = simulated_or_tail(t_obs, null, bonferroni(t_obs))
    p_adj = np.where(defined, p_adj, np.nan)

    G = int(defined.sum())
    power = stats.norm.ppf(0.8)
    mde = (stats.norm.ppf(1 - alpha / (2 * max(G, 1))) + power) * sd
    mde_global = float((stats.norm.ppf(1 - alpha / 2) + power) * sd[0])

    table = bins.table.copy()
    table["b_data"], table["b_data_err"] = b_data, np.sqrt(var_d)
    table["b_sim"], table["b_sim_err"] = b_sim, np.sqrt(var_s)
    table["b_data_model"], table["b_sim_model"] = data_model, sim_on_data
    table["delta"], table["delta_err"], table["dof"] = delta, sd, dof
    table["delta_chi"] = delta * table["s_mean"]
    table["delta_chi_err"] = sd * table["s_mean"]
    with np.errstate(invalid="ignore", divide="ignore"):
        table["significance"] = delta / sd
    table["p_adj"] = p_adj
    table["significant"] = p_adj < alpha
    table["mde"] = mde
    feats = table.iloc[1:]
    best = feats["mde"].idxmin() if feats["mde"].notna().any() else None
    min_detectable = {"global": mde_global,
                      "bins": float(feats["mde"].min()) if best is not None else np.nan,
                      "where": (f"{feats.loc[best, 'feature']} bin {feats.loc[best, 'bin']}"
                                if best is not None else "none")}
    feature_p = {f: float(np.nanmin(table.loc[table["feature"] == f, "p_adj"]))
                 for f in names}
    order = sorted(names, key=lambda f: (feature_p[f], -float(
        t_obs[(table["feature"] == f).to_numpy()].max())))
    driving = [f for f in order if feature_p[f] < alpha]

    types = set(data["mcal_type"].unique())
    if set(MCAL_TYPES) <= types:
        b_rows = {"sim model": model_sim.predict(data)}
        if model_data is not None:
            b_rows = {"data model": model_data.predict(data), **b_rows}
        bias = additive_bias(data, b_rows, selection=selection, n_boot=n_boot,
                             seed=int(rng.integers(2**31)))
    else:
        bias = None
        notes.append(f"additive bias not computed: the data catalogue lacks mcal type(s) "
                     f"{sorted(set(MCAL_TYPES) - types)}")
    return CompareReport(p_value=p_value, p_bins=p_bins, p_smooth=smooth["p"],
                         smooth_chi2=smooth["W"], smooth_dof=smooth["K"],
                         smooth_degree=smooth_degree, p_selected=selected["p"],
                         selected_model=selected["model"], selected_chi2=selected["W"],
                         selected_dof=selected["K"], p_min=smooth["min_p"]["p"],
                         min_p_model=smooth["min_p"]["model"], p_global=p_global, statistic=statistic,
                         table=table,
                         features_driving=driving, feature_p=feature_p,
                         min_detectable=min_detectable, additive_bias=bias,
                         error_method=error_method, n_mc=n_mc, alpha=alpha, n_eval=len(F),
                         n_sim=n_sim, delta_b=delta_b, notes=notes, model_data=model_data,
                         model_sim=model_sim)
