"""Multiplicative and additive shear bias from matched variants (docs/method.md 1, 5, 6).

gamma_hat = (1 + m) g_true + c. The catalogue is reduced to sums per (field, variant class,
mcal_type) (:func:`bsm_ml.calibrate.response.reduce_catalogue`); a variant class is the sign of
true_g1, the sign of true_g2 and psf_sign. For a set C of classes, gamma_hat_a(C) =
<chi_corr,a>_noshear(C) / R(C) with every mean a ratio of sums pooled over the exposures of C
and R(C) the response of the same exposures, and g_a(C) is the row-weighted mean true shear.

    1 + m_a = (gamma_hat_a(+) - gamma_hat_a(-)) / (g_a(+) - g_a(-)),
    gamma_hat_a(+/-) = <chi_corr,a>_noshear(+/-) / R(+ and -)
        (+/-: classes with true_g_a > 0 / < 0; NaN when the catalogue has no such pair, e.g.
        component 2 of fields sheared only along g1, or observed data). Both signs share the
        response of their union: an additive term (PSF leakage, c) then cancels exactly in
        the difference instead of entering m through the noise of R(+) - R(-), so m does not
        depend on b unless the correction itself responds to shear.
    c_a = gamma_hat_a(all) - (1 + m_a) g_a(all)
        (all exposures; m_a taken as 0 where it is NaN; for observed data g = 0, so
        c_a = <chi_corr,a> / R, the plain estimate)
    c_psf,a = (c_a(psf_sign = +1) - c_a(psf_sign = -1)) / 2
        (the PSF-induced additive bias, from the PSF-sign variants; NaN without them)
    m = mean of the available m_a

In the +/- difference the shear-independent terms (intrinsic shapes, which the rotated variant
already cancels in each group, pixel noise, PSF leakage) cancel, so sigma_m is far smaller than
with independent galaxies. Errors are bootstrap standard deviations over fields: fields are
resampled with replacement, keeping all variants of a field together, and every estimator is
recomputed on the resampled sums.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pandas as pd

from bsm_ml.calibrate.patches import (
    DEFAULT_N_PATCHES,
    describe_errors,
    resampling_for,
    with_patch_units,
)
from bsm_ml.calibrate.response import (
    bootstrap_weights,
    error_with_reason,
    resampling_weights,
    shear_from_sums,
    sums_for,
)
from bsm_ml.calibrate.selection import Selection

__all__ = ["BIAS_ESTIMATES", "BiasResult", "bias", "bias_from_sums",
           "paired_bias_replicates", "estimate_reasons", "format_value",
           "warn_undefined_errors"]


def _pooled(sums: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Sum ``(..., n_classes, 5, n_bins, 9)`` over the variant classes where ``keep``."""
    return sums[..., keep, :, :, :].sum(axis=-4)


def bias_from_sums(sums: np.ndarray, classes: pd.DataFrame, step: float, b=None) -> dict:
    """m_a, c_a, c_psf,a, m and the response from sums ``(..., n_classes, 5, n_bins, 9)``.

    ``b`` as in :func:`bsm_ml.calibrate.response.shear_from_sums`. Returns arrays of shape
    ``(..., n_bins)`` keyed m1, m2, m, c1, c2, c_psf1, c_psf2, R, R11, R22, and booleans
    ``paired1``, ``paired2``, ``psf_paired`` saying which estimators the variants allow.
    """
    every = np.ones(len(classes), bool)
    full = shear_from_sums(_pooled(sums, every), step, b)
    nan = np.full(full.R.shape, np.nan)
    out = {"R": full.R, "R11": full.R11, "R22": full.R22}
    for a in (0, 1):
        sign = classes[f"g{a + 1}_sign"].to_numpy()
        paired = bool((sign > 0).any() and (sign < 0).any())
        if paired:
            plus = shear_from_sums(_pooled(sums, sign > 0), step, b)
            minus = shear_from_sums(_pooled(sums, sign < 0), step, b)
            response = shear_from_sums(_pooled(sums, sign != 0), step, b).R
            out[f"m{a + 1}"] = ((plus.mean_of("noshear")[..., a]
                                 - minus.mean_of("noshear")[..., a])
                                / response / (plus.g_true[..., a] - minus.g_true[..., a]) - 1)
        else:
            out[f"m{a + 1}"] = nan
        out[f"paired{a + 1}"] = paired
    available = [out[f"m{a + 1}"] for a in (0, 1) if out[f"paired{a + 1}"]]
    out["m"] = np.mean(available, axis=0) if available else nan

    def additive(est, a):
        m_a = out[f"m{a + 1}"] if out[f"paired{a + 1}"] else 0.0
        return est.gamma[..., a] - (1 + m_a) * est.g_true[..., a]

    for a in (0, 1):
        out[f"c{a + 1}"] = additive(full, a)
    psf = classes["psf_sign"].to_numpy()
    out["psf_paired"] = bool((psf > 0).any() and (psf < 0).any())
    for a in (0, 1):
        if out["psf_paired"]:
            plus = shear_from_sums(_pooled(sums, psf > 0), step, b)
            minus = shear_from_sums(_pooled(sums, psf < 0), step, b)
            out[f"c_psf{a + 1}"] = 0.5 * (additive(plus, a) - additive(minus, a))
        else:
            out[f"c_psf{a + 1}"] = nan
    return out


#: The estimators of :func:`bias` (attributes of :class:`BiasResult`, keys of
#: :func:`paired_bias_replicates`).
BIAS_ESTIMATES = ("m1", "m2", "m", "c1", "c2", "c_psf1", "c_psf2", "R", "R11", "R22")


def estimate_reasons(est: dict) -> dict:
    """Why estimates of :func:`bias_from_sums` are undefined by the catalogue's variants:
    {name: reason} for m1, m2, m (no shear-sign pair along a component) and c_psf1, c_psf2
    (no PSF-sign variants)."""
    out = {}
    for a in (1, 2):
        if not est[f"paired{a}"]:
            out[f"m{a}"] = f"no +g/-g variants along g{a}"
    if not (est["paired1"] or est["paired2"]):
        out["m"] = "no shear-sign variants (observed data, or no true shear)"
    if not est["psf_paired"]:
        out["c_psf1"] = out["c_psf2"] = "no PSF-sign variants"
    return out


def format_value(value: float, err: float, reasons: dict, name: str, digits: int = 4) -> str:
    """``value +- err``, or "undefined (reason)" for either, from ``reasons`` ({name: why},
    {name_err: why})."""
    if not np.isfinite(value):
        return f"undefined ({reasons.get(name, 'not finite')})"
    text = f"{value:.{digits}e}"
    if np.isfinite(err):
        return f"{text} +- {err:.2e}"
    return f"{text} +- undefined ({reasons.get(name + '_err', 'not finite')})"


@dataclasses.dataclass
class BiasResult:
    """m and c of a catalogue with bootstrap errors over fields (see the module docstring).

    Attributes ``m1, m2, m, c1, c2, c_psf1, c_psf2, R, R11, R22`` and their ``*_err``; ``N``
    selected noshear rows, ``n_fields`` (resampling units: fields or patches), ``n_exposures``,
    ``n_boot``, ``b`` (the boost used: a float, or "stored" for the catalogue's chi_corr
    columns, or "per-row"), ``resampling`` ("fields" or "patches of P arcsec", with
    "(automatic for one field)" when chosen so), ``error_method`` ("bootstrap" or
    "jackknife") and ``reasons``:
    {name: why} for every estimate or error that is undefined (NaN; null in JSON), e.g.
    {"m_err": "one field", "c_psf1": "no PSF-sign variants"}.
    """

    m1: float
    m1_err: float
    m2: float
    m2_err: float
    m: float
    m_err: float
    c1: float
    c1_err: float
    c2: float
    c2_err: float
    c_psf1: float
    c_psf1_err: float
    c_psf2: float
    c_psf2_err: float
    R: float
    R_err: float
    R11: float
    R11_err: float
    R22: float
    R22_err: float
    N: int
    n_fields: int
    n_exposures: int
    n_boot: int
    b: float | str
    resampling: str = "fields"
    error_method: str = "bootstrap"
    reasons: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict (NaN for undefined estimators; ``reasons`` says why)."""
        return dataclasses.asdict(self)

    def table(self) -> str:
        """The result as a small text table; undefined values and errors with their reason."""
        errors = describe_errors(self.error_method, self.resampling, self.n_boot, self.n_fields)
        lines = [f"N = {self.N} selected noshear rows, {self.n_exposures} exposures, b = "
                 f"{self.b}; errors: {errors}",
                 f"{'':8s} value +- error"]
        for k in BIAS_ESTIMATES:
            lines.append(f"{k:8s} " + format_value(getattr(self, k), getattr(self, k + "_err"),
                                                   self.reasons, k))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


def warn_undefined_errors(values: dict, reasons: dict, what: str) -> None:
    """One warning naming the estimates that are defined but whose error is not."""
    bad = {k: reasons[k + "_err"] for k in values if not k.endswith("_err")
           and np.all(np.isfinite(values[k])) and k + "_err" in reasons}
    if bad:
        listed = "; ".join(f"{k}: {r}" for k, r in bad.items())
        hint = (" (errors from spatial patches: patch_arcsec, --patch-arcsec)"
                if {"one field", "one patch"} & set(bad.values()) else "")
        warnings.warn(f"{what}: error undefined for {listed}{hint}", UserWarning, stacklevel=3)


def bias(cat, *, b=None, selection: Selection | None = None, n_boot: int = 500,
         rng: np.random.Generator, source: str = "catalogue",
         patch_arcsec: float | str | None = "auto", error_method: str = "auto",
         n_patches: int = DEFAULT_N_PATCHES) -> BiasResult:
    """m and c of ``cat`` with errors over fields or spatial patches (docs/method.md 5, 6).

    Parameters
    ----------
    cat : catalogue DataFrame (all five mcal_types; truth columns for m), or its
        :class:`~bsm_ml.calibrate.response.CatalogueSums` (e.g. read from reduced tables:
        the same numbers, see :func:`~bsm_ml.calibrate.response.sums_for`).
    b : None (use the stored chi_corr columns), a float (applied to the sums), or a per-row
        array (catalogues only): the boost.
    selection : the science cut, applied to each mcal_type's own rows (default
        ``Selection()``; for sums, None or the cut they were made with).
    n_boot : bootstrap resamples (unused by the jackknife).
    rng : numpy Generator for the bootstrap.
    patch_arcsec : None (resample fields), the side of square patches that are resampled
        instead (``bsm_ml.calibrate.patches``; for observed data, docs/method.md 12), or
        "auto" (the default): patches of about ``n_patches`` for a catalogue of one field,
        else fields (``bsm_ml.calibrate.patches.resampling_for``).
    error_method : "bootstrap", "jackknife" (delete-one unit) or "auto" (the default: the
        jackknife over patches, the bootstrap over fields; docs/method.md 6.9).

    Errors that cannot be estimated (one field, too few fields for the variants) are NaN with
    the reason in ``reasons``, and a warning names them.
    """
    resampling = resampling_for(cat, patch_arcsec, error_method, n_patches, source)
    sums, b_sums = sums_for(with_patch_units(cat, resampling.patch_arcsec, source), b=b,
                            selection=selection, source=source)
    weights = resampling_weights(resampling.method, sums.n_fields, n_boot, rng)
    est = bias_from_sums(sums.resampled(weights=weights), sums.classes, sums.step, b=b_sums)
    values, reasons = {}, estimate_reasons(est)
    for k in BIAS_ESTIMATES:
        v = est[k][..., 0]
        err, why = error_with_reason(v, sums.n_fields, resampling.unit, resampling.method)
        values[k], values[k + "_err"] = float(v[0]), float(err)
        if not np.isfinite(v[0]):
            reasons.setdefault(k, "not finite (zero response?)")
            reasons[k + "_err"] = reasons[k]
        elif why:
            reasons[k + "_err"] = why
        else:
            reasons.pop(k, None)
    if n_boot >= 2 or resampling.method == "jackknife":    # n_boot < 2: no bootstrap errors
        warn_undefined_errors({k: values[k] for k in BIAS_ESTIMATES}, reasons, source)
    n = int(round(sums.component("n", mcal="noshear")[..., 0].sum()))
    b_label = sums.boost if b is None else ("per-row" if np.ndim(b) else float(b))
    return BiasResult(**values, N=n, n_fields=sums.n_fields, n_exposures=sums.n_exposures,
                      n_boot=n_boot, b=b_label, resampling=resampling.label,
                      error_method=resampling.method, reasons=reasons)


def paired_bias_replicates(cats: list, *, b, selection: Selection | None = None, n_boot: int,
                           rng: np.random.Generator, source: str = "catalogue") -> list:
    """Bootstrap replicates of m, c, ... for catalogues made from the same fields, resampled
    with the same field counts.

    For the points of a scan that re-uses the galaxies and the noise (a PSF-model error, say),
    the difference of two points' replicates gives the error of the *change*, in which shape
    and pixel noise cancel; the error of each point alone does not. ``b``: one boost for all
    catalogues (as in :func:`bias`) or a list with one per catalogue; ``cats`` may also be
    their :class:`~bsm_ml.calibrate.response.CatalogueSums`. Returns, per catalogue,
    a dict from the names of ``BIAS_ESTIMATES`` to arrays (1 + n_boot,) (index 0 the estimate).
    Raises ValueError if the catalogues do not hold the same fields and variant classes.
    """
    bs = list(b) if isinstance(b, (list, tuple)) else [b] * len(cats)
    reduced = [sums_for(c, b=bi, selection=selection, source=f"{source}[{i}]")
               for i, (c, bi) in enumerate(zip(cats, bs))]
    sums = [s for s, _ in reduced]
    ref = sums[0]
    for i, s in enumerate(sums[1:], start=1):
        if not np.array_equal(s.fields, ref.fields):
            diff = sorted(set(s.fields) ^ set(ref.fields))
            raise ValueError(f"{source}[{i}] and {source}[0] hold different fields "
                             f"(e.g. {diff[:5]}): paired differences need the same fields")
        if not s.classes.equals(ref.classes):
            raise ValueError(f"{source}[{i}] and {source}[0] hold different variant classes")
    weights = bootstrap_weights(ref.n_fields, n_boot, rng)
    out = []
    for s, b_sums in reduced:
        est = bias_from_sums(s.resampled(weights=weights), s.classes, s.step, b=b_sums)
        out.append({k: est[k][..., 0] for k in BIAS_ESTIMATES})
    return out
