"""Corrected polarisations, the MetaCalibration response and the ensemble shear (docs/method.md 3, 5).

Everything here works on catalogue DataFrames with one row per detection per ``mcal_type``:
noshear rows give the shapes, 1p/1m/2p/2m rows the response; the five catalogues are never
matched. A catalogue is reduced once to sums of the selected rows per (field, variant class,
mcal_type, bin) -- a :class:`CatalogueSums` -- and every estimator (response, shear, m, c, b_sm)
is a ratio of such sums. A bootstrap over fields then only resamples the small sums table.

Estimators (averages are over the selected rows of one catalogue, pooled over exposures):

    chi_corr_a(b) = chi_a - b P^sm_aa p_a                                  (docs/method.md 3)
    R11 = (<chi_corr,1>_1p - <chi_corr,1>_1m) / (2 gamma),  R22 from 2p/2m  (docs/method.md 5)
    R = (R11 + R22) / 2
    gamma_hat_a = <chi_corr,a>_noshear / R      (average first, then divide; never per galaxy)

with gamma the MetaCalibration step (column ``mcal_step``, 0.01 if empty).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pandas as pd

from bsm_ml.calibrate.selection import Selection, require_selected, selection_weight
from bsm_ml.catalog import MCAL_TYPES, CatalogueError, require_columns
from bsm_ml.measure.ksb import correct

__all__ = [
    "DEFAULT_STEP", "QUANTITIES", "CHI_CORR", "CHI", "PSM_P", "TRUE_G", "corrected_chi",
    "mcal_step", "CatalogueSums", "component", "reduce_catalogue", "sums_for",
    "bootstrap_weights", "bootstrap_error", "error_with_reason", "EnsembleShear",
    "jackknife_weights", "jackknife_error", "resampling_weights", "ERROR_METHODS",
    "shear_from_sums", "ShearResponse", "shear_response",
]

#: MetaCalibration step gamma used when the catalogue's ``mcal_step`` column is empty.
DEFAULT_STEP = 0.01

#: Columns the shape part of every estimator reads.
SHAPE_COLUMNS = ("exposure_id", "field_id", "mcal_type", "chi1", "chi2", "psm11", "psm22",
                 "p1", "p2", "mcal_step")

#: The quantities summed per cell of a :class:`CatalogueSums` table, in the order of its last
#: axis: ``n`` (rows, each weighted by its selection weight), ``chi_corr1/2`` (the corrected
#: polarisation at the reduction's b), ``chi1/2`` (uncorrected), ``psm_p1/2`` (P^sm_aa p_a) and
#: ``true_g1/2`` (the true shear, 0 if absent). Read them by name with :func:`component`.
QUANTITIES = ("n", "chi_corr1", "chi_corr2", "chi1", "chi2", "psm_p1", "psm_p2", "true_g1",
              "true_g2")
#: Component pairs, for ``component(sums, CHI_CORR)`` etc. (last axis: a = 1, 2).
CHI_CORR = ("chi_corr1", "chi_corr2")
CHI = ("chi1", "chi2")
PSM_P = ("psm_p1", "psm_p2")
TRUE_G = ("true_g1", "true_g2")

_QUANTITY_INDEX = {q: i for i, q in enumerate(QUANTITIES)}
_N, _E1, _E2, _CHI1, _CHI2, _S1, _S2, _G1, _G2 = range(len(QUANTITIES))
_TYPE_INDEX = {t: i for i, t in enumerate(MCAL_TYPES)}
_NS, _1P, _1M, _2P, _2M = (_TYPE_INDEX[t] for t in ("noshear", "1p", "1m", "2p", "2m"))


def component(sums: np.ndarray, name: str | tuple | None = None, mcal: str | None = None
              ) -> np.ndarray:
    """Named quantities of a sums array (its last axes ``(..., 5, n_bins, 9)``).

    ``sums`` is :attr:`CatalogueSums.data`, a :meth:`CatalogueSums.resampled` array, or any
    array reduced from them whose last axis is :data:`QUANTITIES` (then without ``mcal``).

    Parameters
    ----------
    name : one of :data:`QUANTITIES` (the quantity axis is dropped), a tuple of them (stacked
        on the last axis, e.g. :data:`CHI_CORR`), or None (all nine).
    mcal : None keeps the mcal_type axis (order of ``bsm_ml.catalog.MCAL_TYPES``); a type
        ("noshear", "1p", ...) selects it. With ``name=None`` this works on any array laid out
        ``(..., 5, n_bins, k)``, e.g. differences or means of sums.

    >>> component(sums.data, "n", mcal="noshear")        # doctest: +SKIP
    (n_fields, n_classes, n_bins) selected noshear rows
    """
    if mcal is not None:
        if mcal not in _TYPE_INDEX:
            raise ValueError(f"unknown mcal_type {mcal!r}; known {list(MCAL_TYPES)}")
        sums = sums[..., _TYPE_INDEX[mcal], :, :]
    if name is None:
        return sums
    names = (name,) if isinstance(name, str) else tuple(name)
    unknown = [q for q in names if q not in _QUANTITY_INDEX]
    if unknown:
        raise ValueError(f"unknown sums quantity {unknown[0]!r}; known {list(QUANTITIES)}")
    if isinstance(name, str):
        return sums[..., _QUANTITY_INDEX[name]]
    return sums[..., [_QUANTITY_INDEX[q] for q in names]]


def _column(cat, name) -> np.ndarray:
    return cat[name].to_numpy(dtype=float, na_value=np.nan)


def corrected_chi(cat: pd.DataFrame, b=None) -> tuple[np.ndarray, np.ndarray]:
    """Anisotropy-corrected polarisations chi_corr_a = chi_a - b P^sm_aa p_a (docs/method.md 3).

    Parameters
    ----------
    cat : DataFrame with chi1, chi2, psm11, psm22 (pixel^-2), p1, p2 (pixel^2).
    b : None, float or array of len(cat)
        The boost. None returns the catalogue's stored ``chi_corr1``, ``chi_corr2`` (corrected
        inside MetaDetection with the ``b_sm`` column, e.g. by a learned model); a float or a
        per-row array recomputes the correction (``bsm_ml.measure.correct``, the formula
        MetaDetection applies). Only the diagonal of P^sm is used.
    """
    if b is None:
        require_columns(cat, ("chi_corr1", "chi_corr2"))
        return _column(cat, "chi_corr1"), _column(cat, "chi_corr2")
    require_columns(cat, ("chi1", "chi2", "psm11", "psm22", "p1", "p2"))
    b = np.asarray(b, dtype=float)
    if b.ndim and b.shape != (len(cat),):
        raise ValueError(f"corrected_chi: b must be a scalar or have one value per row "
                         f"({len(cat)}), got shape {b.shape}")
    return correct(*(_column(cat, c) for c in ("chi1", "chi2", "psm11", "psm22", "p1", "p2")), b)


def mcal_step(cat: pd.DataFrame, source: str = "catalogue") -> float:
    """The MetaCalibration step gamma of the catalogue (``mcal_step``; 0.01 if all empty).

    All sheared rows must share one step: the response formula divides pooled means by it.
    """
    require_columns(cat, ("mcal_type", "mcal_step"), source)
    sheared = cat["mcal_type"].to_numpy(dtype=object) != "noshear"
    steps = _column(cat, "mcal_step")[sheared]
    steps = np.unique(steps[np.isfinite(steps)])
    if steps.size == 0:
        return DEFAULT_STEP
    if steps.size > 1:
        raise CatalogueError(f"{source}: column 'mcal_step' has several values "
                             f"{steps.tolist()}; reduce catalogues with one step at a time")
    if steps[0] <= 0:
        raise CatalogueError(f"{source}: column 'mcal_step' must be positive, got {steps[0]}")
    return float(steps[0])


@dataclasses.dataclass
class CatalogueSums:
    """Sums of the selected rows per (field, variant class, mcal_type, bin).

    Attributes
    ----------
    data : array (n_fields, n_classes, 5, n_bins, 9)
        Per cell, each row weighted by its selection weight (1 for sharp cuts), the sums of
        :data:`QUANTITIES`: n (rows), chi_corr1, chi_corr2 (at the reduction's b), chi1, chi2
        (uncorrected), psm_p1, psm_p2 (P^sm_aa p_a), true_g1, true_g2 (0 if absent). Since
        chi_corr(b) = chi - b P^sm p, chi - b psm_p gives the sums for any scalar b. The
        mcal_type axis is in the order of ``bsm_ml.catalog.MCAL_TYPES``. Read it by name
        (:meth:`component`, :meth:`total`, :meth:`mean`), not by axis number.
    fields : array of str
        Field ids, the bootstrap units (``exposure_id`` where ``field_id`` is empty).
    classes : DataFrame
        One row per variant class: ``g1_sign``, ``g2_sign`` (sign of the true shear, 0 if none
        or unknown) and ``psf_sign`` (+1/-1, 0 if unknown).
    step : float
        MetaCalibration step.
    n_exposures : int
    selection : the cut the rows were selected with (None if not known).
    boost : what the chi_corr sums hold: "stored" (the catalogue's chi_corr columns), a float
        b, or "per-row".
    """

    data: np.ndarray
    fields: np.ndarray
    classes: pd.DataFrame
    step: float
    n_exposures: int
    selection: Selection | None = None
    boost: float | str = "stored"

    @property
    def n_fields(self) -> int:
        return len(self.fields)

    @property
    def n_bins(self) -> int:
        return self.data.shape[-2]

    def component(self, name: str | tuple | None = None, mcal: str | None = None) -> np.ndarray:
        """Per (field, class[, mcal_type], bin) sums of ``name`` (see :func:`component`)."""
        return component(self.data, name, mcal)

    def total(self, name: str | tuple, mcal: str = "noshear") -> np.ndarray:
        """Sum of ``name`` over every field and variant class: array (n_bins[, k])."""
        return self.component(name, mcal).sum(axis=(0, 1))

    def mean(self, name: str | tuple, mcal: str = "noshear") -> np.ndarray:
        """Selection-weighted mean of ``name`` over the rows of ``mcal``: array (n_bins[, k]).

        >>> sums.mean("chi_corr1", mcal="1p")        # doctest: +SKIP
        """
        n = self.total("n", mcal)
        total = self.total(name, mcal)
        with np.errstate(invalid="ignore", divide="ignore"):
            return total / (n if isinstance(name, str) else n[..., None])

    def resampled(self, n_boot: int = 0, rng: np.random.Generator | None = None, *,
                  weights: np.ndarray | None = None) -> np.ndarray:
        """Sums over fields: index 0 the full sample, 1..n_boot bootstrap resamples of fields.

        Returns an array (1 + n_boot, n_classes, 5, n_bins, 9), read by name with
        :func:`component`; errors follow with :func:`bootstrap_error`. Fields are drawn with
        replacement (multinomial counts), so matched variants of a field stay together.
        ``weights`` (from :func:`bootstrap_weights`) replaces the draw, so that catalogues of
        the same fields (e.g. the points of a scan made from the same galaxies and noise) are
        resampled identically and their differences get paired errors.
        """
        if weights is None:
            weights = bootstrap_weights(self.n_fields, n_boot, rng)
        if weights.shape[1] != self.n_fields:
            raise ValueError(f"bootstrap weights for {weights.shape[1]} fields, the sums have "
                             f"{self.n_fields}")
        return np.tensordot(weights, self.data, axes=(1, 0))


def bootstrap_weights(n_fields: int, n_boot: int, rng: np.random.Generator | None) -> np.ndarray:
    """(1 + n_boot, n_fields) field counts: row 0 all ones (the estimate), then multinomial
    resamples with replacement."""
    weights = np.ones((1, n_fields))
    if n_boot > 0:
        if rng is None:
            raise ValueError("n_boot > 0 needs an explicit numpy Generator (rng)")
        weights = np.vstack([weights, rng.multinomial(n_fields, np.full(n_fields, 1.0 / n_fields),
                                                      size=n_boot)])
    return weights


def _without_rounding_residue(g1: np.ndarray, g2: np.ndarray,
                              rtol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """True shear components with rounding residues set to 0.

    A field sheared along 45 degrees has g1 = |g| cos(90 deg) = 6e-19, not 0; its sign would put
    the field into a +/- class of component 1, where its chi_1 adds noise but no signal to m_1.
    """
    g = np.hypot(g1, g2)
    return np.where(np.abs(g1) > rtol * g, g1, 0.0), np.where(np.abs(g2) > rtol * g, g2, 0.0)


def reduce_catalogue(cat: pd.DataFrame, *, b=None, selection: Selection = Selection(),
                     bin_index: np.ndarray | None = None, n_bins: int = 1,
                     source: str = "catalogue", require: bool = True) -> CatalogueSums:
    """Select (each mcal_type on its own rows) and reduce ``cat`` to a :class:`CatalogueSums`.

    Parameters
    ----------
    cat : catalogue DataFrame (``bsm_ml.catalog`` schema; the truth columns are optional).
    b : None, float or per-row array; the boost of the chi_corr sums (see :func:`corrected_chi`).
    selection : the cut, applied row by row.
    bin_index : optional int array of len(cat), the bin of each row (-1: in no bin).
    n_bins : number of bins.
    require : raise CatalogueError if the selection keeps no row of some mcal_type. False for
        a part of a catalogue (one field of many), whose sums are stacked with the others'
        (``bsm_ml.calibrate.reduced``): a field without selected rows then has no sums, as in
        the reduction of the whole catalogue.
    """
    require_columns(cat, SHAPE_COLUMNS + selection.columns + (() if b is not None else
                                                              ("chi_corr1", "chi_corr2")), source)
    step = mcal_step(cat, source)
    weight = selection_weight(cat, selection)
    mask = weight > 0
    if bin_index is not None:
        bin_index = np.asarray(bin_index)
        mask &= bin_index >= 0
    if require:
        require_selected(cat, mask, selection, source)
    if b is not None and np.ndim(b):
        b = np.asarray(b, dtype=float)[mask]
    sub = cat[mask]
    e1, e2 = corrected_chi(sub, b)
    quantities = {name: _column(sub, name) for name in ("chi1", "chi2", "psm11", "psm22",
                                                         "p1", "p2")}
    quantities.update(chi_corr1=e1, chi_corr2=e2)
    for name, values in quantities.items():
        bad = ~np.isfinite(values)
        if bad.any():
            raise CatalogueError(f"{source}: column {name!r} is not finite in {int(bad.sum())} "
                                 f"selected row(s) (flag them)")

    g1 = _column(sub, "true_g1") if "true_g1" in sub else np.zeros(len(sub))
    g2 = _column(sub, "true_g2") if "true_g2" in sub else np.zeros(len(sub))
    g1, g2 = _without_rounding_residue(np.nan_to_num(g1), np.nan_to_num(g2))
    psf_sign = (np.nan_to_num(_column(sub, "psf_sign")) if "psf_sign" in sub
                else np.zeros(len(sub)))

    exposure_code, exposures = pd.factorize(sub["exposure_id"])
    field = sub["field_id"].astype("string")
    field = field.mask(field.isna() | (field == ""), sub["exposure_id"].astype("string"))
    field_code, fields = pd.factorize(field, sort=True)
    label = (np.sign(g1) + 1) * 9 + (np.sign(g2) + 1) * 3 + (np.sign(psf_sign) + 1)
    class_code, labels = pd.factorize(label.astype(int), sort=True)
    classes = np.stack([labels // 9 - 1, labels // 3 % 3 - 1, labels % 3 - 1], axis=1)
    type_code, types = pd.factorize(sub["mcal_type"])
    type_code = np.array([_TYPE_INDEX[t] for t in types], dtype=int)[type_code]
    bin_code = np.zeros(len(sub), int) if bin_index is None else bin_index[mask]

    shape = (len(fields), len(classes), len(MCAL_TYPES), n_bins)
    cell = np.ravel_multi_index((field_code, class_code, type_code, bin_code), shape)
    row_weight = weight[mask]
    columns = [row_weight * q for q in (np.ones(len(sub)), e1, e2, quantities["chi1"], quantities["chi2"],
                               quantities["psm11"] * quantities["p1"],
                               quantities["psm22"] * quantities["p2"], g1, g2)]
    size = int(np.prod(shape))
    data = np.stack([np.bincount(cell, weights=c, minlength=size) for c in columns], axis=-1)
    return CatalogueSums(
        data=data.reshape(shape + (len(QUANTITIES),)), fields=np.asarray(fields, dtype=object),
        step=step,
        classes=pd.DataFrame(classes, columns=["g1_sign", "g2_sign", "psf_sign"]),
        n_exposures=len(exposures), selection=selection,
        boost="stored" if b is None else ("per-row" if np.ndim(b) else float(b)))


def sums_for(data, *, b=None, selection: Selection | None = None,
             source: str = "catalogue") -> tuple[CatalogueSums, float | None]:
    """The sums of ``data`` and the boost still to apply to them: (sums, b for the estimators).

    ``data`` is a catalogue DataFrame (reduced here with ``selection``, default
    ``Selection()``) or a :class:`CatalogueSums` already reduced (e.g. read from reduced
    tables, ``bsm_ml.calibrate.reduced``; ``selection`` must then be None or the one it was
    made with). A scalar ``b`` is applied to the sums, chi_corr = chi - b psm_p (exact: the
    correction is linear in b), so a catalogue and its reduced table give identical numbers;
    None keeps the chi_corr sums; a per-row array (catalogues only) enters the reduction.
    """
    if isinstance(data, CatalogueSums):
        if selection is not None and data.selection is not None and selection != data.selection:
            raise ValueError(f"{source}: reduced with the selection {data.selection.to_dict()}, "
                             f"not {selection.to_dict()}; reduce the catalogue again")
        if b is not None and np.ndim(b):
            raise ValueError(f"{source}: a per-row boost needs the catalogue, not its reduced "
                             "sums")
        return data, None if b is None else float(b)
    selection = Selection() if selection is None else selection
    if b is None or np.ndim(b):
        return reduce_catalogue(data, b=b, selection=selection, source=source), None
    return reduce_catalogue(data, b=0.0, selection=selection, source=source), float(b)


@dataclasses.dataclass
class EnsembleShear:
    """Pooled means, response and shear of a sums table (arrays with the table's leading axes).

    mean : (..., 5, n_bins, 2) <chi_corr_a> per mcal_type; R11, R22, R : (..., n_bins);
    gamma : (..., n_bins, 2) gamma_hat_a = <chi_corr_a>_noshear / R; g_true : (..., n_bins, 2)
    row-weighted mean true shear of the noshear rows; n : (..., n_bins) noshear rows.
    """

    mean: np.ndarray
    R11: np.ndarray
    R22: np.ndarray
    R: np.ndarray
    gamma: np.ndarray
    g_true: np.ndarray
    n: np.ndarray

    def mean_of(self, mcal: str) -> np.ndarray:
        """<chi_corr_a> of one mcal_type ("noshear", "1p", ...): array (..., n_bins, 2)."""
        if mcal not in _TYPE_INDEX:
            raise ValueError(f"unknown mcal_type {mcal!r}; known {list(MCAL_TYPES)}")
        return self.mean[..., _TYPE_INDEX[mcal], :, :]


def shear_from_sums(sums: np.ndarray, step: float, b=None) -> EnsembleShear:
    """Response and shear from pooled sums ``(..., 5, n_bins, 9)`` (docs/method.md 5).

    ``b=None`` uses E (chi_corr at the reduction's b); otherwise chi_corr = CHI - b S with b a
    scalar or an array broadcastable to ``(..., n_bins)``. Average first, then divide.
    """
    n = sums[..., _N]
    if b is None:
        num = sums[..., _E1:_E2 + 1]
    else:
        b = np.broadcast_to(np.asarray(b, float), sums.shape[:-3] + sums.shape[-2:-1])
        num = sums[..., _CHI1:_CHI2 + 1] - b[..., None, :, None] * sums[..., _S1:_S2 + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = num / n[..., None]
        R11 = (mean[..., _1P, :, 0] - mean[..., _1M, :, 0]) / (2 * step)
        R22 = (mean[..., _2P, :, 1] - mean[..., _2M, :, 1]) / (2 * step)
        R = 0.5 * (R11 + R22)
        gamma = mean[..., _NS, :, :] / R[..., None]
        g_true = sums[..., _NS, :, _G1:_G2 + 1] / n[..., _NS, :, None]
    return EnsembleShear(mean=mean, R11=R11, R22=R22, R=R, gamma=gamma, g_true=g_true,
                         n=n[..., _NS, :])


#: Replicates in which an estimate is undefined (e.g. a resample of few fields that holds no
#: field sheared along one component) are left out of its bootstrap error, as long as at least
#: this fraction of the replicates define it.
MIN_DEFINED_REPLICATES = 0.9


def bootstrap_error(x: np.ndarray) -> np.ndarray:
    """Bootstrap error over the replicate axis 0 (replicate 0 is the estimate; NaN with fewer
    than two resamples or when fewer than ``MIN_DEFINED_REPLICATES`` of them define it).

    Half the 16-84 percentile range of the replicates: the standard deviation for a Gaussian
    distribution, but not dominated by the rare resample of a few fields whose response is
    near zero (which makes the plain standard deviation of a ratio estimator meaningless).
    """
    if len(x) <= 2:
        return np.full(x.shape[1:], np.nan)
    rep = x[1:]
    defined = np.isfinite(rep).mean(axis=0)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns give NaN, as wanted
        lo, hi = np.nanpercentile(rep, [15.865, 84.135], axis=0)
    std = 0.5 * (hi - lo)
    return np.where(defined >= MIN_DEFINED_REPLICATES, std, np.nan)


def jackknife_weights(n_units: int) -> np.ndarray:
    """(1 + n_units, n_units) unit counts of the delete-one jackknife: row 0 all ones (the
    estimate), row i + 1 every unit but unit i (docs/method.md 6.9)."""
    return np.vstack([np.ones((1, n_units)), 1.0 - np.eye(n_units)])


def jackknife_error(x: np.ndarray) -> np.ndarray:
    """Delete-one jackknife error over the replicate axis 0 (replicate 0 is the estimate, then
    one replicate per left-out unit, from :func:`jackknife_weights`):

        sigma^2 = (n - 1) / n sum_i (x_(i) - mean_i x_(i))^2

    over the n replicates that define the estimate; NaN with fewer than two, or when fewer than
    ``MIN_DEFINED_REPLICATES`` of them define it."""
    rep = np.asarray(x, dtype=float)[1:]
    finite = np.isfinite(rep)
    n = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(finite, rep, 0.0).sum(axis=0) / n
        var = (n - 1) / n * (np.where(finite, rep - mean, 0.0) ** 2).sum(axis=0)
    ok = (n >= 2) & (n >= MIN_DEFINED_REPLICATES * max(len(rep), 1))
    return np.where(ok, np.sqrt(var), np.nan)


#: Error estimators over resampling units: the bootstrap (random draws with replacement) or
#: the delete-one jackknife (docs/method.md 6.9).
ERROR_METHODS = ("bootstrap", "jackknife")


def resampling_weights(method: str, n_units: int, n_boot: int,
                       rng: np.random.Generator | None) -> np.ndarray:
    """Unit counts (1 + replicates, n_units) of ``method``: :func:`bootstrap_weights` with
    ``n_boot`` resamples, or :func:`jackknife_weights` (``n_boot`` and ``rng`` unused)."""
    if method == "jackknife":
        return jackknife_weights(n_units)
    if method == "bootstrap":
        return bootstrap_weights(n_units, n_boot, rng)
    raise ValueError(f"error method must be one of {list(ERROR_METHODS)}, got {method!r}")


def error_with_reason(x: np.ndarray, n_units: int, unit: str = "field",
                      method: str = "bootstrap"):
    """The error of replicates ``x`` (axis 0; replicate 0 the estimate) and, where it is
    undefined (NaN), why: returns (error, reason), reason an object array of str ('' where
    the error is defined); a float and a str for replicates of a scalar. ``method``: how the
    replicates were made (:func:`resampling_weights`): :func:`bootstrap_error` or
    :func:`jackknife_error`.

    Undefined: the estimate itself is (reason "estimate undefined"); fewer than 2 resampling
    units ("one field": every resample is the sample, so the spread of the replicates, 0, is
    no error); fewer than 2 resamples; or fewer than ``MIN_DEFINED_REPLICATES`` of the
    resamples define the estimate (few fields, e.g. no field sheared along a component).
    """
    x = np.asarray(x, dtype=float)
    err = np.array(jackknife_error(x) if method == "jackknife" else bootstrap_error(x),
                   dtype=float)
    reason = np.full(err.shape, "", dtype=object)
    with np.errstate(invalid="ignore"):
        defined = np.isfinite(x[1:]).mean(axis=0) if len(x) > 1 else np.zeros(err.shape)
    if n_units < 2:
        err[...] = np.nan
        reason[...] = f"one {unit}"
    elif len(x) <= 2:
        reason[...] = "fewer than 2 bootstrap resamples"
    else:
        pct = np.round(100 * (1 - defined)).astype(int)
        for i in np.ndindex(err.shape):
            if not np.isfinite(err[i]):
                what = "jackknife replicates" if method == "jackknife" else "bootstrap resamples"
                reason[i] = (f"undefined in {pct[i]}% of the {what} of {n_units} "
                             f"{unit}s (at most {100 - 100 * MIN_DEFINED_REPLICATES:.0f}% "
                             f"allowed)")
    reason[~np.isfinite(x[0])] = "estimate undefined"
    if err.ndim == 0:
        return float(err), str(reason[()])
    return err, reason


@dataclasses.dataclass
class ShearResponse:
    """Response and ensemble shear of a catalogue, with bootstrap errors over fields."""

    R11: float
    R11_err: float
    R22: float
    R22_err: float
    R: float
    R_err: float
    gamma1: float
    gamma1_err: float
    gamma2: float
    gamma2_err: float
    N: int
    n_fields: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def shear_response(cat: pd.DataFrame, *, b=None, selection: Selection = Selection(),
                   n_boot: int = 200, rng: np.random.Generator) -> ShearResponse:
    """R11, R22, R and gamma_hat = <chi_corr>_noshear / R of the whole catalogue (docs/method.md 5).

    All exposures are pooled (ratio of sums); errors are bootstrap standard deviations over
    fields (``n_boot`` resamples drawn from ``rng``).
    """
    sums = reduce_catalogue(cat, b=b, selection=selection)
    pooled = sums.resampled(n_boot, rng).sum(axis=1)     # over variant classes
    est = shear_from_sums(pooled, sums.step)
    vals = {"R11": est.R11[:, 0], "R22": est.R22[:, 0], "R": est.R[:, 0],
            "gamma1": est.gamma[:, 0, 0], "gamma2": est.gamma[:, 0, 1]}
    out = {}
    for k, v in vals.items():
        out[k], out[k + "_err"] = float(v[0]), float(bootstrap_error(v))
    return ShearResponse(**out, N=int(round(est.n[0, 0])), n_fields=sums.n_fields)
