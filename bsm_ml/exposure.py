"""The Exposure: one image with its PSF, noise and metadata, and its FITS file.

The file layout is the public contract of ``docs/formats.md`` ('The exposure file'):

=========  ==============================================================================
HDU        content
=========  ==============================================================================
primary    header only: EXPID, FIELDID, SETUP, PIXSCALE (arcsec), ZP, NOISESIG, SEED and
           the variant keys TRUE_G1, TRUE_G2, ROTATED, PSFSIGN, PSF_E1, PSF_E2
IMAGE      float image, sky-subtracted
VARIANCE   per-pixel variance (or WEIGHT, inverse variance; one of the two)
MASK       integer mask, 0 = good (optional)
PSF        effective PSF image (pixel included), odd size, centred, unit sum;
           header PIXSCALE (may be finer than the image's: oversampled). With a varying
           PSF model: the model at the image centre
PSF_MODEL  optional: a PSF varying with position, a PSFEx binary table (the layout of
           ``bsm_ml.psfmodel.psfex_hdu``, PSFEx's own); without it the PSF is constant
TRUTH      binary table of the simulated galaxies (simulations only)
=========  ==============================================================================

Conventions (docs/method.md section 2): arrays are ``I[row, col]``, x = column, y = row, 0-based.
Pixel scales are in arcsec per pixel.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bsm_ml.atomic import atomic_path
from bsm_ml.psfmodel import ConstantPSF, PSFExModel, PSFModel, PSFModelError

__all__ = ["Exposure", "ExposureError", "read_exposure", "write_exposure", "psf_centroid_offset",
           "psf_fwhm_arcsec", "header_number", "PSF_FWHM_RANGE_PIX", "hdu_array", "open_fits",
           "variance_from_maps", "read_header_wcs", "one_line", "SKY_LEVEL_WARN_SIGMA"]

# Header keys of the primary HDU and the metadata names they map to.
_HEADER_KEYS = {
    "EXPID": "exposure_id",
    "FIELDID": "field_id",
    "SETUP": "setup",
    "SEED": "seed",
    "TRUE_G1": "true_g1",
    "TRUE_G2": "true_g2",
    "ROTATED": "rotated",
    "PSFSIGN": "psf_sign",
    "PSF_E1": "true_psf_e1",
    "PSF_E2": "true_psf_e2",
}

TRUTH_COLUMNS = ("x", "y", "mag", "flux", "r_half_arcsec", "sersic_n", "e1_int", "e2_int")

#: Largest allowed offset (pixels of the PSF image) of the PSF light centroid from the array's
#: true centre. An off-centre PSF shifts every galaxy in MetaCalibration (docs/method.md section 10).
PSF_CENTRE_TOLERANCE_PIX = 0.05

#: Plausible FWHM of the effective PSF in image pixels. The pixel response alone has a FWHM of
#: one pixel, so a smaller value means a wrong PSF pixel scale; more than 25 pixels is no
#: survey's sampling (a PSF taken at the image scale when it is 5x oversampled gives 5x).
PSF_FWHM_RANGE_PIX = (0.9, 25.0)

#: An observed image whose unmasked median exceeds this many noise sigma (|median|) is not
#: sky-subtracted: MetaDetection warns (the image is never assumed sky-subtracted silently;
#: ``bsm_ml.survey.subtract_background``, ``--background``). Sky-subtracted images with
#: galaxies have a median of a few hundredths of sigma; an unsubtracted sky is many sigma.
SKY_LEVEL_WARN_SIGMA = 1.0


class ExposureError(ValueError):
    """Raised for an exposure that would give silently wrong results."""


def psf_centroid_offset(psf_image: np.ndarray) -> tuple[float, float]:
    """Offset (dx, dy) in PSF pixels of the PSF's light centroid from the array's true centre.

    The centroid is measured with a Gaussian weight of a quarter of the stamp width so that the
    wings and noise far from the core do not dominate; for a centred symmetric PSF it is zero.
    """
    ny, nx = psf_image.shape
    y, x = np.mgrid[0:ny, 0:nx].astype(float)
    cx, cy = (nx - 1) / 2.0, (ny - 1) / 2.0
    sigma = max(nx, ny) / 8.0
    w = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2)) * psf_image
    norm = w.sum()
    if not np.isfinite(norm) or norm <= 0:
        return float("nan"), float("nan")
    return float((w * (x - cx)).sum() / norm), float((w * (y - cy)).sum() / norm)


def psf_fwhm_arcsec(psf_image: np.ndarray, psf_pixel_scale: float) -> float:
    """FWHM (arcsec) of a PSF image from the area above half its peak: 2 sqrt(area / pi).

    Exact for a round profile sampled finely; a few per cent coarse at one pixel per FWHM,
    enough for sanity checks and flagging radii (not for science).
    """
    p = np.asarray(psf_image, dtype=np.float64)
    peak = p.max() if p.size else 0.0
    if not (np.isfinite(peak) and peak > 0):
        return float("nan")
    area = np.count_nonzero(p >= 0.5 * peak) * psf_pixel_scale**2
    return float(2.0 * np.sqrt(area / np.pi))


def one_line(err) -> str:
    """An exception's message on one line (astropy and wcslib messages span several)."""
    return " ".join(str(err).split())


def header_number(header, key: str, source: str, default=None, required: bool = True):
    """A numeric header value as float; an error naming ``source`` and ``key`` if it is missing
    (and ``required``) or not a finite number (e.g. a string PIXSCALE)."""
    if key not in header:
        if required:
            raise ExposureError(f"{source}: header has no {key}")
        return default
    value = header[key]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)) \
            or not np.isfinite(value):
        raise ExposureError(f"{source}: header key {key} must be a finite number, got {value!r}")
    return float(value)


@dataclasses.dataclass
class Exposure:
    """One image with everything needed to measure shapes on it.

    Parameters
    ----------
    image : (ny, nx) float array
        Sky-subtracted image in counts (flux units of ``zero_point``).
    psf_image : (my, mx) float array
        Effective PSF (optics times pixel response, pixel included exactly once), odd size,
        centred on the array's central pixel, unit sum.
    psf_pixel_scale : float
        Arcsec per pixel of ``psf_image``; smaller than ``pixel_scale`` if oversampled.
    pixel_scale : float
        Arcsec per pixel of ``image``.
    variance : float or (ny, nx) array
        Per-pixel noise variance (counts^2). A scalar means uniform noise.
    zero_point : float
        Magnitude zero point: flux = 10**(-0.4 (m - zero_point)). Required: a survey image has
        its own, and the magnitude cut on a wrong one selects the wrong galaxies.
    mask : (ny, nx) int array, optional
        0 = good pixel; any other value excludes the pixel.
    meta : dict
        exposure_id, field_id, setup, seed and the variant keys (true_g1, true_g2, rotated,
        psf_sign, true_psf_e1, true_psf_e2). Missing keys are treated as observed data.
    truth : DataFrame, optional
        Simulated galaxies (columns ``TRUTH_COLUMNS``); None for observed data.
    psf_model : bsm_ml.psfmodel.PSFModel, optional
        The PSF as a function of position (docs/method.md section 12). Default: a
        ``ConstantPSF`` of ``psf_image``. With a varying model, ``psf_image`` is the model at
        the image centre (what a centre-only analysis uses).
    wcs : astropy.wcs.WCS, optional
        World coordinates of ``image`` (0-based pixels through ``all_pix2world(x, y, 0)``);
        gives the catalogue its ra, dec and sky-frame polarisations (``bsm_ml.wcs``).
    """

    image: np.ndarray
    psf_image: np.ndarray
    psf_pixel_scale: float
    pixel_scale: float
    variance: Any
    zero_point: float
    mask: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)
    truth: pd.DataFrame | None = None
    psf_model: PSFModel | None = None
    wcs: Any = None

    def __post_init__(self):
        self.image = np.asarray(self.image, dtype=np.float64)
        self.psf_image = np.asarray(self.psf_image, dtype=np.float64)
        if self.psf_model is None:
            try:
                self.psf_model = ConstantPSF(self.psf_image, self.psf_pixel_scale,
                                             source="Exposure PSF")
            except PSFModelError:
                pass        # validate() names the problem of the PSF image
        if np.ndim(self.variance) == 0:
            self.variance = float(self.variance)
        else:
            self.variance = np.asarray(self.variance, dtype=np.float64)
        if self.mask is not None:
            self.mask = np.asarray(self.mask).astype(np.int32)
        self.validate()

    # -- derived quantities -------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape

    @property
    def exposure_id(self) -> str:
        return str(self.meta.get("exposure_id", ""))

    @property
    def noise_sigma(self) -> float:
        """Typical per-pixel noise sigma: sqrt of the median variance of good pixels."""
        if np.ndim(self.variance) == 0:
            return float(np.sqrt(self.variance))
        good = self.good_pixels()
        return float(np.sqrt(np.median(self.variance[good]))) if good.any() else float("nan")

    def sky_level_sigma(self) -> float:
        """Median of the unmasked pixels in units of ``noise_sigma``: about 0 for a
        sky-subtracted image (galaxies raise it by a few hundredths), about sky / sigma >> 1
        for one that is not (:data:`SKY_LEVEL_WARN_SIGMA`)."""
        good = self.good_pixels()
        if not good.any():
            return float("nan")
        return float(np.median(self.image[good]) / self.noise_sigma)

    @property
    def centre(self) -> tuple[float, float]:
        """(x, y) of the image centre, 0-based pixels (where ``psf_image`` holds)."""
        ny, nx = self.image.shape
        return (nx - 1) / 2.0, (ny - 1) / 2.0

    @property
    def psf_oversampling(self) -> float:
        return self.pixel_scale / self.psf_pixel_scale

    def good_pixels(self) -> np.ndarray:
        """Boolean map of pixels that carry data (unmasked)."""
        if self.mask is None:
            return np.ones(self.image.shape, dtype=bool)
        return self.mask == 0

    def variance_map(self) -> np.ndarray:
        """Per-pixel variance as a full array (masked pixels keep their stored value)."""
        if np.ndim(self.variance) == 0:
            return np.full(self.image.shape, self.variance)
        return self.variance

    def cutout(self, y0: int, y1: int, x0: int, x1: int) -> "Exposure":
        """The sub-image [y0:y1, x0:x1] with the same PSF, noise and metadata (views, no copy).

        Not validated again: every check of a valid exposure holds for its cutouts, and
        MetaDetection takes hundreds of them per exposure (the PSF checks cost more than the
        slicing).
        """
        var = self.variance
        out = object.__new__(Exposure)
        out.__dict__.update(self.__dict__)
        out.image = self.image[y0:y1, x0:x1]
        out.variance = var if np.ndim(var) == 0 else var[y0:y1, x0:x1]
        out.mask = None if self.mask is None else self.mask[y0:y1, x0:x1]
        out.truth = None
        return out

    # -- validation ---------------------------------------------------------------------
    def validate(self, source: str = "Exposure") -> None:
        """Raise ExposureError naming the problem; ``source`` (e.g. a file name) prefixes it."""

        def fail(msg):
            raise ExposureError(f"{source}: {msg}")

        if self.image.ndim != 2 or self.image.size == 0:
            fail(f"IMAGE must be a non-empty 2-d array, got shape {self.image.shape}")
        if self.mask is not None and self.mask.shape != self.image.shape:
            fail(f"MASK shape {self.mask.shape} differs from IMAGE shape {self.image.shape}")
        good = self.good_pixels()
        bad = ~np.isfinite(self.image) & good
        if bad.any():
            yx = np.argwhere(bad)[0]
            fail(f"{int(bad.sum())} non-finite IMAGE pixels outside the mask "
                 f"(first at row {yx[0]}, column {yx[1]}); mask them (MASK != 0) or fix them")
        if np.ndim(self.variance) == 0:
            if not (np.isfinite(self.variance) and self.variance > 0):
                fail(f"noise variance must be positive and finite, got {self.variance}")
        else:
            if self.variance.shape != self.image.shape:
                fail(f"VARIANCE shape {self.variance.shape} differs from IMAGE shape "
                     f"{self.image.shape}")
            v = self.variance[good]
            if not (np.all(np.isfinite(v)) and np.all(v > 0)):
                fail("VARIANCE must be positive and finite on every unmasked pixel")
        if not good.any():
            fail("no usable pixels (every pixel is masked or has no positive finite variance)")
        if isinstance(self.zero_point, (bool, np.bool_)) or \
                not isinstance(self.zero_point, (int, float, np.number)) or \
                not np.isfinite(self.zero_point):
            fail(f"zero point (ZP) must be a finite number of magnitudes, got "
                 f"{self.zero_point!r}; it has no default")
        if not (np.isfinite(self.pixel_scale) and self.pixel_scale > 0):
            fail(f"PIXSCALE must be positive, got {self.pixel_scale}")
        if not (np.isfinite(self.psf_pixel_scale) and self.psf_pixel_scale > 0):
            fail(f"PSF PIXSCALE must be positive, got {self.psf_pixel_scale}")
        if self.psf_pixel_scale > self.pixel_scale * (1 + 1e-9):
            fail(f"PSF pixel scale {self.psf_pixel_scale} arcsec is coarser than the image's "
                 f"{self.pixel_scale} arcsec; the PSF must be sampled at least as finely")
        p = self.psf_image
        if p.ndim != 2 or p.shape[0] % 2 == 0 or p.shape[1] % 2 == 0:
            fail(f"PSF image must be 2-d with odd sizes, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            fail("PSF image has non-finite pixels")
        total = p.sum()
        if not abs(total - 1.0) < 1e-3:
            fail(f"PSF image must have unit sum, got {total:.6g}")
        fwhm_pix = psf_fwhm_arcsec(p, self.psf_pixel_scale) / self.pixel_scale
        lo, hi = PSF_FWHM_RANGE_PIX
        if not lo <= fwhm_pix <= hi:
            fail(f"PSF FWHM is {fwhm_pix:.3g} image pixels (PSF PIXSCALE "
                 f"{self.psf_pixel_scale:g}, image PIXSCALE {self.pixel_scale:g} arcsec), outside "
                 f"the plausible {lo}-{hi}; check the two pixel scales")
        if self.wcs is not None:
            from bsm_ml.wcs import WCSError, check_wcs
            try:
                check_wcs(self.wcs, self.image.shape, "IMAGE WCS")
            except WCSError as err:
                fail(str(err))
        dx, dy = psf_centroid_offset(p)
        if not (abs(dx) < PSF_CENTRE_TOLERANCE_PIX and abs(dy) < PSF_CENTRE_TOLERANCE_PIX):
            fail(f"PSF image is off-centre by (dx, dy) = ({dx:.3f}, {dy:.3f}) PSF pixels; "
                 f"its light centroid must lie on the central pixel (docs/method.md section 10)")
        m = self.psf_model
        if not isinstance(m, PSFModel):
            fail(f"psf_model must be a bsm_ml.psfmodel.PSFModel, got {type(m).__name__}")
        if not m.pixel_scale <= self.pixel_scale * (1 + 1e-9):
            fail(f"PSF model pixel scale {m.pixel_scale} arcsec is coarser than the image's "
                 f"{self.pixel_scale} arcsec")

    # -- I/O ----------------------------------------------------------------------------
    def write(self, path) -> None:
        write_exposure(self, path)

    @classmethod
    def read(cls, path) -> "Exposure":
        return read_exposure(path)


def _header_value(value):
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def write_exposure(exposure: Exposure, path) -> None:
    """Write ``exposure`` to a FITS file atomically (temporary file, then rename)."""
    from astropy.io import fits
    from astropy.table import Table

    path = Path(path)
    primary = fits.PrimaryHDU()
    h = primary.header
    h["PIXSCALE"] = (float(exposure.pixel_scale), "arcsec per pixel")
    h["ZP"] = (float(exposure.zero_point), "magnitude zero point")
    h["NOISESIG"] = (exposure.noise_sigma, "per-pixel noise sigma (counts)")
    for key, name in _HEADER_KEYS.items():
        if name in exposure.meta and exposure.meta[name] is not None:
            h[key] = _header_value(exposure.meta[name])
    extra = {k: v for k, v in exposure.meta.items() if k not in _HEADER_KEYS.values()}
    for k, v in extra.items():
        # Further metadata (PSF parameters and the like) as HIERARCH cards; scalars only.
        if isinstance(v, (str, bool, int, float, np.number, np.bool_)):
            h[f"HIERARCH BSM {k.upper()}"] = _header_value(v)
    image_hdu = fits.ImageHDU(exposure.image, name="IMAGE")
    if exposure.wcs is not None:
        image_hdu.header.update(exposure.wcs.to_header(relax=True))
    hdus = [primary, image_hdu]
    hdus.append(fits.ImageHDU(exposure.variance_map(), name="VARIANCE"))
    if exposure.mask is not None:
        hdus.append(fits.ImageHDU(exposure.mask.astype(np.int32), name="MASK"))
    psf = fits.ImageHDU(exposure.psf_image, name="PSF")
    psf.header["PIXSCALE"] = (float(exposure.psf_pixel_scale), "arcsec per PSF pixel")
    hdus.append(psf)
    model = exposure.psf_model
    if isinstance(model, PSFExModel):
        hdus.append(fits.BinTableHDU(data=model.hdu.data, header=model.hdu.header,
                                     name="PSF_MODEL"))
    elif not model.is_constant:
        raise ExposureError(f"{path}: a {type(model).__name__} cannot be stored in an exposure "
                            "file (only PSFEx models can); keep its own file and pass --psf")
    if exposure.truth is not None:
        hdus.append(fits.BinTableHDU(Table.from_pandas(exposure.truth), name="TRUTH"))
    with atomic_path(path) as tmp:
        fits.HDUList(hdus).writeto(tmp, overwrite=True)


def hdu_array(hdul, hdu, source: str, dtype=np.float64) -> np.ndarray:
    """The data of HDU ``hdu`` (name or index) as a 2-d array; errors name file and HDU.

    A truncated file fails here (astropy reads the data lazily), not in a later reshape.
    """
    try:
        data = hdul[hdu].data
    except KeyError:
        raise ExposureError(f"{source}: no HDU {hdu!r}") from None
    except Exception as err:  # truncated or damaged data: astropy raises several types
        raise ExposureError(f"{source}[{hdu}]: data cannot be read ({one_line(err)})") from err
    if data is None or np.ndim(data) != 2:
        raise ExposureError(f"{source}[{hdu}]: expected a 2-d image, got "
                            f"{'no data' if data is None else f'shape {np.shape(data)}'}")
    if np.issubdtype(dtype, np.integer) and not np.issubdtype(data.dtype, np.integer):
        # A bit mask stored as floats is read exactly only if every value is an integer; a
        # cast would truncate anything else (a weight map given as the mask: all good pixels).
        bad = ~np.isfinite(data) | (data != np.round(data))
        if bad.any():
            yx = np.argwhere(bad)[0]
            raise ExposureError(f"{source}[{hdu}]: a bit mask must hold integers; this "
                                f"{data.dtype.name} HDU has {int(bad.sum())} non-integer or "
                                f"non-finite values (first {float(data[tuple(yx)]):g} at row "
                                f"{yx[0]}, column {yx[1]}): is it a weight or variance map?")
    return np.array(data, dtype=dtype)


def open_fits(path):
    """astropy HDUList of ``path`` (verified); ExposureError naming the file if unreadable."""
    from astropy.io import fits

    path = Path(path)
    if not path.exists():
        raise ExposureError(f"{path}: no such file")
    try:
        hdul = fits.open(path, memmap=False)
        hdul.verify("exception")
    except Exception as err:  # astropy raises several types for damaged files
        raise ExposureError(f"{path}: not a readable FITS file ({one_line(err)})") from err
    return hdul


def variance_from_maps(image_shape, variance=None, weight=None, source: str = "exposure",
                       masked=None):
    """Per-pixel variance and the no-data map from a VARIANCE or a WEIGHT (inverse variance) map.

    Both must have the image's shape. WEIGHT: w > 0 gives 1 / w, w == 0 marks a pixel without
    data, w < 0 is an error. VARIANCE: v > 0 (finite) is used, v == 0 or +inf marks a pixel
    without data, v < 0 or NaN is an error. ``masked`` (optional boolean map of the pixels the
    mask marks bad): a non-finite value there marks a pixel without data, as a NaN science
    pixel under the mask does (LSST-style NO_DATA pixels are NaN in both). Returns (variance
    map with 1.0 on no-data pixels, boolean no-data map).
    """
    name, arr = ("WEIGHT", weight) if variance is None else ("VARIANCE", variance)
    if arr.shape != tuple(image_shape):
        raise ExposureError(f"{source}: {name} shape {arr.shape} differs from IMAGE shape "
                            f"{tuple(image_shape)}")
    if name == "WEIGHT":
        bad = ~np.isfinite(arr) | (arr < 0)
        no_data = arr == 0
    else:
        bad = np.isnan(arr) | (arr < 0)
        no_data = (arr == 0) | np.isposinf(arr)
    if masked is not None:
        under_mask = ~np.isfinite(arr) & masked
        no_data, bad = no_data | under_mask, bad & ~under_mask
    if bad.any():
        yx = np.argwhere(bad)[0]
        raise ExposureError(f"{source}: {name} has {int(bad.sum())} negative or non-finite "
                            f"pixels outside the mask (first at row {yx[0]}, column {yx[1]})")
    with np.errstate(divide="ignore"):
        var = 1.0 / arr if name == "WEIGHT" else arr
    # A copy only when needed: a large exposure's maps dominate MetaDetection's peak memory.
    return (np.where(no_data, 1.0, var) if no_data.any() else var), no_data


def read_exposure(path) -> Exposure:
    """Read an exposure file (docs/formats.md layout); errors name the file, HDU and key.

    No silent defaults: the primary header must give PIXSCALE and ZP, the PSF HDU its own
    PIXSCALE (an oversampled PSF read at the image scale would be several times too large).
    VARIANCE, WEIGHT and MASK must have the image's shape; pixels without data (zero weight)
    are masked; an exposure without a usable pixel is an error.
    """
    from astropy.io import fits
    from astropy.table import Table

    path = Path(path)
    with open_fits(path) as hdul:
        names = {hdu.name for hdu in hdul}
        for required in ("IMAGE", "PSF"):
            if required not in names:
                raise ExposureError(f"{path}: missing HDU {required!r} (has {sorted(names)})")
        h = hdul[0].header
        img_header = hdul["IMAGE"].header
        key_source = f"{path} (primary HDU)"
        if "PIXSCALE" not in h and "PIXSCALE" in img_header:
            h, key_source = img_header, f"{path}[IMAGE]"
        pixel_scale = header_number(h, "PIXSCALE", key_source)
        zero_point = header_number(hdul[0].header, "ZP", f"{path} (primary HDU)")
        image = hdu_array(hdul, "IMAGE", str(path))
        mask = None
        if "MASK" in names:
            mask = hdu_array(hdul, "MASK", str(path), dtype=np.int64).astype(np.int32)
            if mask.shape != image.shape:
                raise ExposureError(f"{path}[MASK]: shape {mask.shape} differs from IMAGE "
                                    f"shape {image.shape}")
        if "VARIANCE" in names or "WEIGHT" in names:
            which = "VARIANCE" if "VARIANCE" in names else "WEIGHT"
            arr = hdu_array(hdul, which, str(path))
            variance, no_data = variance_from_maps(
                image.shape, **{which.lower(): arr}, source=f"{path}[{which}]",
                masked=None if mask is None else mask != 0)
        elif "NOISESIG" in hdul[0].header:
            variance = header_number(hdul[0].header, "NOISESIG", f"{path} (primary HDU)") ** 2
            no_data = None
        else:
            raise ExposureError(f"{path}: no VARIANCE or WEIGHT HDU and no NOISESIG header")
        if no_data is not None:
            # Zero-weight pixels carry no data: mask them rather than reject the file.
            if no_data.any():
                mask = np.zeros(image.shape, np.int32) if mask is None else mask.copy()
                mask[no_data] |= 1
            # Uniform noise is stored as a map; keep the scalar so files round-trip losslessly.
            if mask is None and np.all(variance == variance.flat[0]):
                variance = float(variance.flat[0])
        psf_image = hdu_array(hdul, "PSF", str(path))
        psf_scale = header_number(hdul["PSF"].header, "PIXSCALE", f"{path}[PSF]")
        wcs = None
        if "CTYPE1" in img_header:
            wcs = read_header_wcs(img_header, image.shape, f"{path}[IMAGE]")
        psf_model = None
        if "PSF_MODEL" in names:
            try:
                psf_model = PSFExModel(fits.BinTableHDU(data=hdul["PSF_MODEL"].data.copy(),
                                                        header=hdul["PSF_MODEL"].header.copy()),
                                       pixel_scale, source=f"{path}[PSF_MODEL]")
            except PSFModelError as err:
                raise ExposureError(str(err)) from None
            except Exception as err:  # damaged table data
                raise ExposureError(f"{path}[PSF_MODEL]: table cannot be read "
                                    f"({one_line(err)})") from err
        meta = {}
        for key, name in _HEADER_KEYS.items():
            if key in hdul[0].header:
                meta[name] = hdul[0].header[key]
        for key in hdul[0].header:
            if key.startswith("BSM "):
                meta[key[4:].lower()] = hdul[0].header[key]
        truth = None
        if "TRUTH" in names:
            try:
                truth = Table.read(hdul["TRUTH"]).to_pandas()
            except Exception as err:  # damaged table data
                raise ExposureError(f"{path}[TRUTH]: table cannot be read ({one_line(err)})") from err
    fields = dict(image=image, psf_image=psf_image, psf_pixel_scale=psf_scale,
                  pixel_scale=pixel_scale, variance=variance, zero_point=zero_point,
                  mask=mask, meta=meta, truth=truth, wcs=wcs,
                  psf_model=psf_model)
    try:
        return Exposure(**fields)
    except ExposureError as err:
        raise ExposureError(f"{path}: {str(err).split(': ', 1)[1]}") from None


def read_header_wcs(header, shape, source: str):
    """The astropy WCS of an image header, checked on the image (``bsm_ml.wcs.check_wcs``)."""
    import warnings

    from astropy.wcs import WCS

    from bsm_ml.wcs import WCSError, check_wcs
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # astropy's FITSFixedWarning about date keys etc.
            wcs = WCS(header, naxis=2)
    except Exception as err:  # astropy raises several types for broken WCS keys
        raise ExposureError(f"{source}: the header WCS cannot be read ({one_line(err)})") from err
    try:
        check_wcs(wcs, shape, source)
    except WCSError as err:
        raise ExposureError(str(err)) from None
    return wcs
