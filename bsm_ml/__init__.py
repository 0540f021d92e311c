"""bsm-ml: weak-lensing shear calibration with MetaDetection, fixed-weight KSB moments and a
learned smear-polarisability boost b_sm(x) (docs/method.md section 1).

The version below is the package's only version number (pyproject.toml reads it).
"""

__version__ = "0.1.0"
