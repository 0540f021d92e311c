"""Calibration from catalogues: selection, response, shear, m and c, and the boost b_sm.

Stage ``calibrate`` (architecture.md): reads Catalogue DataFrames (``bsm_ml.catalog``), never
images. See docs/method.md sections 5 (selection, response, shear), 6 (matched variants) and 7
(the boost).
"""

from bsm_ml.calibrate.bias import BiasResult, bias, paired_bias_replicates
from bsm_ml.calibrate.boost import BoostResult, boost, boost_in_bins
from bsm_ml.calibrate.response import (
                                       ShearResponse,
                                       corrected_chi,
                                       mcal_step,
                                       reduce_catalogue,
                                       shear_response,
)
from bsm_ml.calibrate.selection import Selection, select, selection_weight

__all__ = ["Selection", "select", "selection_weight", "corrected_chi", "mcal_step",
           "reduce_catalogue",
           "ShearResponse", "shear_response", "BiasResult", "bias", "paired_bias_replicates",
           "BoostResult", "boost",
           "boost_in_bins"]
