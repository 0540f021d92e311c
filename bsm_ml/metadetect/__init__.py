"""MetaDetection stage (docs/method.md sections 4, 5): MetaCalibration images, detection, stamps."""

from bsm_ml.metadetect.detection import (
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

# The public entry point: ``bsm_ml.metadetect.run(exposure, boost=..., config=..., rng=...)``,
# defined in ``bsm_ml.metadetect.pipeline`` (and ``detect`` in ``detection``): no function
# shadows its module.
from bsm_ml.metadetect.pipeline import MetadetectConfig, run  # noqa: E402

__all__ = [
    "DETECT_COLUMNS", "DetectConfig", "cut_stamps", "detect", "gaussian_kernel", "stamp_size",
    "MCAL_TYPES", "MetacalError", "MetacalOperator", "MetacalResult", "mcal_shears",
    "metacal_galsim_reference", "metacal_images", "metacalibrate", "MetadetectConfig", "run",
]
