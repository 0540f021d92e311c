"""Spatial patches as the resampling unit of the errors (docs/method.md 6.9, 12).

Matched variants make every simulated field an independent unit, and the bias and boost
errors are a bootstrap over fields. Observed data have no matched variants, and often one
exposure: then the unit is a square patch of the sky, much larger than a galaxy so that
neighbours (blends) rarely straddle a patch edge. :func:`with_patch_units` replaces
``field_id`` by a patch id, ``<field>:<i>:<j>`` with i = floor(x pixel_scale / patch_arcsec),
j likewise from y, so every estimator resamples patches instead of fields; the variants of a
simulated field share positions and therefore patches, and stay paired.

:func:`resampling_for` chooses the units and the estimator: with ``patch_arcsec="auto"`` a
catalogue of one field is cut into about ``DEFAULT_N_PATCHES`` patches
(:func:`default_patch_arcsec`), and errors over patches are a delete-one jackknife unless the
bootstrap is asked for.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from bsm_ml.calibrate.response import ERROR_METHODS
from bsm_ml.catalog import require_columns

__all__ = ["patch_ids", "with_patch_units", "field_units", "default_patch_arcsec",
           "Resampling", "resampling_for", "describe_errors", "DEFAULT_N_PATCHES", "MIN_PATCH_ARCSEC"]

#: Patches asked for when one field is cut automatically: 5 x 5 on a square field, so the
#: jackknife variance has a relative error of about sqrt(2 / 24) = 0.29.
DEFAULT_N_PATCHES = 25

#: Smallest automatic patch side, arcsec: ten times a large galaxy's half-light radius, so that
#: blends rarely straddle a patch edge.
MIN_PATCH_ARCSEC = 10.0


def field_units(cat: pd.DataFrame) -> pd.Series:
    """The field of every row: ``field_id``, or ``exposure_id`` where it is empty (the
    resampling units without patches)."""
    field = cat["field_id"].astype("string")
    return field.mask(field.isna() | (field == ""), cat["exposure_id"].astype("string"))


def default_patch_arcsec(cat: pd.DataFrame, n_patches: int = DEFAULT_N_PATCHES,
                         source: str = "catalogue") -> float:
    """The side (arcsec) of square patches that cut the catalogue's extent into about
    ``n_patches``, and at least ``MIN_PATCH_ARCSEC``. X, Y: the extent of the rows' positions
    from pixel 0 (where the grid of :func:`patch_ids` starts) to half a pixel beyond the largest
    centroid, over the unflagged rows if the catalogue has ``flags`` (a flagged centroid may
    have wandered off the image). With s0 = sqrt(X Y / n_patches) each axis gets k = max(1, round(X / s0)) patches,
    and the side is the larger of X / k_x and Y / k_y, so that no axis ends in a sliver."""
    if int(n_patches) != n_patches or n_patches < 2:
        raise ValueError(f"number of patches must be an integer >= 2, got {n_patches!r}")
    require_columns(cat, ("x", "y", "pixel_scale"), source)
    scale = cat["pixel_scale"].to_numpy(float, na_value=np.nan)
    good = (cat["flags"].to_numpy(np.int64) == 0) if "flags" in cat else np.ones(len(cat), bool)
    if not good.any():
        good[:] = True
    extent = []
    for axis in ("x", "y"):
        pos = cat[axis].to_numpy(float, na_value=np.nan)
        ok = np.isfinite(pos) & np.isfinite(scale) & good
        if not ok.any():
            raise ValueError(f"{source}: no finite position: patches cannot be made")
        extent.append(float(np.max((pos[ok] + 0.5) * scale[ok])))
    side = np.sqrt(extent[0] * extent[1] / n_patches)
    side = max(e / max(1, round(e / side)) for e in extent)
    return max(float(side), MIN_PATCH_ARCSEC)


@dataclasses.dataclass(frozen=True)
class Resampling:
    """The error units and estimator of a result: ``patch_arcsec`` (None: fields), ``method``
    ("bootstrap" or "jackknife") and ``automatic`` (the patches were chosen automatically,
    for a catalogue of one field)."""

    patch_arcsec: float | None
    method: str
    automatic: bool = False

    @property
    def unit(self) -> str:
        return "field" if self.patch_arcsec is None else "patch"

    @property
    def label(self) -> str:
        """The units in words: "fields" or "patches of P arcsec" (plus how they were chosen)."""
        if self.patch_arcsec is None:
            return "fields"
        text = f"patches of {self.patch_arcsec:.3g} arcsec"
        return text + (" (automatic for one field)" if self.automatic else "")


def describe_errors(method: str, label: str, n_boot: int, n_units: int) -> str:
    """How errors were made, in words: "500 bootstrap resamples of fields (30)" or
    "delete-one jackknife over 25 patches of 10 arcsec" (``label``: ``Resampling.label``)."""
    if method == "jackknife":
        return f"delete-one jackknife over {n_units} {label}"
    return f"{n_boot} bootstrap resamples of {label} ({n_units})"


def resampling_for(cat, patch_arcsec: float | str | None = "auto", error_method: str = "auto",
                   n_patches: int = DEFAULT_N_PATCHES, source: str = "catalogue") -> Resampling:
    """The error units and estimator for ``cat`` (a catalogue DataFrame or reduced sums).

    ``patch_arcsec``: None (fields), a side in arcsec, or "auto": patches of
    :func:`default_patch_arcsec` (``n_patches``) when the catalogue holds one field, else
    fields (reduced sums have no positions: fields). ``error_method``: "bootstrap",
    "jackknife" or "auto" (the jackknife over patches, the bootstrap over fields).
    """
    if error_method not in ERROR_METHODS + ("auto",):
        raise ValueError(f"error method must be one of {list(ERROR_METHODS) + ['auto']}, got "
                         f"{error_method!r}")
    automatic = False
    if isinstance(patch_arcsec, str):
        if patch_arcsec != "auto":
            raise ValueError(f"patch size must be a number of arcsec, None or 'auto', got "
                             f"{patch_arcsec!r}")
        patch_arcsec = None
        if isinstance(cat, pd.DataFrame):
            require_columns(cat, ("field_id", "exposure_id"), source)
            if field_units(cat).nunique(dropna=False) == 1:
                patch_arcsec, automatic = default_patch_arcsec(cat, n_patches, source), True
    if error_method == "auto":
        error_method = "bootstrap" if patch_arcsec is None else "jackknife"
    return Resampling(patch_arcsec, error_method, automatic)


def patch_ids(cat: pd.DataFrame, patch_arcsec: float, source: str = "catalogue") -> pd.Series:
    """The patch of every row: field (``field_id``, or ``exposure_id`` where empty) and the
    (column, row) index of the ``patch_arcsec`` square holding its centroid, as a string."""
    if not (np.isfinite(patch_arcsec) and patch_arcsec > 0):
        raise ValueError(f"patch size must be a positive number of arcsec, got {patch_arcsec!r}")
    require_columns(cat, ("field_id", "exposure_id", "x", "y", "pixel_scale"), source)
    field = field_units(cat)
    scale = cat["pixel_scale"].to_numpy(float, na_value=np.nan)
    index = {}
    for axis in ("x", "y"):
        pos = cat[axis].to_numpy(float, na_value=np.nan) * scale / patch_arcsec
        # Rows without a position (flagged; never selected) get patch -1.
        index[axis] = np.where(np.isfinite(pos), np.floor(np.nan_to_num(pos)), -1).astype(int)
    return field.fillna("") + ":" + pd.Series(index["x"], index=cat.index).astype(str) + ":" \
        + pd.Series(index["y"], index=cat.index).astype(str)


def with_patch_units(cat: pd.DataFrame, patch_arcsec: float | None,
                     source: str = "catalogue") -> pd.DataFrame:
    """``cat`` with ``field_id`` replaced by :func:`patch_ids` (``patch_arcsec`` None: ``cat``,
    which may then also be reduced sums; patches need the catalogue's positions)."""
    if patch_arcsec is None:
        return cat
    if not isinstance(cat, pd.DataFrame):
        raise ValueError(f"{source}: errors over patches need the catalogue (positions), not "
                         "its reduced sums")
    return cat.assign(field_id=patch_ids(cat, patch_arcsec, source).astype("string"))
