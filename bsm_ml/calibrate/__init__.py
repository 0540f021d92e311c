"""Calibration from catalogues: selection, response, shear, m and c, and the boost b_sm.

Stage ``calibrate`` (architecture.md): reads Catalogue DataFrames (``bsm_ml.catalog``), never
images. See docs/method.md sections 5 (selection, response, shear), 6 (matched variants) and 7
(the boost).
"""

from bsm_ml.calibrate.boost_factor import (
    BoostResult,
    bin_rows,
    boost,
    boost_from_sums,
    boost_in_bins,
)
from bsm_ml.calibrate.response import (
    CHI,
    CHI_CORR,
    PSM_P,
    QUANTITIES,
    TRUE_G,
    CatalogueSums,
    ShearResponse,
    bootstrap_error,
    bootstrap_weights,
    component,
    corrected_chi,
    mcal_step,
    reduce_catalogue,
    shear_from_sums,
    shear_response,
)
from bsm_ml.calibrate.selection import Selection, select, selection_weight
from bsm_ml.calibrate.shear_bias import (
    BIAS_ESTIMATES,
    BiasResult,
    bias,
    bias_from_sums,
    paired_bias_replicates,
)

__all__ = ["Selection", "select", "selection_weight", "corrected_chi", "mcal_step",
           "QUANTITIES", "CHI_CORR", "CHI", "PSM_P", "TRUE_G", "CatalogueSums", "component",
           "reduce_catalogue", "bootstrap_weights", "bootstrap_error", "shear_from_sums",
           "ShearResponse", "shear_response", "BIAS_ESTIMATES", "BiasResult", "bias",
           "bias_from_sums", "paired_bias_replicates", "BoostResult", "boost",
           "boost_from_sums", "boost_in_bins", "bin_rows"]
