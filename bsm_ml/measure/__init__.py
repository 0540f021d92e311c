"""Shape measurement with a fixed Gaussian weight (KSB, Hoekstra et al. 1998; docs/method.md 3).

- :func:`measure_stamps`: centroid, chi, T, P^sm, P^sh, flux_w for a stack of stamps
  (:func:`measure_stamp_arrays`: the same as a dict of arrays).
- :func:`measure_psf`: chi*, P^sm*, P^sh*, T*, p of a (possibly oversampled) PSF image, in image
  pixel units.
- :func:`correct`: chi_corr = chi - b P^sm_aa p_a.
"""

from bsm_ml.measure.ksb import correct, ellipticity_from_chi, measure_psf, p_gamma
from bsm_ml.measure.moments import (
                                    MEASURE_COLUMNS,
                                    SHAPE_FLAGS,
                                    measure_stamp_arrays,
                                    measure_stamps,
)

__all__ = ["measure_stamps", "measure_stamp_arrays", "measure_psf", "correct", "p_gamma",
           "ellipticity_from_chi", "MEASURE_COLUMNS",
           "SHAPE_FLAGS"]
