"""A learned boost applied to a catalogue (docs/method.md 3, 8): per-row b, corrected chi, flags.

    from bsm_ml.surrogate import apply_model, load
    corrected = apply_model(load("b_gbt.json"), catalogue)

What ``bsm-ml predict`` writes; library users get the same columns and the same flags.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..calibrate.response import corrected_chi
from ..catalog import FLAGS, chi_out_of_range

__all__ = ["apply_model"]


def apply_model(model, cat: pd.DataFrame) -> pd.DataFrame:
    """A copy of ``cat`` with b_sm_pred, b_sm and chi_corr1/2 from ``model``, and the
    CHI_OUT_OF_RANGE flag recomputed for the new chi_corr (docs/formats.md, flags): a row the
    model's b takes beyond |chi_corr| = 1 is flagged, and one it brings back (|chi| <= 1) is not."""
    b = model.predict(cat)
    out = cat.copy()
    out["b_sm_pred"] = b
    out["b_sm"] = b
    out["chi_corr1"], out["chi_corr2"] = corrected_chi(cat, b)
    bit = np.int64(FLAGS["CHI_OUT_OF_RANGE"])
    out["flags"] = ((out["flags"].to_numpy(np.int64) & ~bit)
                    | np.where(chi_out_of_range(out), bit, 0))
    return out
