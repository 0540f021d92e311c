"""Spatial patches as the resampling unit of the bootstrap (docs/method.md 12).

Matched variants make every simulated field an independent unit, and the bias and boost
errors are a bootstrap over fields. Observed data have no matched variants, and often one
exposure: then the unit is a square patch of the sky, much larger than a galaxy so that
neighbours (blends) rarely straddle a patch edge. :func:`with_patch_units` replaces
``field_id`` by a patch id, ``<field>:<i>:<j>`` with i = floor(x pixel_scale / patch_arcsec),
j likewise from y, so every estimator resamples patches instead of fields; the variants of a
simulated field share positions and therefore patches, and stay paired.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from bsm_ml.catalog import require_columns

__all__ = ["patch_ids", "with_patch_units"]


def patch_ids(cat: pd.DataFrame, patch_arcsec: float, source: str = "catalogue") -> pd.Series:
    """The patch of every row: field (``field_id``, or ``exposure_id`` where empty) and the
    (column, row) index of the ``patch_arcsec`` square holding its centroid, as a string."""
    if not (np.isfinite(patch_arcsec) and patch_arcsec > 0):
        raise ValueError(f"patch size must be a positive number of arcsec, got {patch_arcsec!r}")
    require_columns(cat, ("field_id", "exposure_id", "x", "y", "pixel_scale"), source)
    field = cat["field_id"].astype("string")
    field = field.mask(field.isna() | (field == ""), cat["exposure_id"].astype("string"))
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
