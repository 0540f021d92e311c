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

import numpy as np
import pandas as pd

from bsm_ml.calibrate.bias import bias_from_sums
from bsm_ml.calibrate.response import (
    CHI,
    PSM_P,
    bootstrap_error,
    component,
    reduce_catalogue,
    sums_for,
)
from bsm_ml.calibrate.selection import Selection, select
from bsm_ml.catalog import CatalogueError, require_columns

__all__ = ["BoostResult", "boost", "boost_from_sums", "boost_in_bins", "bin_rows"]


#: A component whose mean P^sm p is below this fraction of the larger one, or below the
#: absolute floor (dimensionless; a round PSF gives ~1e-17 from rounding), is not informative.
RELATIVE_ANISOTROPY_FLOOR = 1e-6
ABSOLUTE_ANISOTROPY_FLOOR = 1e-9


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
    """Boost, and m, c, c_psf at b = 0, 1, b_sm (and ``b_scalar`` if given), per replicate.

    Returns ({name: array (..., n_bins)}, method of the boost).
    """
    bst = boost_from_sums(sums, classes)
    out = {"b_sm": bst["b"], "b_sm_1": bst["b1"], "b_sm_2": bst["b2"]}
    bs = {"b0": 0.0, "b1": 1.0, "bsm": bst["b"]}
    if b_scalar is not None:
        bs["bscalar"] = b_scalar
    for label, b in bs.items():
        est = bias_from_sums(sums, classes, step, b=b)
        for k in ("c1", "c2", "c_psf1", "c_psf2", "m"):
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

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def table(self) -> str:
        lines = [f"b_sm = {self.b_sm:.4f} +- {self.b_sm_err:.4f}  (b_sm,1 = {self.b_sm_1:.4f} +- "
                 f"{self.b_sm_1_err:.4f}, b_sm,2 = {self.b_sm_2:.4f} +- {self.b_sm_2_err:.4f}; "
                 f"{self.method}; n = {self.n}, {self.n_fields} fields)",
                 f"{'b':>6s} {'c1':>11s} {'err':>9s} {'c2':>11s} {'err':>9s}"]
        for name, label in (("b0", "0"), ("b1", "1"), ("bsm", "b_sm")):
            for prefix in ("c", "c_psf"):
                v, e = getattr(self, f"{prefix}_{name}"), getattr(self, f"{prefix}_{name}_err")
                if np.isfinite(v).all():
                    tag = label if prefix == "c" else f"{label} psf"
                    lines.append(f"{tag:>10s} {v[0]:11.3e} {e[0]:9.2e} {v[1]:11.3e} "
                                 f"{e[1]:9.2e}")
        if np.isfinite(self.m_b0):
            lines.append(f"m(b=0) = {self.m_b0:.3e} +- {self.m_b0_err:.1e}, "
                         f"m(b_sm) = {self.m_bsm:.3e} +- {self.m_bsm_err:.1e}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


def boost(cat, *, selection: Selection | None = None, n_boot: int = 500,
          rng: np.random.Generator, source: str = "catalogue") -> BoostResult:
    """The scalar b_sm of ``cat`` (docs/method.md 7) and c at b = 0, 1, b_sm, with errors.

    ``cat``: a catalogue DataFrame or its ``CatalogueSums`` (e.g. from reduced tables; the
    same numbers: every b here is applied to the sums). ``selection`` as in ``bias``.
    """
    sums, _ = sums_for(cat, b=0.0, selection=selection, source=source)
    est, method = _estimates(sums.resampled(n_boot, rng), sums.classes, sums.step)
    val = {k: (float(v[0, 0]), float(bootstrap_error(v[:, 0]))) for k, v in est.items()}
    out = {}
    for k in ("b_sm", "b_sm_1", "b_sm_2", "m_b0", "m_bsm"):
        out[k], out[k + "_err"] = val[k]
    for label in ("b0", "b1", "bsm"):
        for prefix in ("c", "c_psf"):
            key = f"{prefix}_{label}"
            pair = [val[f"{prefix}{a}_{label}"] for a in "12"]
            out[key], out[key + "_err"] = [p[0] for p in pair], [p[1] for p in pair]
    return BoostResult(**out, method=method, n=int(round(sums.component("n", mcal="noshear").sum())),
                       n_fields=sums.n_fields, n_boot=n_boot)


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
                  rng: np.random.Generator, source: str = "catalogue") -> pd.DataFrame:
    """b_sm, and c at b = 0, 1, b_sm, in bins of ``column`` (docs/method.md 7).

    Parameters
    ----------
    column : catalogue column to bin in (e.g. "mag_w", "r_half_arcsec", "snr").
    bins : int (that many quantile bins of the selected noshear rows' values; the outer bins
        are open, so sheared rows beyond the noshear range stay in) or a sequence of edges
        (rows outside [edges[0], edges[-1]) are left out).

    Each row is binned on its own value, in every mcal_type, so the response of a bin includes
    migration across bin edges. Returns one row per bin: ``column``, ``bin``, ``lo``, ``hi``,
    ``mean`` (noshear mean of the column), ``n``, ``b_sm``, ``b_sm_1``, ``b_sm_2``,
    ``c1_b0``, ``c2_b0``, ``c1_b1``, ``c2_b1``, ``c1_bsm``, ``c2_bsm`` (the bin's own b_sm),
    ``c1_bscalar``, ``c2_bscalar`` (the scalar b_sm of all binned rows), ``c_psf*`` likewise,
    ``m_b0``, ``m_bsm``, each with an ``_err`` column.
    """
    values, index, edges, noshear = bin_rows(cat, column, bins, selection=selection,
                                             source=source)
    n_bins = edges.size - 1
    sums = reduce_catalogue(cat, b=0.0, selection=selection, bin_index=index, n_bins=n_bins,
                            source=source)
    resampled = sums.resampled(n_boot, rng)
    scalar = boost_from_sums(resampled.sum(axis=-2, keepdims=True), sums.classes)["b"]
    est, _ = _estimates(resampled, sums.classes, sums.step, b_scalar=scalar)

    in_bin = noshear & (index >= 0)
    mean = (np.bincount(index[in_bin], weights=values[in_bin], minlength=n_bins)
            / np.maximum(np.bincount(index[in_bin], minlength=n_bins), 1))
    table = {"column": column, "bin": np.arange(n_bins), "lo": edges[:-1], "hi": edges[1:],
             "mean": mean, "n": sums.total("n").astype(int)}
    for k, v in est.items():
        table[k] = v[0]
        table[k + "_err"] = bootstrap_error(v)
    return pd.DataFrame(table)
