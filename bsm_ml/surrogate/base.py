"""What the b_sm models share: catalogue -> training sample, the mode guard, prediction on any
catalogue, training metrics. The model-specific part is ``_fit_features`` / ``_predict_features``.
"""

from __future__ import annotations

import hashlib
import warnings

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError

from ..calibrate.selection import Selection
from ..catalog import require_columns
from .features import (
    CHI_PAR_FEATURES,
    FEATURE_SCHEMA,
    check_features,
    feature_table,
    null_target,
    training_rows,
)
from .loss import binned_null_chi2, null_scalar

#: Fewest usable training rows accepted (the null condition needs many galaxies per region).
MIN_TRAINING_ROWS = 1000


def _is_catalogue(X) -> bool:
    return isinstance(X, pd.DataFrame) and "mcal_type" in X.columns


def data_hash(F, t, s) -> str:
    """sha256 of the training arrays (features, target, s) as float64: identifies the data."""
    h = hashlib.sha256()
    for a in (F, t, s):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


class BoostModel(BaseEstimator):
    """Base of the b_sm(x) models (scikit-learn estimator conventions; docs/method.md 8).

    ``fit(catalogue)``: a DataFrame in the catalogue schema. The model trains on its
    ``noshear`` rows that pass the science selection (``selection``, a
    bsm_ml.calibrate.selection.Selection; default 20 < mag_w < 24.5, snr > 10, flags == 0),
    builds its own features and the null-condition target (``features.null_target``: chi_par,
    or the PSF-induced (chi - chi_round)_par when the simulation-truth columns ``chi_round1``,
    ``chi_round2`` are present).

    ``fit(X, t, s)``: arrays instead: X (n, n_features) in ``features_`` order, t the
    polarisation along the PSF direction to be nulled, s the PSF-induced polarisation at b = 1.

    Rows with s <= 0 (no PSF anisotropy, or non-positive P^sm: flagged) or non-finite values
    carry no information on b and are dropped from training; ``metrics_["n_dropped"]`` counts
    them.

    ``predict(catalogue or X)`` gives b for every row (any mcal_type: the model is applied in
    all five catalogues); rows with a non-finite feature get NaN, never a guess.

    Modes: ``mode="data"`` (no truth) refuses features that select on chi_par (ValueError
    naming them): conditioning on the galaxy's own chi_par breaks the null condition (the
    intrinsic mean of chi_par in such a region is not zero), and the model learns to erase shape
    noise and shear. ``mode="simulation"`` allows them; it is meant for per-galaxy truth, and
    warns if chi_par is used without it.
    """

    kind = None  # "gbt" or "nn", set by subclasses (the store uses it)

    # -- fitting ---------------------------------------------------------------------------
    def fit(self, X, t=None, s=None, *, selection: Selection = Selection(), groups=None):
        """Fit b(x) (see the class docstring for the two call forms). Returns self.

        ``groups``: one label per row (of X, or of the catalogue's training rows); the
        validation split for early stopping then takes whole groups. For a catalogue the
        estimator parameter ``validation_by`` (a column, e.g. ``"field_id"``) gives them: the
        matched variants of a field share galaxies and field-level features (noise, PSF), so
        a split by rows lets the validation set see what training saw. Default: rows.
        """
        features = check_features(self.features, self.mode)
        if _is_catalogue(X):
            if t is not None or s is not None:
                raise ValueError("fit(catalogue): t and s are built from the catalogue; "
                                 "pass them only with a feature array")
            sub = X[training_rows(X, selection)]
            t, s, has_truth = null_target(sub)
            F = feature_table(sub, features)
            by = getattr(self, "validation_by", None)
            if groups is None and by is not None:
                require_columns(sub, (by,), "catalogue (validation_by)")
                groups = np.asarray(sub[by].astype(str))
        else:
            if t is None or s is None:
                raise ValueError("fit(X, t, s): t and s are required with a feature array")
            F, t, s = self._check_array(X, features), np.asarray(t, float), np.asarray(s, float)
            if t.shape != (len(F),) or s.shape != (len(F),):
                raise ValueError(f"fit: t and s must have shape ({len(F)},), got {t.shape}, "
                                 f"{s.shape}")
            has_truth = None
        if has_truth is False and set(features) & set(CHI_PAR_FEATURES):
            warnings.warn(f"{type(self).__name__}: chi_par is a feature but the catalogue has "
                          "no simulation truth (chi_round1, chi_round2): the model will erase "
                          "shape noise and shear (docs/method.md 8)", UserWarning, stacklevel=2)
        if groups is not None:
            groups = np.asarray(groups)
            if groups.shape != (len(F),):
                raise ValueError(f"fit: groups must have one label per training row "
                                 f"({len(F)}), got shape {groups.shape}")
        good = np.all(np.isfinite(F), axis=1) & np.isfinite(t) & (s > 0)
        n_dropped = int(np.sum(~good))
        F, t, s = F[good], t[good], s[good]
        groups = None if groups is None else groups[good]
        if len(F) < MIN_TRAINING_ROWS:
            raise ValueError(f"fit: only {len(F)} usable training rows (need >= "
                             f"{MIN_TRAINING_ROWS}; {n_dropped} dropped for s <= 0 or "
                             "non-finite values)")
        self.features_ = features
        self.n_features_in_ = len(features)
        self.feature_schema_ = {k: FEATURE_SCHEMA[k] for k in ("name", "version")}
        self.data_hash_ = data_hash(F, t, s)
        self._fit_features(F, t, s, self._split(len(F), groups))
        self.metrics_ = self._metrics(F, t, s, n_dropped)
        self.metrics_["validation_split"] = "rows" if groups is None else "groups"
        # Whether t was the per-galaxy PSF-induced polarisation (simulation truth) or chi_par.
        self.metrics_["simulation_truth"] = has_truth
        return self

    def _split(self, n, groups=None):
        """Training / validation indices: a seeded permutation of the rows, or of the groups
        (whole groups go to validation until ``validation_fraction`` of the rows is reached)."""
        rng = np.random.default_rng(self.random_state)
        if groups is None:
            perm = rng.permutation(n)
            n_val = int(round(self.validation_fraction * n))
            if not 0 < n_val < n:
                raise ValueError(f"validation_fraction={self.validation_fraction} leaves no "
                                 f"training or validation rows out of {n}")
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
        scalar = null_scalar(t, s)
        b = self._predict_features(F)
        out = {"n_train": int(len(F)), "n_dropped": n_dropped, "b_sm_scalar": scalar,
               "b_mean": float(np.mean(b)), "b_std": float(np.std(b)), "bins": {}}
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
        feature is not finite."""
        if not hasattr(self, "features_"):
            raise NotFittedError(f"{type(self).__name__} is not fitted")
        F = feature_table(X, self.features_) if _is_catalogue(X) else \
            self._check_array(X, self.features_)
        b = np.full(len(F), np.nan)
        ok = np.all(np.isfinite(F), axis=1)
        if ok.any():
            b[ok] = self._predict_features(np.ascontiguousarray(F[ok]))
        return b

    @staticmethod
    def _check_array(X, features):
        if isinstance(X, pd.DataFrame):
            missing = [f for f in features if f not in X.columns]
            if missing:
                raise ValueError(f"feature table lacks column(s) {missing}")
            X = X[list(features)]
        F = np.asarray(X, dtype=float)
        if F.ndim != 2 or F.shape[1] != len(features):
            raise ValueError(f"X must have shape (n, {len(features)}) for features "
                             f"{list(features)}, got {F.shape}")
        return F
