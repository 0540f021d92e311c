"""MetaDetection stage (method.md sections 4, 5): MetaCalibration images, detection, stamps."""

from bsm_ml.metadetect.detect import (DETECT_COLUMNS, DetectConfig, cut_stamps, detect,
                                      gaussian_kernel, stamp_size)
from bsm_ml.metadetect.metacal import (MCAL_TYPES, MetacalError, MetacalOperator, MetacalResult,
                                       mcal_shears, metacal_galsim_reference, metacal_images,
                                       metacalibrate)

__all__ = [
    "DETECT_COLUMNS", "DetectConfig", "cut_stamps", "detect", "gaussian_kernel", "stamp_size",
    "MCAL_TYPES", "MetacalError", "MetacalOperator", "MetacalResult", "mcal_shears",
    "metacal_galsim_reference", "metacal_images", "metacalibrate",
]
