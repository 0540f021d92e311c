"""Per-galaxy PSF truth for simulation-trained models, from the PSF-sign variants (docs/method.md 6, 8).

A simulation-trained model may learn how b depends on the galaxy's own chi_par, because it
knows, galaxy by galaxy, which part of the polarisation the PSF anisotropy caused (docs/method.md 8).
The ``psf_sign`` variants provide that: the same galaxies with the same pixel noise, drawn with
the PSF ellipticity +eps and -eps. For a detection seen in both, with chi(+) and chi(-),

    chi(+/-eps) = chi_round +/- A eps + O(eps^2)        (A: the galaxy's linear PSF response)
    chi_round  ~= (chi(+) + chi(-)) / 2                  (to O(eps^2))

so chi - chi_round = +/-(chi(+) - chi(-)) / 2 is the PSF-induced polarisation of each row, free
of intrinsic shape, shear and (to first order) pixel noise. The O(eps^2) term is even in eps and
isotropic on average; it is the same approximation the PSF-sign estimator of c_psf makes
(bsm_ml.calibrate.shear_bias), so a model trained on this truth nulls exactly what c_psf measures.

Detections are matched between the two variants by position only (MetaDetection never matches
across the five MetaCalibration catalogues; this matches one catalogue type across two
simulated images of the same scene), mutually nearest within ``match_radius_pix``. Unmatched
rows get NaN truth, which the models drop from training.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from ..catalog import CatalogueError, require_columns

__all__ = ["psf_sign_truth", "variant_groups"]

#: Columns that identify the variant of a field apart from its PSF sign.
_VARIANT_KEYS = ("field_id", "true_g1", "true_g2", "rotated")


def _mutual_nearest(xy_a: np.ndarray, xy_b: np.ndarray, radius: float):
    """Index pairs (i in a, j in b) that are each other's nearest neighbour within radius."""
    if len(xy_a) == 0 or len(xy_b) == 0:
        return np.empty(0, int), np.empty(0, int)
    d_ab, j = cKDTree(xy_b).query(xy_a, distance_upper_bound=radius)
    _, i_back = cKDTree(xy_a).query(xy_b, distance_upper_bound=radius)
    i = np.arange(len(xy_a))
    ok = np.isfinite(d_ab)
    ok[ok] &= i_back[j[ok]] == i[ok]
    return i[ok], j[ok]


def variant_groups(keys: list) -> dict:
    """Rows grouped by equal values of every Series in ``keys``: {label: row indices}.

    A missing value (NaN, None, pd.NA: e.g. ``true_psf_e1`` of an exposure without the PSF_E1
    header key) is a value of its own, equal to itself, so such rows are grouped rather than
    dropped or failing (pandas 3 keeps NA through ``astype(str)``). Labels join the values
    with "|" ("nan" for a missing one), for messages.
    """
    codes = np.stack([pd.factorize(k, use_na_sentinel=False)[0] for k in keys], axis=1)
    unique, first, inverse = np.unique(codes, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    bounds = np.cumsum(np.bincount(inverse, minlength=len(unique)))[:-1]
    out = {}
    for row, idx in zip(first, np.split(order, bounds)):
        label = "|".join("nan" if pd.isna(k.iloc[row]) else str(k.iloc[row]) for k in keys)
        out[label] = idx
    return out


def psf_sign_truth(cat: pd.DataFrame, *, mcal_type: str = "noshear",
                   match_radius_pix: float = 1.0) -> pd.DataFrame:
    """The ``mcal_type`` rows of a simulated catalogue with the truth columns ``chi_round1``,
    ``chi_round2`` estimated from the PSF-sign variants (module docstring).

    Parameters
    ----------
    cat : catalogue DataFrame with the simulation columns ``psf_sign``, ``field_id``,
        ``true_g1``, ``true_g2``, ``rotated`` and both PSF signs present.
    mcal_type : the catalogue type to annotate (models train on ``noshear``).
    match_radius_pix : largest position difference (pixels) of a matched pair.

    Returns
    -------
    DataFrame: those rows, a copy, with ``chi_round1``, ``chi_round2`` (NaN where the detection
    has no counterpart) and ``psf_pair`` (True where it has one).
    """
    require_columns(cat, ("mcal_type", "exposure_id", "x", "y", "chi1", "chi2", "psf_sign")
                    + _VARIANT_KEYS, "catalogue (PSF-sign truth)")
    if not match_radius_pix > 0:
        raise ValueError(f"match_radius_pix must be positive, got {match_radius_pix}")
    rows = cat[cat["mcal_type"] == mcal_type].reset_index(drop=True)
    sign = rows["psf_sign"].to_numpy(dtype=float, na_value=np.nan)
    if not ((sign == 1).any() and (sign == -1).any()):
        raise CatalogueError("catalogue (PSF-sign truth): needs psf_sign = +1 and -1 variants "
                             "(simulate with variants including psf_sign)")
    chi = rows[["chi1", "chi2"]].to_numpy(float)
    xy = rows[["x", "y"]].to_numpy(float)
    chi_round = np.full_like(chi, np.nan)
    keys = [rows[k] for k in _VARIANT_KEYS]
    if "true_psf_e1" in rows and "true_psf_e2" in rows:  # scans over |eps_PSF| reuse field ids
        keys += [rows["true_psf_e1"].abs(), rows["true_psf_e2"].abs()]
    exposure = rows["exposure_id"].astype(str).to_numpy()
    for key, idx in variant_groups(keys).items():
        plus, minus = idx[sign[idx] == 1], idx[sign[idx] == -1]
        if len(set(exposure[plus])) > 1 or len(set(exposure[minus])) > 1:
            raise CatalogueError(
                f"catalogue (PSF-sign truth): variant {key!r} has several exposures of one PSF "
                f"sign ({sorted(set(exposure[idx]))[:4]} ...); pass one scan point at a time")
        i, j = _mutual_nearest(xy[plus], xy[minus], match_radius_pix)
        mean = 0.5 * (chi[plus[i]] + chi[minus[j]])
        chi_round[plus[i]] = mean
        chi_round[minus[j]] = mean
    rows["chi_round1"], rows["chi_round2"] = chi_round[:, 0], chi_round[:, 1]
    rows["psf_pair"] = np.isfinite(chi_round[:, 0])
    return rows
