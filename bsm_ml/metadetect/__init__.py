"""MetaDetection stage (docs/method.md sections 4, 5): MetaCalibration images, detection, stamps."""

from bsm_ml.metadetect.detect import (
                                      DETECT_COLUMNS,
                                      DetectConfig,
                                      cut_stamps,
                                      detect,
                                      gaussian_kernel,
                                      stamp_size,
)
from bsm_ml.metadetect.metacal import (
                                      MCAL_TYPES,
                                      MetacalError,
                                      MetacalOperator,
                                      MetacalResult,
                                      mcal_shears,
                                      metacal_galsim_reference,
                                      metacal_images,
                                      metacalibrate,
)

# The public entry point: ``bsm_ml.metadetect.run(exposure, boost=..., config=..., rng=...)``
# (this name now refers to the function; the module stays importable as
# ``bsm_ml.metadetect.run`` through ``from bsm_ml.metadetect.run import ...``).
from bsm_ml.metadetect.run import MetadetectConfig, run  # noqa: E402

__all__ = [
    "DETECT_COLUMNS", "DetectConfig", "cut_stamps", "detect", "gaussian_kernel", "stamp_size",
    "MCAL_TYPES", "MetacalError", "MetacalOperator", "MetacalResult", "mcal_shears",
    "metacal_galsim_reference", "metacal_images", "metacalibrate", "MetadetectConfig", "run",
]
