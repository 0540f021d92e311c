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

__all__ = ["Exposure", "ExposureError", "read_exposure", "write_exposure", "psf_centroid_offset"]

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
        Magnitude zero point: flux = 10**(-0.4 (m - zero_point)).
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
    """

    image: np.ndarray
    psf_image: np.ndarray
    psf_pixel_scale: float
    pixel_scale: float
    variance: Any
    zero_point: float = 30.0
    mask: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)
    truth: pd.DataFrame | None = None
    psf_model: PSFModel | None = None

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
    hdus = [primary, fits.ImageHDU(exposure.image, name="IMAGE")]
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


def read_exposure(path) -> Exposure:
    """Read an exposure file (docs/formats.md layout); errors name the file and the HDU."""
    from astropy.io import fits
    from astropy.table import Table

    path = Path(path)
    if not path.exists():
        raise ExposureError(f"{path}: no such exposure file")
    try:
        hdul = fits.open(path, memmap=False)
        hdul.verify("exception")
    except Exception as err:  # astropy raises several types for damaged files
        raise ExposureError(f"{path}: not a readable FITS file ({err})") from err
    with hdul:
        names = {hdu.name for hdu in hdul}
        for required in ("IMAGE", "PSF"):
            if required not in names:
                raise ExposureError(f"{path}: missing HDU {required!r} (has {sorted(names)})")
        h = hdul[0].header
        pixel_scale = h.get("PIXSCALE", hdul["IMAGE"].header.get("PIXSCALE"))
        if pixel_scale is None:
            raise ExposureError(f"{path}: primary header has no PIXSCALE")
        image = np.array(hdul["IMAGE"].data, dtype=np.float64)
        if "VARIANCE" in names:
            variance = np.array(hdul["VARIANCE"].data, dtype=np.float64)
        elif "WEIGHT" in names:
            weight = np.array(hdul["WEIGHT"].data, dtype=np.float64)
            with np.errstate(divide="ignore"):
                variance = np.where(weight > 0, 1.0 / weight, np.inf)
        elif "NOISESIG" in h:
            variance = float(h["NOISESIG"]) ** 2
        else:
            raise ExposureError(f"{path}: no VARIANCE or WEIGHT HDU and no NOISESIG header")
        mask = np.array(hdul["MASK"].data, dtype=np.int32) if "MASK" in names else None
        if np.ndim(variance) == 2:
            # Zero-weight pixels carry no data: mask them rather than reject the file.
            no_data = ~np.isfinite(variance) | (variance <= 0)
            if no_data.any():
                mask = np.zeros(image.shape, np.int32) if mask is None else mask.copy()
                mask[no_data] |= 1
                variance = np.where(no_data, 1.0, variance)
            # Uniform noise is stored as a map; keep the scalar so files round-trip losslessly.
            if mask is None and np.all(variance == variance.flat[0]):
                variance = float(variance.flat[0])
        psf_image = np.array(hdul["PSF"].data, dtype=np.float64)
        psf_scale = hdul["PSF"].header.get("PIXSCALE", pixel_scale)
        psf_model = None
        if "PSF_MODEL" in names:
            try:
                psf_model = PSFExModel(fits.BinTableHDU(data=hdul["PSF_MODEL"].data.copy(),
                                                        header=hdul["PSF_MODEL"].header.copy()),
                                       float(pixel_scale), source=f"{path}[PSF_MODEL]")
            except PSFModelError as err:
                raise ExposureError(str(err)) from None
        meta = {}
        for key, name in _HEADER_KEYS.items():
            if key in h:
                meta[name] = h[key]
        for key in h:
            if key.startswith("BSM "):
                meta[key[4:].lower()] = h[key]
        truth = None
        if "TRUTH" in names:
            truth = Table.read(hdul["TRUTH"]).to_pandas()
    fields = dict(image=image, psf_image=psf_image, psf_pixel_scale=float(psf_scale),
                  pixel_scale=float(pixel_scale), variance=variance,
                  zero_point=float(h.get("ZP", 30.0)), mask=mask, meta=meta, truth=truth,
                  psf_model=psf_model)
    try:
        return Exposure(**fields)
    except ExposureError as err:
        raise ExposureError(f"{path}: {str(err).split(': ', 1)[1]}") from None
