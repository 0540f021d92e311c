"""The scalar boost b_sm and b_sm in bins (docs/method.md 7).

chi_corr(b) = chi - b P^sm p is linear in b, so the additive bias is too, and the b that nulls it
follows from the noshear catalogue alone (no truth needed). Per component a, with means over the
selected noshear rows pooled over exposures (ratios of sums),

    X_a = <chi_a>,   Y_a = <P^sm_aa p_a>,   b_sm,a = X_a / Y_a .

The combined scalar is the least-squares solution of X_a = b Y_a over both components,

    b_sm = (X_1 Y_1 + X_2 Y_2) / (Y_1^2 + Y_2^2) ,

i.e. the average of b_sm,1 and b_sm,2 weighted by Y_a^2: a component without PSF anisotropy
(p_a ~ 0, so b_sm,a is noise over nearly zero) gets no weight, and with equal anisotropy along
both it is close to the plain average of docs/method.md 7.

Variants: in the pooled sums over matched shear-sign and rotation variants the shear and the
intrinsic shapes cancel (method="sum"). If the catalogue has PSF-sign variants (psf_sign +1 and
-1), the leakage flips sign with the PSF while shear, shapes and any PSF-independent additive
bias do not; summing over both PSF signs would cancel Y as well, so X and Y are taken from the
PSF-sign difference, X_a = (<chi_a>_+ - <chi_a>_-) / 2 and likewise Y_a
(method="psf_difference"). Without shear-sign variants a simulation's mean shear enters X (the
sum method assumes the sample's mean shear vanishes, as for a large observed sample).

The additive bias at b = 0, 1 and b_sm is reported with the response recomputed for each b (all
five catalogues corrected with that b), and errors are bootstrap standard deviations over fields
in which b_sm is re-estimated in every resample.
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
    CHI,
    PSM_P,
    component,
    error_with_reason,
    reduce_catalogue,
    resampling_weights,
    sums_for,
)
from bsm_ml.calibrate.selection import Selection, select
from bsm_ml.calibrate.shear_bias import (
    bias_from_sums,
    estimate_reasons,
    format_value,
    warn_undefined_errors,
)
from bsm_ml.catalog import CatalogueError, require_columns

__all__ = ["BoostResult", "boost", "boost_from_sums", "boost_in_bins", "bin_rows",
           "bin_reliability", "zero_by_construction", "B_SM_ERR_MAX", "RESPONSE_FLOOR"]


#: A component whose mean P^sm p is below this fraction of the larger one, or below the
#: absolute floor (dimensionless; a round PSF gives ~1e-17 from rounding), is not informative.
RELATIVE_ANISOTROPY_FLOOR = 1e-6
ABSOLUTE_ANISOTROPY_FLOOR = 1e-9

#: b_sm whose bootstrap error exceeds this is reported as undetermined: the sample's PSF
#: anisotropy does not tell b = 0 (no correction) from b = 1 (KSB) apart.
B_SM_ERR_MAX = 1.0

#: c at b_sm on the sample b_sm was fitted to is zero by construction (b_sm nulls it) when
#: every replicate is below this fraction of the uncorrected |c| (rounding: 1e-16 relative).
ZERO_BY_CONSTRUCTION_RTOL = 1e-9

#: A bin whose response R11 or R22 (at b = 1) is below this is marked unreliable: a ratio
#: <chi> / R with R near 0 (or negative: the selection of that bin responds against the shear)
#: is not a shear estimate. Selected galaxies have R ~ 0.3-0.6 in the set-ups of
#: docs/method.md 6; the demo's brightest bin had R22 = -0.24 +- 0.44.
RESPONSE_FLOOR = 0.1

_ZERO = "zero by construction (b_sm is fitted to null it on this sample)"


def boost_from_sums(sums: np.ndarray, classes: pd.DataFrame) -> dict:
    """b_sm,1, b_sm,2 and b_sm from sums ``(..., n_classes, 5, n_bins, 9)``; see module doc.

    Returns arrays ``(..., n_bins)`` keyed b1, b2, b, and ``method``.
    """
    ns = component(sums, mcal="noshear")            # (..., n_classes, n_bins, 9)
    psf = classes["psf_sign"].to_numpy()

    def means(keep):
        s = ns[..., keep, :, :].sum(axis=-3)
        n = component(s, ("n",))
        with np.errstate(invalid="ignore", divide="ignore"):
            return component(s, CHI) / n, component(s, PSM_P) / n

    if (psf > 0).any() and (psf < 0).any():
        method = "psf_difference"
        (x_p, y_p), (x_m, y_m) = means(psf > 0), means(psf < 0)
        x, y = 0.5 * (x_p - x_m), 0.5 * (y_p - y_m)
    else:
        method = "sum"
        x, y = means(np.ones(len(classes), bool))
    # A component without PSF anisotropy (e.g. p2 = 0 up to rounding) carries no information
    # on b: its ratio is 0/0 amplified by rounding, so it is NaN rather than garbage.
    scale = np.abs(y).max(axis=-1, keepdims=True)
    informative = (np.abs(y) > RELATIVE_ANISOTROPY_FLOOR * scale) & \
        (np.abs(y) > ABSOLUTE_ANISOTROPY_FLOOR)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_component = np.where(informative, x / y, np.nan)
        combined = (x * y).sum(-1) / (y**2).sum(-1)
        combined = np.where(informative.any(axis=-1), combined, np.nan)
    return {"b1": per_component[..., 0], "b2": per_component[..., 1], "b": combined,
            "method": method}


def _estimates(sums: np.ndarray, classes: pd.DataFrame, step: float,
               b_scalar: np.ndarray | None = None) -> tuple[dict, str]:
    """Boost, and m, c, c_psf at b = 0, 1, b_sm (and ``b_scalar`` if given), and the response
    R11, R22 at b = 1, per replicate.

    Returns ({name: array (..., n_bins)}, method of the boost).
    """
    bst = boost_from_sums(sums, classes)
    out = {"b_sm": bst["b"], "b_sm_1": bst["b1"], "b_sm_2": bst["b2"]}
    bs = {"b0": 0.0, "b1": 1.0, "bsm": bst["b"]}
    if b_scalar is not None:
        bs["bscalar"] = b_scalar
    for label, b in bs.items():
        est = bias_from_sums(sums, classes, step, b=b)
        for k in ("c1", "c2", "c_psf1", "c_psf2", "m") + (("R11", "R22") if label == "b1"
                                                           else ()):
            out[f"{k}_{label}"] = est[k]
    return out, bst["method"]


@dataclasses.dataclass
class BoostResult:
    """Scalar boost and the additive bias before/after, with bootstrap errors over fields.

    ``c_b0``, ``c_b1``, ``c_bsm`` are [c1, c2] at b = 0, 1, b_sm; ``c_psf_*`` the PSF-induced
    part from PSF-sign variants (NaN without them); ``m_b0``, ``m_bsm`` the multiplicative bias
    (NaN without shear-sign variants); ``n`` selected noshear rows.
    """

    b_sm: float
    b_sm_err: float
    b_sm_1: float
    b_sm_1_err: float
    b_sm_2: float
    b_sm_2_err: float
    c_b0: list
    c_b0_err: list
    c_b1: list
    c_b1_err: list
    c_bsm: list
    c_bsm_err: list
    c_psf_b0: list
    c_psf_b0_err: list
    c_psf_b1: list
    c_psf_b1_err: list
    c_psf_bsm: list
    c_psf_bsm_err: list
    m_b0: float
    m_b0_err: float
    m_bsm: float
    m_bsm_err: float
    method: str
    n: int
    n_fields: int
    n_boot: int
    resampling: str = "fields"
    error_method: str = "bootstrap"
    reasons: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """Plain dict; NaN (JSON null) where undefined, with the reason in ``reasons`` (keys
        like "b_sm_err", "c_bsm[0]"; "b_sm" when b_sm is undetermined)."""
        return dataclasses.asdict(self)

    def _pair(self, key: str, a: int) -> str:
        v, e = getattr(self, key)[a], getattr(self, key + "_err")[a]
        name = f"{key}[{a}]"
        reasons = {name: self.reasons.get(name), name + "_err": self.reasons.get(name + "_err")}
        return format_value(v, e, {k: r for k, r in reasons.items() if r}, name, digits=3)

    def table(self) -> str:
        b_sm = format_value(self.b_sm, self.b_sm_err, self.reasons, "b_sm")
        if "b_sm" in self.reasons and np.isfinite(self.b_sm):
            b_sm += f"  UNDETERMINED ({self.reasons['b_sm']})"
        lines = [f"b_sm = {b_sm}",
                 f"b_sm,1 = {format_value(self.b_sm_1, self.b_sm_1_err, self.reasons, 'b_sm_1')}"
                 f", b_sm,2 = {format_value(self.b_sm_2, self.b_sm_2_err, self.reasons, 'b_sm_2')}",
                 f"({self.method}; n = {self.n}; errors: "
                 f"{describe_errors(self.error_method, self.resampling, self.n_boot, self.n_fields)})"]
        for name, label in (("b0", "0"), ("b1", "1"), ("bsm", "b_sm")):
            for prefix in ("c", "c_psf"):
                key = f"{prefix}_{name}"
                if self.reasons.get(f"{key}[0]") == "no PSF-sign variants":
                    continue
                lines.append(f"{prefix}(b = {label}): c1 = {self._pair(key, 0)}; "
                             f"c2 = {self._pair(key, 1)}")
        for key, label in (("m_b0", "m(b=0)"), ("m_bsm", "m(b_sm)")):
            if np.isfinite(getattr(self, key)):
                lines.append(f"{label} = " + format_value(getattr(self, key),
                                                          getattr(self, key + "_err"),
                                                          self.reasons, key, digits=3))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


def zero_by_construction(replicates: np.ndarray, uncorrected: np.ndarray) -> np.ndarray:
    """True where every replicate (axis 0) of a c at b_sm is rounding noise next to the
    uncorrected c of the same replicates: b_sm was fitted to null it, so it measures nothing."""
    with np.errstate(invalid="ignore"):
        scale = np.nanmax(np.abs(uncorrected), axis=0)
        return (np.isfinite(replicates).all(axis=0)
                & (np.abs(replicates) <= ZERO_BY_CONSTRUCTION_RTOL * scale).all(axis=0)
                & (scale > 0))


def boost(cat, *, selection: Selection | None = None, n_boot: int = 500,
          rng: np.random.Generator, source: str = "catalogue",
          patch_arcsec: float | str | None = "auto", error_method: str = "auto",
          n_patches: int = DEFAULT_N_PATCHES) -> BoostResult:
    """The scalar b_sm of ``cat`` (docs/method.md 7) and c at b = 0, 1, b_sm, with errors.

    ``cat``: a catalogue DataFrame or its ``CatalogueSums`` (e.g. from reduced tables; the
    same numbers: every b here is applied to the sums). ``selection`` as in ``bias``.
    ``patch_arcsec``, ``error_method``, ``n_patches``: the error units and estimator, as in
    ``bsm_ml.calibrate.bias`` (default: a jackknife over patches for one field, else a
    bootstrap over fields). Undefined values and errors are NaN with their reason in
    ``reasons``; b_sm with an error above ``B_SM_ERR_MAX`` is flagged undetermined there, and
    a c at b_sm that is zero by construction is NaN with that reason; each with a warning.
    """
    resampling = resampling_for(cat, patch_arcsec, error_method, n_patches, source)
    sums, _ = sums_for(with_patch_units(cat, resampling.patch_arcsec, source), b=0.0,
                       selection=selection, source=source)
    weights = resampling_weights(resampling.method, sums.n_fields, n_boot, rng)
    est, method = _estimates(sums.resampled(weights=weights), sums.classes, sums.step)
    variant_reasons = estimate_reasons(bias_from_sums(sums.data[None], sums.classes,
                                                      sums.step, b=0.0))
    reasons, out = {}, {}
    for k, v in est.items():
        v = v[:, 0]
        err, why = error_with_reason(v, sums.n_fields, resampling.unit, resampling.method)
        if k.startswith(("c", "m")):
            prefix, label = k.rsplit("_", 1)
            kind = prefix[:-1] if prefix[-1] in "12" else prefix
            name = f"{kind}_{label}" + (f"[{int(prefix[-1]) - 1}]" if kind != "m" else "")
            base = {"c_psf": "c_psf1", "c": "c1", "m": "m"}[kind]
            if base in variant_reasons and not np.isfinite(v[0]):
                reasons[name] = variant_reasons[base]
            elif label == "bsm" and kind != "m" and zero_by_construction(
                    v, est[f"{prefix}_b0"][:, 0]):
                reasons[name] = _ZERO
                v = np.full_like(v, np.nan)
                err = np.nan
        else:
            name = k
        if not np.isfinite(v[0]):
            reasons.setdefault(name, "not finite: no PSF anisotropy to fix it?")
            reasons[name + "_err"] = reasons[name]
        elif why:
            reasons[name + "_err"] = why
        out[k] = (float(v[0]), float(err))
    values = {}
    for k in ("b_sm", "b_sm_1", "b_sm_2", "m_b0", "m_bsm"):
        values[k], values[k + "_err"] = out[k]
    for label in ("b0", "b1", "bsm"):
        for prefix in ("c", "c_psf"):
            key = f"{prefix}_{label}"
            pair = [out[f"{prefix}{a}_{label}"] for a in "12"]
            values[key], values[key + "_err"] = [p[0] for p in pair], [p[1] for p in pair]
    if values["b_sm_err"] > B_SM_ERR_MAX:     # False for an undefined (NaN) error
        reasons["b_sm"] = (f"error {values['b_sm_err']:.3g} > {B_SM_ERR_MAX:g}: the PSF "
                           "anisotropy of this sample does not constrain b_sm")
        warnings.warn(f"{source}: b_sm = {values['b_sm']:.4g} is undetermined "
                      f"({reasons['b_sm']})", UserWarning, stacklevel=2)
    # Only the estimates the result holds (not the R and m at b = 1 used for the bins).
    reasons = {k: r for k, r in reasons.items()
               if k.removesuffix("_err").split("[")[0] in values}
    zero = [k for k, r in reasons.items() if r == _ZERO and not k.endswith("_err")]
    if zero:
        warnings.warn(f"{source}: {', '.join(zero)} {_ZERO}: not a measurement of the residual "
                      "(measure it on other fields)", UserWarning, stacklevel=2)
    if n_boot >= 2 or resampling.method == "jackknife":    # n_boot < 2: no bootstrap errors
        warn_undefined_errors({k: values[k] for k in ("b_sm", "m_b0", "m_bsm")}, reasons,
                              source)
    return BoostResult(**values, method=method, n=int(round(sums.component("n", mcal="noshear").sum())),
                       n_fields=sums.n_fields, n_boot=n_boot, resampling=resampling.label,
                       error_method=resampling.method, reasons=reasons)


def bin_rows(cat: pd.DataFrame, column: str, bins=8, *, selection: Selection = Selection(),
             source: str = "catalogue"):
    """The bin of every row in ``column``: (values, index, edges, selected noshear mask).

    ``bins``: an int gives that many quantile bins of the selected noshear rows' values, the
    outer bins open (sheared rows beyond the noshear range stay in); a sequence gives the edges
    (rows outside [edges[0], edges[-1]) get index -1, as do rows with a non-finite value).
    Raises CatalogueError if a selected row's value is not finite.
    """
    require_columns(cat, (column,), source)
    values = cat[column].to_numpy(dtype=float, na_value=np.nan)
    mask = select(cat, selection)
    if not np.isfinite(values[mask]).all():
        raise CatalogueError(f"{source}: column {column!r} is not finite in "
                             f"{int((~np.isfinite(values[mask])).sum())} selected row(s)")
    noshear = mask & (cat["mcal_type"].to_numpy(dtype=object) == "noshear")
    if np.ndim(bins) == 0:
        n_bins = int(bins)
        if n_bins < 1 or not noshear.any():
            raise ValueError(f"bins of {column!r}: need >= 1 bin and selected noshear rows, "
                             f"got bins={bins}, {int(noshear.sum())} rows")
        edges = np.quantile(values[noshear], np.linspace(0, 1, n_bins + 1))
        index = np.searchsorted(edges[1:-1], values, side="right")
    else:
        edges = np.asarray(bins, float)
        if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
            raise ValueError(f"bins of {column!r}: bin edges must increase, got {bins!r}")
        n_bins = edges.size - 1
        index = np.searchsorted(edges, values, side="right") - 1
        index[(index >= n_bins) | ~np.isfinite(values)] = -1
    return values, np.where(np.isfinite(values), index, -1), edges, noshear


def boost_in_bins(cat: pd.DataFrame, column: str, bins=8, *,
                  selection: Selection = Selection(), n_boot: int = 200,
                  rng: np.random.Generator, source: str = "catalogue",
                  patch_arcsec: float | str | None = "auto", error_method: str = "auto",
                  n_patches: int = DEFAULT_N_PATCHES) -> pd.DataFrame:
    """b_sm, and c at b = 0, 1, b_sm, in bins of ``column`` (docs/method.md 7).

    Parameters
    ----------
    column : catalogue column to bin in (e.g. "mag_w", "r_half_arcsec", "snr").
    bins : int (that many quantile bins of the selected noshear rows' values; the outer bins
        are open, so sheared rows beyond the noshear range stay in) or a sequence of edges
        (rows outside [edges[0], edges[-1]) are left out).
    patch_arcsec, error_method, n_patches : the error units and estimator, as in
        ``bsm_ml.calibrate.bias``.

    Each row is binned on its own value, in every mcal_type, so the response of a bin includes
    migration across bin edges. Returns one row per bin: ``column``, ``bin``, ``lo``, ``hi``,
    ``mean`` (noshear mean of the column), ``n``, ``b_sm``, ``b_sm_1``, ``b_sm_2``,
    ``c1_b0``, ``c2_b0``, ``c1_b1``, ``c2_b1``, ``c1_bsm``, ``c2_bsm`` (the bin's own b_sm),
    ``c1_bscalar``, ``c2_bscalar`` (the scalar b_sm of all binned rows), ``c_psf*`` likewise,
    ``m_b0``, ``m_bsm``, ``R11_b1``, ``R22_b1`` (the response at b = 1), each with an ``_err``
    column, and ``reliable`` / ``unreliable_reason`` (:func:`bin_reliability`). The c columns
    at the bin's own b_sm are NaN where they are zero by construction (b_sm nulls them).
    """
    values, index, edges, noshear = bin_rows(cat, column, bins, selection=selection,
                                             source=source)
    n_bins = edges.size - 1
    resampling = resampling_for(cat, patch_arcsec, error_method, n_patches, source)
    sums = reduce_catalogue(with_patch_units(cat, resampling.patch_arcsec, source), b=0.0,
                            selection=selection, bin_index=index, n_bins=n_bins, source=source)
    resampled = sums.resampled(weights=resampling_weights(resampling.method, sums.n_fields,
                                                          n_boot, rng))
    scalar = boost_from_sums(resampled.sum(axis=-2, keepdims=True), sums.classes)["b"]
    est, _ = _estimates(resampled, sums.classes, sums.step, b_scalar=scalar)

    in_bin = noshear & (index >= 0)
    mean = (np.bincount(index[in_bin], weights=values[in_bin], minlength=n_bins)
            / np.maximum(np.bincount(index[in_bin], minlength=n_bins), 1))
    table = {"column": column, "bin": np.arange(n_bins), "lo": edges[:-1], "hi": edges[1:],
             "mean": mean, "n": sums.total("n").astype(int)}
    for k, v in est.items():
        if k.endswith("_bsm") and not k.startswith("m"):
            # The bin's own b_sm nulls its own c (or c_psf): zero by construction.
            v = np.where(zero_by_construction(v, est[k[:-3] + "b0"]), np.nan, v)
        table[k] = v[0]
        table[k + "_err"] = error_with_reason(v, sums.n_fields,   # NaN where undefined
                                              method=resampling.method)[0]
    table = pd.DataFrame(table)
    table["reliable"], table["unreliable_reason"] = bin_reliability(table)
    return table


def bin_reliability(table: pd.DataFrame) -> tuple[np.ndarray, list]:
    """(reliable, reason) per row of a :func:`boost_in_bins` table: unreliable where R11 or R22
    at b = 1 is below ``RESPONSE_FLOOR`` (or undefined), or b_sm is undetermined (error above
    ``B_SM_ERR_MAX``, or undefined)."""
    reasons = []
    for row in table.itertuples(index=False):
        why = []
        if not (row.R11_b1 >= RESPONSE_FLOOR and row.R22_b1 >= RESPONSE_FLOOR):
            why.append(f"response R11 = {row.R11_b1:.3g}, R22 = {row.R22_b1:.3g} below the "
                       f"floor {RESPONSE_FLOOR:g}")
        if not row.b_sm_err <= B_SM_ERR_MAX:
            why.append(f"b_sm undetermined (error {row.b_sm_err:.3g} > {B_SM_ERR_MAX:g})")
        reasons.append("; ".join(why))
    return np.array([not r for r in reasons]), reasons
