"""The feature table of the b_sm surrogate (docs/method.md section 8), defined once for every model.

PSF frame
---------
The anisotropy vector p = (p1, p2) (pixel^2, ``p_a = psf_chi_a / psf_psm_aa``, section 3) is a
polarisation-like quantity, so its direction is a spin-2 angle: ``2 phi = atan2(p2, p1)``, i.e.
``cos 2phi = p1 / |p|``, ``sin 2phi = p2 / |p|``. Rotating by ``-2 phi`` puts the anisotropy
along +1::

    chi_par  =  chi1 cos 2phi + chi2 sin 2phi
    chi_perp = -chi1 sin 2phi + chi2 cos 2phi

The diagonal KSB correction (section 3) ``chi_corr_a = chi_a - b psm_aa p_a`` is linear, so its
rotated components are ``chi_corr_par = chi_par - b s`` and ``chi_corr_perp = chi_perp - b s_perp``
with the rotated correction vector (psm11 p1, psm22 p2)::

    s      =  psm11 p1 cos 2phi + psm22 p2 sin 2phi = (psm11 p1^2 + psm22 p2^2) / |p|
    s_perp = -psm11 p1 sin 2phi + psm22 p2 cos 2phi = (psm22 - psm11) p1 p2 / |p|

``s = P^sm |p|`` when psm11 = psm22, and s > 0 whenever both psm_aa > 0 and |p| > 0. ``s_perp``
vanishes for psm11 = psm22 and averages to zero otherwise, so the null condition is imposed on
the parallel component only. For |p| = 0 the direction is undefined: we take phi = 0 and s = 0
(such rows carry no information on b and are dropped from training).

Features
--------
See ``FEATURES`` (name -> meaning). ``FEATURE_SCHEMA`` names and versions this list; a stored
model records it, and loading a model trained with another schema fails. ``SAFE_FEATURES`` are
the features a model trained on data (no truth) may use: everything except those that select on
the galaxy's own chi_par (section 8: conditioning on chi_par breaks the null condition, and the
model learns to erase shape noise and shear).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..calibrate.selection import Selection, select
from ..catalog import require_columns
from ..measure.ksb import ellipticity_modulus

__all__ = [
    "FEATURE_SCHEMA", "FEATURES", "SAFE_FEATURES", "CHI_PAR_FEATURES", "TRUTH_COLUMNS",
    "check_features", "psf_frame", "feature_table", "training_rows",
    "null_target", "psf_frame_view",
]

#: feature name -> (meaning and units, selects on the galaxy's own chi_par?)
FEATURES = {
    "mag_w": ("fixed-weight magnitude (catalogue column mag_w)", False),
    "log10_snr": ("log10 of the detection S/N (column snr)", False),
    "r_half_arcsec": ("observed half-light radius, arcsec", False),
    "T_ratio": ("weighted size ratio T_pix2 / psf_T_pix2 (galaxy over PSF, same weight)", False),
    "noise_sigma": ("per-pixel noise sigma of the original image, image units", False),
    "psf_r2_arcsec2": ("PSF size R^2 = P11 + P22, arcsec^2", False),
    "psf_e": ("PSF ellipticity |eps*| = |chi*| / (1 + sqrt(1 - |chi*|^2)) from psf_chi", False),
    "abs_chi_perp": ("|chi_perp|, the galaxy polarisation perpendicular to the PSF anisotropy "
                     "(module docstring); the sign is irrelevant by mirror symmetry about the "
                     "PSF axis, which leaves the PSF and s unchanged", False),
    "chi_par": ("galaxy polarisation along the PSF anisotropy: simulation-trained models only",
                True),
}

FEATURE_SCHEMA = {"name": "bsm-features", "version": 1, "features": list(FEATURES)}

#: Features that select on chi_par: refused by data-trained models (docs/method.md 8).
CHI_PAR_FEATURES = tuple(name for name, (_, sel) in FEATURES.items() if sel)
SAFE_FEATURES = tuple(name for name in FEATURES if name not in CHI_PAR_FEATURES)

#: Optional per-galaxy truth of a simulation: the polarisation of the same detection measured
#: on the matched variant drawn with a round PSF (same galaxy, same noise).
TRUTH_COLUMNS = ("chi_round1", "chi_round2")

_SHAPE_COLUMNS = ("chi1", "chi2", "psm11", "psm22", "p1", "p2")
_COLUMNS_OF = {
    "mag_w": ("mag_w",), "log10_snr": ("snr",), "r_half_arcsec": ("r_half_arcsec",),
    "T_ratio": ("T_pix2", "psf_T_pix2"), "noise_sigma": ("noise_sigma",),
    "psf_r2_arcsec2": ("psf_r2_arcsec2",), "psf_e": ("psf_chi1", "psf_chi2"),
    "abs_chi_perp": _SHAPE_COLUMNS, "chi_par": _SHAPE_COLUMNS,
}


def check_features(features, mode: str) -> tuple:
    """Validate a feature list for a training ``mode`` ("data" or "simulation").

    ``None`` means the default: ``SAFE_FEATURES`` for data, every feature for simulation.
    Raises ValueError for an unknown mode or feature, and for a chi_par-selecting feature in
    data mode (docs/method.md 8).
    """
    if mode not in ("data", "simulation"):
        raise ValueError(f"mode must be 'data' or 'simulation', got {mode!r}")
    if features is None:
        return SAFE_FEATURES if mode == "data" else tuple(FEATURES)
    features = tuple(features)
    unknown = [f for f in features if f not in FEATURES]
    if unknown:
        raise ValueError(f"unknown feature(s) {unknown}; schema {FEATURE_SCHEMA['name']} "
                         f"v{FEATURE_SCHEMA['version']} has {list(FEATURES)}")
    if not features or len(set(features)) != len(features):
        raise ValueError(f"features must be a non-empty list without repeats, got {features}")
    if mode == "data":
        bad = [f for f in features if f in CHI_PAR_FEATURES]
        if bad:
            raise ValueError(
                f"feature(s) {bad} select on the galaxy's own chi_par and are refused in "
                "mode='data': conditioning on chi_par breaks the null-additive-bias condition "
                "and the model learns to erase shape noise and shear (docs/method.md 8). Use "
                "mode='simulation' with per-galaxy truth (columns chi_round1, chi_round2).")
    return features


def psf_frame(chi1, chi2, psm11, psm22, p1, p2):
    """Rotate into the PSF frame: returns (chi_par, chi_perp, s) (module docstring).

    All inputs are arrays of the same shape: chi dimensionless, psm in pixel^-2, p in pixel^2;
    s is dimensionless (the polarisation the PSF anisotropy induces at b = 1).
    """
    p1, p2 = np.asarray(p1, float), np.asarray(p2, float)
    norm = np.hypot(p1, p2)
    safe = norm > 0
    cos2 = np.where(safe, p1 / np.where(safe, norm, 1.0), 1.0)
    sin2 = np.where(safe, p2 / np.where(safe, norm, 1.0), 0.0)
    chi_par = chi1 * cos2 + chi2 * sin2
    chi_perp = -chi1 * sin2 + chi2 * cos2
    s = np.where(safe, psm11 * p1 * cos2 + psm22 * p2 * sin2, 0.0)
    return np.asarray(chi_par, float), np.asarray(chi_perp, float), np.asarray(s, float)


def psf_frame_view(cat: pd.DataFrame) -> pd.DataFrame:
    """The catalogue with (chi1, chi2) replaced by (chi_par, chi_perp) and the correction
    vector by (s, 0): reduced like any catalogue, its chi_corr1 is chi_par - b s (the
    rotation is linear, so sums and means rotate with it). Only its noshear means are used;
    the response is frame independent and comes from the sky-frame reduction."""
    cols = [cat[c].to_numpy(float) for c in ("chi1", "chi2", "psm11", "psm22", "p1", "p2")]
    chi_par, chi_perp, s = psf_frame(*cols)
    norm = np.hypot(cols[4], cols[5])
    view = cat.copy()
    view["chi1"], view["chi2"] = chi_par, chi_perp
    with np.errstate(invalid="ignore", divide="ignore"):
        view["psm11"] = np.where(norm > 0, s / norm, 0.0)
    view["p1"], view["p2"], view["psm22"] = norm, 0.0, 1.0
    return view


def _frame_of(cat: pd.DataFrame):
    return psf_frame(*(cat[c].to_numpy(float) for c in _SHAPE_COLUMNS))


def feature_table(cat: pd.DataFrame, features=tuple(FEATURES)) -> np.ndarray:
    """The (n_rows, n_features) float64 feature array of a catalogue, columns in ``features``
    order (definitions in ``FEATURES``). Non-finite values stay non-finite (models treat such
    rows as unusable rather than guessing)."""
    needed = sorted({c for f in features for c in _COLUMNS_OF[f]})
    require_columns(cat, needed, "catalogue (surrogate features)")
    col = {c: cat[c].to_numpy(float) for c in needed}
    frame = _frame_of(cat) if {"chi_par", "abs_chi_perp"} & set(features) else None
    out = np.empty((len(cat), len(features)))
    with np.errstate(divide="ignore", invalid="ignore"):
        for j, name in enumerate(features):
            if name == "log10_snr":
                v = np.log10(col["snr"])
            elif name == "T_ratio":
                v = col["T_pix2"] / col["psf_T_pix2"]
            elif name == "psf_e":
                v = ellipticity_modulus(np.hypot(col["psf_chi1"], col["psf_chi2"]))
            elif name == "chi_par":
                v = frame[0]
            elif name == "abs_chi_perp":
                v = np.abs(frame[1])
            else:
                v = col[name]
            out[:, j] = v
    return out


def training_rows(cat: pd.DataFrame, selection: Selection = Selection()) -> np.ndarray:
    """Boolean mask of the rows a model trains on: ``noshear`` rows passing ``selection``
    (bsm_ml.calibrate.selection; the default is the paper's 20 < mag_w < 24.5, snr > 10, no
    flags, docs/method.md 5)."""
    require_columns(cat, ("mcal_type",), "catalogue")
    if selection.is_soft:
        # The null-bias losses sum rows unweighted; a ramped cut would need weights there too.
        raise ValueError("training_rows: the models train on a sharp selection; got mag_ramp="
                         f"{selection.mag_ramp}, snr_ramp={selection.snr_ramp}")
    return (cat["mcal_type"].to_numpy() == "noshear") & select(cat, selection)


def null_target(cat: pd.DataFrame):
    """(t, s, has_truth): the polarisation whose mean the correction must null, along the PSF
    direction, and s (module docstring).

    Without truth t = chi_par. With the truth columns ``chi_round1``, ``chi_round2`` (the same
    detection measured with a round PSF, docs/method.md 8) t = (chi - chi_round)_par, the PSF-induced
    polarisation of each galaxy: its intrinsic shape and the shear cancel, so chi_par may be a
    feature.
    """
    chi_par, _, s = _frame_of(cat)
    present = [c for c in TRUTH_COLUMNS if c in cat.columns]
    if not present:
        return chi_par, s, False
    require_columns(cat, TRUTH_COLUMNS, "catalogue (simulation truth)")
    round_par, _, _ = psf_frame(cat["chi_round1"].to_numpy(float),
                                cat["chi_round2"].to_numpy(float),
                                0.0, 0.0, cat["p1"].to_numpy(float), cat["p2"].to_numpy(float))
    return chi_par - round_par, s, True
