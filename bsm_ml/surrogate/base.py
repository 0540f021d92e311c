"""What the b_sm models share: the scikit-learn estimator interface, the catalogue -> training
sample helper, the mode guard, the early-stopping split, the fallback to the scalar b_sm, the
training domain and the sane range of b. The model-specific part is ``_fit_features`` /
``_predict_features``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import warnings

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.metrics import r2_score
from sklearn.utils.validation import check_is_fitted, validate_data

from ..calibrate.selection import Selection, select
from ..catalog import require_columns
from .features import (
    CHI_PAR_FEATURES,
    FEATURE_SCHEMA,
    FEATURES,
    SAFE_FEATURES,
    TRUTH_COLUMNS,
    check_features,
    feature_table,
    null_target,
    training_rows,
)
from .loss import binned_null_chi2

__all__ = ["BoostModel", "training_sample", "data_hash", "B_ABS_MAX", "ModelOutputError",
           "SETUP_COLUMNS"]

#: The sane range of a boost: |b| <= B_ABS_MAX. KSB's b = 1; learned boosts stay within tenths
#: to a few units of it. A boost model (trained on schema features) refuses to return a b
#: outside it; a model file whose trees can reach outside it is refused on load.
B_ABS_MAX = 10.0
#: Catalogue columns describing the set-up a model was trained on (recorded; the numeric ones,
#: the weight width and the pixel scale, are checked by predict; the set-up name, which stands
#: for the PSF family of simulations, is a record only).
SETUP_COLUMNS = ("setup", "sigma_w_arcsec", "pixel_scale")
#: Stopping before this fraction of the budget is reported (the model may be underfitted by a
#: too small budget or an unlucky split, or the data have little to learn from).
EARLY_STOP_WARN_FRACTION = 0.02


def _rows(n: int, total: int) -> str:
    """"n of total rows (share)", the share with three significant digits: a handful of rows
    out of 1e5 is not "0.0%"."""
    return f"{int(n)} of {int(total)} rows ({100 * n / total:.3g}%)"


class ModelOutputError(ValueError):
    """A boost model gave b outside the sane range (``B_ABS_MAX``)."""


def data_hash(X, y, sample_weight) -> str:
    """sha256 of the training arrays (features, y, weights) as float64: identifies the data."""
    h = hashlib.sha256()
    for a in (X, y, sample_weight):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def training_sample(catalogue: pd.DataFrame, selection: Selection = Selection(), *,
                    features=SAFE_FEATURES, groups: str | None = "field_id"):
    """(X, y, sample_weight, groups): the training sample of a catalogue in estimator form.

    Rows: the ``noshear`` rows passing ``selection`` (``features.training_rows``) with finite
    features and ``s > 0`` (the others carry no information on b). X: DataFrame of
    ``features``; y = t / s and sample_weight = s, with t the polarisation along the PSF
    direction to be nulled and s the PSF-induced polarisation at b = 1
    (``features.null_target``; least squares on them is the null condition, loss.py);
    groups: the catalogue column ``groups`` (the field, for GroupKFold; None if absent or
    ``groups=None``).

    For the null-residual ``score`` and cross-validation by fields with scikit-learn::

        import sklearn
        sklearn.set_config(enable_metadata_routing=True)
        model = GBTBoost().set_fit_request(sample_weight=True, groups=True) \
            .set_score_request(sample_weight=True)
        cross_val_score(model, X, y, cv=GroupKFold(),
                        params={"sample_weight": w, "groups": g})

    (groups go to the splitter and to fit, whose early-stopping split then keeps fields whole;
    without routing, ``cross_val_score(model, X, y, groups=g, cv=GroupKFold(),
    params={"sample_weight": w})`` also works, but scores with unit weights.)
    """
    sub = catalogue[training_rows(catalogue, selection)]
    t, s, _ = null_target(sub)
    F = feature_table(sub, tuple(features))
    good = np.all(np.isfinite(F), axis=1) & np.isfinite(t) & (s > 0)
    X = pd.DataFrame(F[good], columns=list(features))
    g = None
    if groups is not None and groups in sub.columns:
        g = np.asarray(sub[groups].astype(str))[good]
    return X, t[good] / s[good], s[good], g


def _is_catalogue(X) -> bool:
    return isinstance(X, pd.DataFrame) and "mcal_type" in X.columns


class BoostModel(RegressorMixin, BaseEstimator):
    """Base of the b_sm(x) models: scikit-learn regressors of y = t / s with sample_weight = s
    (docs/method.md 8; ``training_sample``).

    ``fit(X, y, sample_weight=None, groups=None)``: X an array or DataFrame of features. Named
    features (a DataFrame, or the ``features`` parameter) must be names of
    ``features.FEATURES``; the model then is a boost model and ``predict`` also takes a
    catalogue. An array without ``features`` is a generic regression problem (columns x0,
    x1, ...; no catalogue predictions, not saveable). ``groups``: one label per row; the
    early-stopping split then takes whole groups (matched variants of a field share galaxies
    and field-level features, so a split by rows lets the validation set see what training
    saw). Rows with a non-finite feature or a weight <= 0 carry no information on b and are
    dropped (``metrics_["n_dropped"]``).

    ``fit_catalogue(catalogue, selection)``: the same on a catalogue (``training_sample``),
    grouped by the estimator parameter ``validation_by`` (e.g. ``"field_id"``) if set; records
    the training set-up (``SETUP_COLUMNS``).

    The fitted model is never worse than the scalar b_sm on the held-out split: when nothing
    beats it there, the model is the scalar (trees: no tree kept; network: its initial state)
    and fit warns; it also warns when early stopping ends in the first
    ``EARLY_STOP_WARN_FRACTION`` of the budget, or when the budget ends the fit while the
    held-out loss still falls.

    ``predict(catalogue or X)``: b for every row (any mcal_type: the model is applied in all
    five catalogues); NaN where a feature is not finite, never a guess. A boost model refuses
    b outside ``|b| <= B_ABS_MAX`` (ModelOutputError; on catalogue rows outside the training
    selection such a b is NaN instead, with a warning) and warns, with the fraction of rows,
    when rows lie outside the training range of a feature (``domain_``) or a catalogue's
    set-up differs from the training one.

    ``score(X, y, sample_weight)``: the weighted null residual relative to the sample's own
    scalar b_sm, ``1 - sum (t - b s)^2 / s / sum (t - b0 s)^2 / s`` with b0 = sum t / sum s
    (weighted R^2 of y with weight s; higher is better; > 0 means better than the scalar of the
    scored sample itself). Without sample_weight it is the unweighted R^2 of y, which is not
    the null residual: pass ``sample_weight=s``.

    Modes: ``mode="data"`` (no truth) refuses features that select on chi_par (ValueError
    naming them): conditioning on the galaxy's own chi_par breaks the null condition (the
    intrinsic mean of chi_par in such a region is not zero), and the model learns to erase shape
    noise and shear. ``mode="simulation"`` allows them; it is meant for per-galaxy truth, and
    ``fit_catalogue`` warns if chi_par is used without it.
    """

    kind = None  # "gbt" or "nn", set by subclasses (the store uses it)

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = True   # NaN rows: dropped in fit, NaN b in predict
        return tags

    # -- fitting ---------------------------------------------------------------------------
    def _named(self, X):
        """(X, names): with named features (the ``features`` parameter, or a DataFrame whose
        columns are all schema names) X becomes the float array of those columns, selected by
        name; otherwise X is returned as given and names is None."""
        names = None
        if self.features is not None:
            names = check_features(self.features, self.mode)
        elif isinstance(X, pd.DataFrame) and len(X.columns) and all(
                isinstance(c, str) and c in FEATURES for c in X.columns):
            names = check_features(tuple(X.columns), self.mode)
        if names is not None and isinstance(X, pd.DataFrame):
            missing = [f for f in names if f not in X.columns]
            if missing:
                raise ValueError(f"X lacks feature column(s) {missing}")
            X = X[list(names)].to_numpy(np.float64)
        return X, names

    def fit(self, X, y, sample_weight=None, groups=None):
        """Fit b(x) to y = t / s with weight s (class docstring). Returns self."""
        X, names = self._named(X)
        if sample_weight is not None and y is not None:
            # y = t / s is undefined where s <= 0; those rows are dropped, so any y will do
            w = np.asarray(sample_weight, float)
            y = np.asarray(y, float)
            if w.shape == y.shape:
                y = np.where(w > 0, y, 0.0)
        F, y = validate_data(self, X, y, ensure_all_finite="allow-nan", y_numeric=True,
                             dtype=np.float64)
        if names is not None and F.shape[1] != len(names):
            raise ValueError(f"X must have shape (n, {len(names)}) for features {list(names)}, "
                             f"got {F.shape}")
        w = np.ones(len(F)) if sample_weight is None else np.asarray(sample_weight, float)
        if w.shape != (len(F),):
            raise ValueError(f"fit: sample_weight must have shape ({len(F)},), got {w.shape}")
        if groups is not None:
            groups = np.asarray(groups)
            if groups.shape != (len(F),):
                raise ValueError(f"fit: groups must have one label per row ({len(F)}), got "
                                 f"shape {groups.shape}")
        if len(w) and not np.any(w > 0):
            raise ValueError("fit: every sample weight is zero or negative: no information on b")
        good = np.all(np.isfinite(F), axis=1) & np.isfinite(w) & (w > 0)
        n_dropped = int(np.sum(~good))
        F, y, w = F[good], y[good], w[good]
        groups = None if groups is None else groups[good]
        if len(F) < 2:
            raise ValueError(f"fit: n_samples = {len(F)} usable (finite features, weight > 0; "
                             f"{n_dropped} dropped): need at least 2")
        self.features_ = names if names is not None else tuple(f"x{j}" for j in
                                                               range(F.shape[1]))
        self.schema_features_ = names is not None
        self.feature_schema_ = {k: FEATURE_SCHEMA[k] for k in ("name", "version")}
        self.data_hash_ = data_hash(F, y, w)
        self.domain_ = {"features": {f: [float(F[:, j].min()), float(F[:, j].max())]
                                     for j, f in enumerate(self.features_)}, "setup": None}
        split = self._split(len(F), groups)
        stop = self._fit_features(F, y, w, split)
        self.metrics_ = self._metrics(F, y * w, w, n_dropped)
        self.metrics_["validation_split"] = "rows" if groups is None else "groups"
        self.metrics_["n_validation"] = int(len(split[1]))
        self.metrics_["early_stopping"] = stop
        self.metrics_["simulation_truth"] = None
        self.metrics_["scalar_fallback"] = stop["stopped_at"] <= 0
        self._warn_stopping(stop)
        return self

    def fit_catalogue(self, catalogue: pd.DataFrame, selection: Selection = Selection()):
        """Fit on a catalogue's training sample (``training_sample``). Returns self."""
        features = check_features(self.features, self.mode)
        by = getattr(self, "validation_by", None)
        if by is not None:
            require_columns(catalogue, (by,), "catalogue (validation_by)")
        X, y, w, g = training_sample(catalogue, selection, features=features, groups=by)
        has_truth = all(c in catalogue.columns for c in TRUTH_COLUMNS)
        if not has_truth and set(features) & set(CHI_PAR_FEATURES):
            warnings.warn(f"{type(self).__name__}: chi_par is a feature but the catalogue has "
                          "no simulation truth (chi_round1, chi_round2): the model will erase "
                          "shape noise and shear (docs/method.md 8)", UserWarning, stacklevel=2)
        n_selected = int(np.sum(training_rows(catalogue, selection)))
        self.fit(X, y, sample_weight=w, groups=g)
        self.metrics_["n_dropped"] += n_selected - len(X)
        self.metrics_["n_selected"] = n_selected
        self.metrics_["simulation_truth"] = has_truth
        self.domain_["setup"] = {c: sorted({str(v) if c == "setup" else float(v)
                                            for v in catalogue[c].dropna().unique()})
                                 for c in SETUP_COLUMNS if c in catalogue.columns}
        self.domain_["selection"] = dataclasses.asdict(selection)
        return self

    def _warn_stopping(self, stop):
        scalar = self.metrics_["b_sm_scalar"]
        if stop["stopped_at"] <= 0:
            why = stop.get("reason") or (f"nothing beat it on the held-out split "
                                         f"({self.metrics_['n_validation']} rows of "
                                         f"{self.metrics_['n_train']})")
            warnings.warn(f"{type(self).__name__}: the model is the scalar b_sm = "
                          f"{scalar:.4f}: {why}", UserWarning, stacklevel=3)
        elif stop["stopped_at"] < EARLY_STOP_WARN_FRACTION * stop["budget"]:
            warnings.warn(f"{type(self).__name__}: early stopping at {stop['stopped_at']} of "
                          f"{stop['budget']} {stop['unit']} (< "
                          f"{EARLY_STOP_WARN_FRACTION:.0%} of the budget): little was learnt; "
                          "check the training rows and the leaf / batch size",
                          UserWarning, stacklevel=3)
        elif stop["stopped_at"] >= stop["budget"]:
            limit = "max_iter" if stop["unit"] == "iterations" else "max_epochs"
            warnings.warn(f"{type(self).__name__}: the held-out loss was still falling at the "
                          f"last of its {stop['budget']} {stop['unit']}: the budget, not early "
                          f"stopping, ended the fit; a larger {limit} may fit better",
                          UserWarning, stacklevel=3)

    def _split(self, n, groups=None):
        """Training / validation indices: a seeded permutation of the rows, or of the groups
        (whole groups go to validation until ``validation_fraction`` of the rows is reached)."""
        rng = np.random.default_rng(self.random_state)
        if not 0 < self.validation_fraction < 1:
            raise ValueError(f"validation_fraction must be in (0, 1), got "
                             f"{self.validation_fraction}")
        if groups is None:
            perm = rng.permutation(n)
            n_val = min(max(int(round(self.validation_fraction * n)), 1), n - 1)
            return np.sort(perm[n_val:]), np.sort(perm[:n_val])
        labels, code = np.unique(groups, return_inverse=True)
        if len(labels) < 2:
            raise ValueError(f"fit: a validation split by groups needs at least 2 groups, got "
                             f"{len(labels)}")
        order = rng.permutation(len(labels))
        sizes = np.bincount(code, minlength=len(labels))[order]
        n_groups = int(np.searchsorted(np.cumsum(sizes), self.validation_fraction * n) + 1)
        n_groups = min(max(n_groups, 1), len(labels) - 1)
        val = np.isin(code, order[:n_groups])
        return np.flatnonzero(~val), np.flatnonzero(val)

    def _metrics(self, F, t, s, n_dropped, n_bins=20):
        """Training metrics: scalar b_sm and the binned residual chi^2 per feature for the
        scalar and for the model (on the training rows, so the model's chi^2 is optimistic)."""
        scalar = float(np.sum(t) / np.sum(s))
        b = self._predict_features(F)
        out = {"n_train": int(len(F)), "n_dropped": n_dropped, "b_sm_scalar": scalar,
               "b_mean": float(np.mean(b)), "b_std": float(np.std(b)), "bins": {}}
        if len(F) < 2 * n_bins:
            return out
        for j, name in enumerate(self.features_):
            cs = binned_null_chi2(F[:, j], t - scalar * s, n_bins)
            cm = binned_null_chi2(F[:, j], t - b * s, n_bins)
            out["bins"][name] = {"ndof": cm["ndof"], "chi2_scalar": cs["chi2"],
                                 "chi2_model": cm["chi2"],
                                 "max_abs_c_scalar": float(np.max(np.abs(cs["c"]))),
                                 "max_abs_c_model": float(np.max(np.abs(cm["c"])))}
        return out

    # -- prediction ------------------------------------------------------------------------
    def predict(self, X) -> np.ndarray:
        """b for every row of a catalogue (any mcal_type) or of a feature array; NaN where a
        feature is not finite (class docstring for the checks)."""
        check_is_fitted(self, "features_")
        if _is_catalogue(X):
            if not self.schema_features_:
                raise ValueError(f"{type(self).__name__} was fitted on unnamed features: it "
                                 "predicts feature arrays, not catalogues")
            F = feature_table(X, self.features_)
            self._check_setup(X)
            in_sample = self._in_training_selection(X)
        elif self.schema_features_:
            if isinstance(X, pd.DataFrame):
                missing = [f for f in self.features_ if f not in X.columns]
                if missing:
                    raise ValueError(f"predict: X lacks feature column(s) {missing}")
                X = X[list(self.features_)]          # by name: any column order
            F = np.asarray(X, dtype=np.float64)
            if F.ndim != 2 or F.shape[1] != len(self.features_):
                raise ValueError(f"X must have shape (n, {len(self.features_)}) for features "
                                 f"{list(self.features_)}, got {F.shape}")
            in_sample = np.ones(len(F), bool)
        else:
            F = validate_data(self, X, reset=False, ensure_all_finite="allow-nan",
                              dtype=np.float64)
            in_sample = np.ones(len(F), bool)
        b = np.full(len(F), np.nan)
        ok = np.all(np.isfinite(F), axis=1)
        if ok.any():
            b[ok] = self._predict_features(np.ascontiguousarray(F[ok]))
        if self.schema_features_:
            b = self._outside_selection_unset(b, in_sample)
            self._check_output(b)
            self._check_domain(F[ok & in_sample])
        return b

    def _outside_selection_unset(self, b, in_sample):
        """b with NaN, and a warning, for catalogue rows outside the training selection where
        b leaves the sane range: rows the model was not made for (flagged or far fainter
        detections, |chi| of hundreds) on which a network extrapolates without bound. Within
        the selection such a b still makes predict fail (``_check_output``)."""
        wild = ~in_sample & (np.abs(b) > B_ABS_MAX)
        if wild.any():
            lo, hi = np.min(b[wild]), np.max(b[wild])
            warnings.warn(f"{type(self).__name__}: b outside the sane range |b| <= "
                          f"{B_ABS_MAX:g} for {int(wild.sum())} of {len(b)} rows outside the "
                          f"training selection (min {lo:.4g}, max {hi:.4g}): set to NaN, no b "
                          "for them", UserWarning, stacklevel=3)
            b = np.where(wild, np.nan, b)
        return b

    def _in_training_selection(self, cat):
        """Rows of a catalogue passing the selection the model was trained with (all rows if
        none was recorded): the training range is judged on those only."""
        sel = (getattr(self, "domain_", None) or {}).get("selection")
        return np.ones(len(cat), bool) if sel is None else select(cat, Selection(**sel))

    def _check_output(self, b):
        bad = np.abs(b) > B_ABS_MAX
        if bad.any():
            raise ModelOutputError(
                f"{type(self).__name__}: b outside the sane range |b| <= {B_ABS_MAX:g} for "
                f"{int(bad.sum())} of {len(b)} rows (min {np.nanmin(b):.4g}, max "
                f"{np.nanmax(b):.4g}): refusing a broken or extrapolating model")

    def _check_domain(self, F):
        ranges = (getattr(self, "domain_", None) or {}).get("features")
        if not ranges or not len(F):
            return
        lo = np.array([ranges[f][0] for f in self.features_])
        hi = np.array([ranges[f][1] for f in self.features_])
        out = (F < lo) | (F > hi)
        if out.any():
            per = ", ".join(f"{f} {int(out[:, j].sum())}" for j, f in enumerate(self.features_)
                            if out[:, j].any())
            warnings.warn(f"{type(self).__name__}: {_rows(out.any(axis=1).sum(), len(F))} "
                          f"outside the training range of its features ({per}): b there is an "
                          "extrapolation", UserWarning, stacklevel=3)

    def _check_setup(self, cat):
        setup = (getattr(self, "domain_", None) or {}).get("setup") or {}
        for col, values in setup.items():
            if col == "setup" or col not in cat.columns or not values:
                continue
            v = cat[col].to_numpy(float)
            ref = np.asarray(values, float)
            off = np.all(np.abs(v[:, None] - ref[None, :]) > 1e-6 * np.abs(ref[None, :]),
                         axis=1)
            if off.any():
                seen = sorted({str(x) for x in v[off]})[:3]
                warnings.warn(f"{type(self).__name__}: {_rows(off.sum(), len(v))} have {col} "
                              f"{seen}, the model was trained on {values}: b there is an "
                              "extrapolation", UserWarning, stacklevel=3)

    def score(self, X, y, sample_weight=None):
        """The weighted null residual relative to the scored sample's scalar b_sm (class
        docstring): ``r2_score(y, predict(X), sample_weight=s)``; higher is better."""
        return float(r2_score(y, self.predict(X), sample_weight=sample_weight))
