"""The Catalogue: one row per detection per MetaCalibration type, and its schema.

Column names and units are the public contract of ``docs/formats.md``; they are
defined here once and validated on read. Exposure-level values are repeated on every row so a
single Parquet file is self-contained.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bsm_ml.atomic import atomic_path

__all__ = [
    "MCAL_TYPES", "COLUMNS", "TRUTH_COLUMNS", "SKY_COLUMNS", "FLAGS", "CatalogueError",
    "empty_catalogue", "validate_catalogue", "read_catalogue", "write_catalogue",
    "catalogue_parts",
    "require_columns", "DERIVED_COLUMNS", "nearest_neighbour_arcsec", "psf_chi_abs",
    "with_derived_columns", "t_ratio", "star_candidate", "STAR_T_RATIO_MAX",
    "t_ratio_err", "size_excess_sigma", "point_source", "STAR_N_SIGMA", "STAR_SIZE_FLOOR",
]

MCAL_TYPES = ("noshear", "1p", "1m", "2p", "2m")

#: Catalogue columns (name -> (dtype, unit / meaning)). Stable interface: never rename.
COLUMNS = {
    "exposure_id": ("string", "unique id of the exposure the row comes from"),
    "field_id": ("string", "id of the field; matched variants of one field share it"),
    "mcal_type": ("string", "noshear, 1p, 1m, 2p, 2m"),
    "x": ("float64", "centroid, pixels, 0-based, x = column"),
    "y": ("float64", "centroid, pixels, 0-based, y = row"),
    "flux": ("float64", "detection photometry (Kron/auto), image units"),
    "flux_err": ("float64", "error of flux, image units"),
    "mag": ("float64", "magnitude from flux and the zero point"),
    "snr": ("float64", "detection S/N"),
    "r_half_arcsec": ("float64", "observed half-light radius, arcsec"),
    "flags": ("int64", "bit mask, 0 = good (see FLAGS)"),
    "chi1": ("float64", "fixed-weight polarisation, uncorrected"),
    "chi2": ("float64", "fixed-weight polarisation, uncorrected"),
    "T_pix2": ("float64", "weighted size S[W r^2]/S[W], pixel^2"),
    "psm11": ("float64", "smear polarisability, pixel^-2"),
    "psm22": ("float64", "smear polarisability, pixel^-2"),
    "psm12": ("float64", "smear polarisability, pixel^-2"),
    "psm21": ("float64", "smear polarisability, pixel^-2"),
    "psh11": ("float64", "shear polarisability"),
    "psh22": ("float64", "shear polarisability"),
    "psh12": ("float64", "shear polarisability"),
    "psh21": ("float64", "shear polarisability"),
    "psf_chi1": ("float64", "PSF polarisation, same weight (reconvolution PSF)"),
    "psf_chi2": ("float64", "PSF polarisation, same weight (reconvolution PSF)"),
    "psf_psm11": ("float64", "PSF smear polarisability, pixel^-2"),
    "psf_psm22": ("float64", "PSF smear polarisability, pixel^-2"),
    "psf_T_pix2": ("float64", "PSF weighted size, pixel^2"),
    "psf_r2_arcsec2": ("float64", "PSF size R^2 = P11 + P22, arcsec^2"),
    "p1": ("float64", "anisotropy p_1 = psf_chi1 / psf_psm11, pixel^2"),
    "p2": ("float64", "anisotropy p_2 = psf_chi2 / psf_psm22, pixel^2"),
    "b_sm": ("float64", "boost applied to this row (1 = KSB, 0 = none)"),
    "chi_corr1": ("float64", "chi1 - b_sm psm11 p1"),
    "chi_corr2": ("float64", "chi2 - b_sm psm22 p2"),
    "noise_sigma": ("float64", "per-pixel noise sigma of the original image"),
    "pixel_scale": ("float64", "arcsec per pixel"),
    "sigma_w_arcsec": ("float64", "weight width used, arcsec"),
    "zero_point": ("float64", "magnitude zero point"),
    # Additions to docs/formats.md (allowed: "add columns freely").
    "flux_w": ("float64", "fixed-weight flux S[W I] / (1 - T/(2 s^2)): continuous, for cuts"),
    "mag_w": ("float64", "magnitude from flux_w (the science cut uses it; docs/method.md 11)"),
    "snr_w": ("float64", "S/N of the fixed-weight flux (continuous; the S/N cut uses it)"),
    "mcal_step": ("float64", "MetaCalibration shear step gamma (0.01)"),
}

#: Sky coordinates and sky-frame polarisations (bsm_ml/wcs.py for the frame and its signs);
#: NaN when the exposure has no WCS. Not required on read (catalogues older than them).
SKY_COLUMNS = {
    "ra": ("float64", "right ascension of (x, y), degrees"),
    "dec": ("float64", "declination of (x, y), degrees"),
    "chi1_sky": ("float64", "chi1 in the sky frame: > 0 along ra (east-west)"),
    "chi2_sky": ("float64", "chi2 in the sky frame: > 0 between +ra and +dec"),
    "chi_corr1_sky": ("float64", "chi_corr1 in the sky frame"),
    "chi_corr2_sky": ("float64", "chi_corr2 in the sky frame"),
}

#: Simulation truth and matched-variant bookkeeping (NaN / empty for observed data).
TRUTH_COLUMNS = {
    "true_g1": ("float64", "applied shear g1"),
    "true_g2": ("float64", "applied shear g2"),
    "rotated": ("boolean", "galaxies rotated by 90 degrees in this variant"),
    "psf_sign": ("Int64", "+1 / -1 for the PSF-ellipticity sign variant"),
    "true_psf_e1": ("float64", "PSF ellipticity the image was drawn with"),
    "true_psf_e2": ("float64", "PSF ellipticity the image was drawn with"),
    "setup": ("string", "euclid, ground, ground_gradient, gaussian, ..."),
}

#: Flag bits (``flags`` column). Bits 0-7 come from the shape measurement (measure/), bits 8+
#: from detection and selection bookkeeping (metadetect/).
FLAGS = {
    "CENTROID_NOT_CONVERGED": 1 << 0,
    "STAMP_EDGE": 1 << 1,
    "MASKED_CORE": 1 << 2,
    "NONPOSITIVE_T": 1 << 3,
    "NONPOSITIVE_PSM": 1 << 4,
    "CENTROID_SHIFT": 1 << 5,
    "FLUX_W_UNDEFINED": 1 << 6,
    "SEP_PHOTOMETRY": 1 << 8,
    "SEP_DEBLEND_DUPLICATE": 1 << 9,
    "IMAGE_EDGE": 1 << 10,
    # Quality flags set on the finished catalogue of one exposure (bsm_ml.metadetect.pipeline
    # ``quality_flags``): rows no estimator or model can use.
    "NONPOSITIVE_SNR": 1 << 16,
    "NONPOSITIVE_RHALF": 1 << 17,
    "DUPLICATE_CENTROID": 1 << 18,
    # The PSF model was asked for a position outside its validity box (bsm_ml.psfmodel).
    "PSF_EXTRAPOLATED": 1 << 13,
    # A masked pixel within the flagging radius of the centroid (metadetect/masks.py).
    "MASKED_NEIGHBOUR": 1 << 11,
    # |chi| > 1 or |chi_corr| > 1: no physical shape has it (noise or a wrong PSF/scale).
    "CHI_OUT_OF_RANGE": 1 << 12,
}


class CatalogueError(ValueError):
    """Raised for a catalogue that does not follow the schema."""


def _all_columns():
    return {**COLUMNS, **TRUTH_COLUMNS}


def empty_catalogue() -> pd.DataFrame:
    """A catalogue with no rows and the full schema (what an image without detections gives)."""
    return pd.DataFrame({name: pd.Series(dtype=dtype) for name, (dtype, _) in
                         _all_columns().items()})


def chi_out_of_range(cat: pd.DataFrame) -> np.ndarray:
    """True for rows whose measured or corrected polarisation has |chi| > 1 (``chi1, chi2`` or
    ``chi_corr1, chi_corr2``): no physical shape has it, so such rows get ``CHI_OUT_OF_RANGE``.
    NaN polarisations are not out of range here (they are flagged by what made them NaN)."""
    with np.errstate(invalid="ignore"):
        return ((np.hypot(cat["chi1"].to_numpy(float), cat["chi2"].to_numpy(float)) > 1)
                | (np.hypot(cat["chi_corr1"].to_numpy(float),
                            cat["chi_corr2"].to_numpy(float)) > 1))


def require_columns(df: pd.DataFrame, columns, source: str = "catalogue") -> None:
    """Raise CatalogueError listing every column of ``columns`` that ``df`` lacks."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise CatalogueError(f"{source}: missing column(s) {missing}")


def validate_catalogue(df: pd.DataFrame, source: str = "catalogue") -> pd.DataFrame:
    """Check the schema (all required columns, valid mcal_type) and normalise dtypes.

    Truth columns are added (empty) if absent, as for observed data.
    """
    require_columns(df, COLUMNS, source)
    df = df.copy()
    for name, (dtype, _) in TRUTH_COLUMNS.items():
        if name not in df.columns:
            df[name] = pd.Series(pd.NA if dtype in ("boolean", "Int64", "string") else np.nan,
                                 index=df.index, dtype=dtype)
    for name, (dtype, _) in _all_columns().items():
        try:
            df[name] = df[name].astype(dtype)
        except (TypeError, ValueError) as err:
            raise CatalogueError(f"{source}: column {name!r} cannot be read as {dtype} "
                                 f"({err})") from err
    bad = ~df["mcal_type"].isin(MCAL_TYPES)
    if bad.any():
        raise CatalogueError(f"{source}: column 'mcal_type' has values "
                             f"{sorted(set(df['mcal_type'][bad].astype(str)))} not in {MCAL_TYPES}")
    return df


def write_catalogue(df: pd.DataFrame, path, metadata: dict | None = None) -> None:
    """Write a catalogue to Parquet atomically (temporary file, then rename).

    ``metadata``: key -> JSON-serialisable value, stored as JSON in the file's key-value
    metadata with the rows (e.g. the record of a catalogue part's inputs, docs/formats.md 2).
    Without it the file is byte for byte what ``df.to_parquet(path, index=False)`` writes.
    """
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    df = validate_catalogue(df, str(path))
    table = pa.Table.from_pandas(df, preserve_index=False)
    if metadata:
        table = table.replace_schema_metadata({
            **(table.schema.metadata or {}),
            **{k: json.dumps(v, sort_keys=True, separators=(",", ":")) for k, v in metadata.items()}})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def catalogue_parts(path) -> list[Path]:
    """The Parquet files of a catalogue: the file itself, or a directory's ``*.parquet`` parts.

    Hidden files (temporary files of writes in progress) and other files beside the parts
    (such as the CPU-time records of experiments) are not parts.
    """
    path = Path(path)
    if path.is_dir():
        return sorted(p for p in path.glob("*.parquet") if not p.name.startswith((".", "_")))
    return [path]


def read_catalogue(path) -> pd.DataFrame:
    """Read a catalogue (a Parquet file or a partitioned Parquet directory) and validate it."""
    path = Path(path)
    if not path.exists():
        raise CatalogueError(f"{path}: no such catalogue")
    parts = catalogue_parts(path)
    if not parts:
        raise CatalogueError(f"{path}: directory holds no catalogue parts (*.parquet)")
    frames = []
    for part in parts:
        try:
            frames.append(pd.read_parquet(part))
        except Exception as err:
            raise CatalogueError(f"{part}: not a readable Parquet catalogue ({err})") from err
    non_empty = [f for f in frames if len(f)] or frames[:1]
    return validate_catalogue(pd.concat(non_empty, ignore_index=True), str(path))


def nearest_neighbour_arcsec(cat: pd.DataFrame, source: str = "catalogue") -> np.ndarray:
    """Distance in arcsec from each detection to the nearest other detection of the same
    exposure and mcal type (all detections, before any selection: a faint neighbour blends too).

    Computed per mcal type on that type's own positions, so a selection on it is made in every
    sheared image on its own measurement and the response includes the selection (docs/method.md 5).
    A detection alone in its image gets +inf.
    """
    from scipy.spatial import cKDTree

    require_columns(cat, ("exposure_id", "mcal_type", "x", "y", "pixel_scale"), source)
    out = np.full(len(cat), np.inf)
    xy = cat[["x", "y"]].to_numpy(dtype=float)
    scale = cat["pixel_scale"].to_numpy(dtype=float)
    for rows in cat.groupby(["exposure_id", "mcal_type"], sort=False).indices.values():
        if len(rows) > 1:
            dist, _ = cKDTree(xy[rows]).query(xy[rows], k=2)
            out[rows] = dist[:, 1] * scale[rows]
    return out


def psf_chi_abs(cat: pd.DataFrame, source: str = "catalogue") -> np.ndarray:
    """|chi_PSF| = hypot(psf_chi1, psf_chi2): the measured PSF polarisation's modulus (the
    same in both PSF-sign variants, so a bin keeps them together)."""
    require_columns(cat, ("psf_chi1", "psf_chi2"), source)
    return np.hypot(cat["psf_chi1"].to_numpy(float), cat["psf_chi2"].to_numpy(float))


def t_ratio(cat: pd.DataFrame, source: str = "catalogue") -> np.ndarray:
    """T_ratio = T_pix2 / psf_T_pix2: the weighted size of the detection over that of the
    PSF it was measured with (the reconvolution PSF of MetaCalibration), both with the same
    fixed weight. A point source is the PSF, so its T_ratio is 1 without noise; a resolved
    galaxy's is larger (docs/method.md 12)."""
    require_columns(cat, ("T_pix2", "psf_T_pix2"), source)
    with np.errstate(divide="ignore", invalid="ignore"):
        return cat["T_pix2"].to_numpy(float, na_value=np.nan) / \
            cat["psf_T_pix2"].to_numpy(float, na_value=np.nan)


#: Size cut of :func:`star_candidate`: T_ratio below this is taken for a star. Noise-free
#: stars have T_ratio = 1.00; in the Euclid-like set-up 95% of the selected stars lie below 1.11
#: and 99% below 1.30 (noise, blends), the selected galaxies above 1.98 (99%). The cut keeps a
#: margin above the stars' bulk: a star whose T_ratio straddles the cut enters some sheared
#: catalogues and not others, and its large response then dominates R (seen with 1.1). With a
#: ground weight (sigma_w = 0.6" for a 0.7" PSF) the galaxies reach down to 1.0 and no cut
#: separates them. docs/results.md section 14.
STAR_T_RATIO_MAX = 1.3


def star_candidate(cat: pd.DataFrame, source: str = "catalogue",
                   t_ratio_max: float = STAR_T_RATIO_MAX) -> np.ndarray:
    """True for rows whose T_ratio is below ``t_ratio_max`` (a point-source size); False where
    T_ratio is undefined (those rows are flagged anyway). The cut selects on observed size,
    and it is applied to every mcal type on its own rows, so MetaCalibration's response
    includes it (``bsm_ml.calibrate.Selection(reject_stars=True)``)."""
    with np.errstate(invalid="ignore"):
        return t_ratio(cat, source) < t_ratio_max


def t_ratio_err(cat: pd.DataFrame, source: str = "catalogue") -> np.ndarray:
    """The pixel-noise error of T_ratio for a point source (docs/method.md 5.8):

        sigma(T_ratio) = sqrt(F (2 s^4 - 2 T* s^2 + T*^2)) / (snr_w T*),

    with s = sigma_w_arcsec / pixel_scale and T* = psf_T_pix2 (pixel^2): the linear error of
    T = S[W r^2 I] / S[W I] under white noise, whose pixel sums are replaced by their integrals,
    times sqrt(F), F = ``T_noise_factor`` the cell's correlation factor of that error in the
    MetaCalibration noise (``bsm_ml.metadetect.pipeline.size_noise_factor``). A catalogue
    without the column (written before 2026-12-17) is refused rather than given the
    white-noise error, which is up to 2x too small for ground-based MetaCalibration images.
    NaN where snr_w is not positive."""
    require_columns(cat, ("psf_T_pix2", "snr_w", "sigma_w_arcsec", "pixel_scale",
                          "T_noise_factor"), source)
    t_psf, snr, sigma_w, scale, factor = (cat[c].to_numpy(float, na_value=np.nan) for c in (
        "psf_T_pix2", "snr_w", "sigma_w_arcsec", "pixel_scale", "T_noise_factor"))
    s2 = (sigma_w / scale) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.sqrt(factor * (2 * s2**2 - 2 * t_psf * s2 + t_psf**2)) / (snr * t_psf)
    return np.where(snr > 0, err, np.nan)


def size_excess_sigma(cat: pd.DataFrame, source: str = "catalogue") -> np.ndarray:
    """(T_ratio - 1) / sigma(T_ratio): the size excess over the PSF at the row's position in
    units of its noise error (:func:`t_ratio_err`); mean 0 and variance 1 for a point source
    to first order in 1 / snr_w (docs/method.md 5.8)."""
    with np.errstate(invalid="ignore"):
        return (t_ratio(cat, source) - 1.0) / t_ratio_err(cat, source)


#: Threshold of :func:`point_source` in units of sigma(T_ratio), and its floor (the size
#: excess a star may have from a PSF-model size error): fixed before any measurement, from the
#: Gaussian tail (3 sigma: 0.13% of stars kept) and a 5% PSF size tolerance.
STAR_N_SIGMA = 3.0
STAR_SIZE_FLOOR = 0.05


def point_source(cat: pd.DataFrame, source: str = "catalogue", n_sigma: float = STAR_N_SIGMA,
                 floor: float = STAR_SIZE_FLOOR) -> np.ndarray:
    """True for rows not resolved against the PSF at their noise level (docs/method.md 5.8):

        T_ratio < 1 + floor + n_sigma sigma(T_ratio).

    At high S/N this is a size cut just above the PSF; at low S/N it widens with the noise, so
    noisy stars are removed and small faint galaxies with them. False where T_ratio or its
    error is undefined (those rows are flagged anyway). Applied to every mcal type on its own
    rows (``Selection(reject_stars=True, star_cut="size_sigma")``)."""
    with np.errstate(invalid="ignore"):
        return t_ratio(cat, source) < 1.0 + floor + n_sigma * t_ratio_err(cat, source)


#: Columns computed from a catalogue on request (name -> function of the catalogue).
DERIVED_COLUMNS = {"nn_dist_arcsec": nearest_neighbour_arcsec, "psf_chi_abs": psf_chi_abs,
                   "T_ratio": t_ratio, "star": star_candidate, "T_ratio_err": t_ratio_err,
                   "size_excess_sigma": size_excess_sigma, "point_source": point_source}


def with_derived_columns(cat: pd.DataFrame, columns, source: str = "catalogue") -> pd.DataFrame:
    """``cat`` with those of ``columns`` that are DERIVED_COLUMNS and not yet present added."""
    missing = [c for c in columns if c in DERIVED_COLUMNS and c not in cat.columns]
    if not missing:
        return cat
    return cat.assign(**{c: DERIVED_COLUMNS[c](cat, source) for c in missing})
