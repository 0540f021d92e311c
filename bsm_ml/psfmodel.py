"""The PSF model of an exposure: the effective PSF as a function of position.

docs/method.md section 12. Every model answers the same three questions:

``pixel_scale``
    arcsec per pixel of the PSF images it returns (finer than or equal to the exposure's).
``image_at(x, y)``
    the effective PSF (optics x pixel, the pixel included exactly once) at exposure position
    (x, y) -- x = column, y = row, 0-based exposure pixels (docs/method.md section 2) -- as an
    (n, n) float64 array of odd size, centred on its central pixel, with unit sum.
``validity``
    the :class:`ValidityBox` in exposure pixels where the model is defined. A position outside
    it is never extrapolated silently: ``image_at`` evaluates the model at the nearest point of
    the box (a constant continuation), warns once per model, and :meth:`PSFModel.extrapolated`
    tells callers which positions to flag (``FLAGS['PSF_EXTRAPOLATED']`` in catalogues).

Models
------
:class:`ConstantPSF`
    one image for the whole exposure (what the project's exposure files hold).
:class:`PSFExModel`
    a PSFEx ``.psf`` file, evaluated by GalSim's ``galsim.des.DES_PSFEx``. PSFEx works in FITS
    pixel coordinates (1-based: the centre of the first pixel is (1, 1)), so exposure position
    (x, y) is PSFEx position (x + 1, y + 1). The file's PSF is the effective PSF sampled every
    PSF_SAMP image pixels; it is returned at that sampling (``pixel_scale`` = PSF_SAMP x the
    image pixel scale) when PSF_SAMP <= 1, and otherwise drawn from GalSim's profile with
    ``method='no_pixel'`` at the image scale. The validity box is the range the polynomial was
    fitted on, POLZERO +- POLSCAL / 2 per axis (PSFEx sets POLZERO and POLSCAL to the centre and
    width of the range of its stars' positions), unless given explicitly.
:class:`PSFTable`
    PSF images at listed positions, nearest neighbour (the image of the closest listed
    position; no interpolation between images). File layout: an image HDU ``PSF`` holding a
    cube (n_psf, n, n) with header ``PIXSCALE`` (arcsec per PSF pixel), and a binary table
    ``POSITIONS`` with columns ``x``, ``y`` (0-based exposure pixels). The validity box is the
    bounding box of the positions, unless the ``PSF`` header gives VALIDX0, VALIDX1, VALIDY0,
    VALIDY1.

Writing PSFEx files: :func:`write_psfex` writes the documented PSFEx layout (one binary-table
row with the ``PSF_MASK`` cube of polynomial basis images, POLNAXIS = 2, POLNAME1/2 =
X_IMAGE/Y_IMAGE, POLGRP1/2 = 1, POLNGRP = 1, POLDEG1, POLZERO1/2, POLSCAL1/2, PSF_SAMP,
PSFNAXIS = 3, PSFAXIS1/2/3) with astropy; :func:`fit_psfex_basis` fits the basis to any
PSF function of position by least squares on a grid of positions.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np

from bsm_ml.atomic import atomic_path

__all__ = ["PSFModel", "PSFModelError", "ValidityBox", "ConstantPSF", "PSFExModel", "PSFTable",
           "read_psf_model", "read_psf_table", "write_psf_table", "write_psfex",
           "psfex_hdu", "fit_psfex_basis", "psfex_terms", "check_psf_image"]

#: Tolerance on the unit sum of a PSF image given by the user (a ConstantPSF or a table entry).
_UNIT_SUM_TOLERANCE = 1e-3


class PSFModelError(ValueError):
    """A PSF model or file that would give silently wrong PSFs."""


@dataclasses.dataclass(frozen=True)
class ValidityBox:
    """The x, y range (exposure pixels, 0-based, inclusive) where a PSF model is valid."""

    xmin: float = -np.inf
    xmax: float = np.inf
    ymin: float = -np.inf
    ymax: float = np.inf

    def contains(self, x, y):
        """True (per element) where (x, y) lies inside the box."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        return (x >= self.xmin) & (x <= self.xmax) & (y >= self.ymin) & (y <= self.ymax)

    def clamp(self, x: float, y: float) -> tuple[float, float]:
        """The point of the box nearest to (x, y)."""
        return (float(np.clip(x, self.xmin, self.xmax)), float(np.clip(y, self.ymin, self.ymax)))


def check_psf_image(image, where: str, *, normalise: bool) -> np.ndarray:
    """A PSF image as float64 (unit sum if ``normalise``), or PSFModelError naming ``where``.

    Rejects non-2-d or even-sized arrays, non-finite pixels and a non-positive total flux (a
    PSF model evaluating to zero or negative flux at some position). Without ``normalise``
    the sum must already be 1 within 1e-3.
    """
    p = np.asarray(image, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] % 2 == 0 or p.shape[1] % 2 == 0:
        raise PSFModelError(f"{where}: PSF image must be 2-d with odd sizes, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise PSFModelError(f"{where}: PSF image has {int((~np.isfinite(p)).sum())} non-finite "
                            "pixels")
    total = p.sum()
    if not total > 0:
        raise PSFModelError(f"{where}: PSF has zero or negative flux ({total:.6g})")
    if normalise:
        return p / total
    if not abs(total - 1.0) < _UNIT_SUM_TOLERANCE:
        raise PSFModelError(f"{where}: PSF image must have unit sum, got {total:.6g}")
    return p


class PSFModel:
    """Base class: the effective PSF as a function of exposure position (module docstring).

    Subclasses set ``pixel_scale``, ``validity`` and ``source`` and implement ``_evaluate(x, y)``
    (a position inside the box; returns a checked, unit-sum image).
    """

    pixel_scale: float
    validity: ValidityBox = ValidityBox()
    source: str = "PSF model"
    #: True when ``image_at`` returns the same image everywhere (MetaDetection then builds one
    #: MetaCalibration operator per exposure).
    is_constant: bool = False
    #: The sum of a user's PSF image before :func:`read_psf_model` rescaled it to 1 (None when
    #: nothing was rescaled), so that the rescaling can be reported.
    input_sum: float | None = None
    _CACHE_SIZE = 256

    def image_at(self, x: float, y: float) -> np.ndarray:
        """The effective PSF at exposure position (x, y): odd, centred, unit-sum float64.

        Outside :attr:`validity` the model is evaluated at the nearest point of the box, with a
        warning (once per model); flag such positions with :meth:`extrapolated`. The returned
        array is shared with a cache: do not modify it.
        """
        x, y = float(x), float(y)
        if not np.isfinite(x) or not np.isfinite(y):
            raise PSFModelError(f"{self.source}: PSF requested at non-finite position ({x}, {y})")
        inside = bool(self.validity.contains(x, y))
        if not inside:
            if not getattr(self, "_warned", False):
                b = self.validity
                warnings.warn(f"{self.source}: PSF requested at (x, y) = ({x:.1f}, {y:.1f}), "
                              f"outside the model's validity box x in [{b.xmin:g}, {b.xmax:g}], "
                              f"y in [{b.ymin:g}, {b.ymax:g}]; using the PSF at the nearest "
                              "valid position and flagging PSF_EXTRAPOLATED", stacklevel=2)
                self._warned = True
            x, y = self.validity.clamp(x, y)
        cache = self.__dict__.setdefault("_cache", {})
        key = (x, y)
        if key not in cache:
            if len(cache) >= self._CACHE_SIZE:
                cache.pop(next(iter(cache)))
            image = self._evaluate(x, y)
            image.setflags(write=False)
            cache[key] = image
        return cache[key]

    def extrapolated(self, x, y) -> np.ndarray:
        """True (per element) where (x, y) lies outside :attr:`validity`."""
        return ~self.validity.contains(x, y)

    def basis_images(self) -> np.ndarray | None:
        """The basis images B_k, (n_terms, n, n) float64 at :attr:`pixel_scale`, of a model
        whose effective PSF is a linear combination of them: ``image_at(x, y)`` is
        sum_k c_k B_k / sum_k c_k sum(B_k) with c = :meth:`coefficients` (docs/method.md 12).
        None (the default) for a model that is not such a combination."""
        return None

    def coefficients(self, x: float, y: float) -> np.ndarray:
        """The coefficients c_k(x, y) of :meth:`basis_images` at exposure position (x, y),
        before the unit-sum normalisation; outside :attr:`validity` those of the nearest point
        of the box, as ``image_at`` uses."""
        if self.basis_images() is None:
            raise PSFModelError(f"{self.source}: this PSF model has no basis images")
        return self._coefficients(*self.validity.clamp(float(x), float(y)))

    def _coefficients(self, x: float, y: float) -> np.ndarray:
        raise NotImplementedError

    def _evaluate(self, x: float, y: float) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self):
        return f"{type(self).__name__}({self.source!r}, pixel_scale={self.pixel_scale})"


class ConstantPSF(PSFModel):
    """One effective-PSF image (odd, centred, unit sum) at ``pixel_scale`` arcsec per pixel,
    valid everywhere."""

    is_constant = True

    def __init__(self, image, pixel_scale: float, source: str = "constant PSF"):
        self.source = source
        if not (np.isfinite(pixel_scale) and pixel_scale > 0):
            raise PSFModelError(f"{source}: PSF pixel scale must be positive, got {pixel_scale}")
        self.pixel_scale = float(pixel_scale)
        self.image = np.array(check_psf_image(image, source, normalise=False))   # own copy
        self.image.setflags(write=False)

    def image_at(self, x: float, y: float) -> np.ndarray:
        return self.image


def _open_fits(path):
    """``fits.open`` that raises PSFModelError for a file astropy finds truncated (it only
    warns, and the missing rows then fail later with an unrelated message)."""
    from astropy.io import fits

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        hdul = fits.open(path, memmap=False)
        hdul.readall()
    for w in caught:
        if "truncated" in str(w.message):
            hdul.close()
            raise PSFModelError(f"{path}: truncated FITS file ({w.message})")
    return hdul


# -- PSFEx ----------------------------------------------------------------------------------

def psfex_terms(u, v, degree: int) -> np.ndarray:
    """PSFEx polynomial terms at scaled positions (u, v) = ((x - POLZERO) / POLSCAL, ...):
    u^i v^j ordered by j then i with i + j <= degree (1, u, u^2, ..., v, u v, ..., v^degree),
    the order of the PSF_MASK cube (and of ``DES_PSFEx.getPSFArray``). Shape (n_terms, ...)."""
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    return np.stack([u**i * v**j for j in range(degree + 1) for i in range(degree + 1 - j)])


_PSFEX_REQUIRED = ("POLNAXIS", "POLNAME1", "POLNAME2", "POLZERO1", "POLZERO2", "POLSCAL1",
                   "POLSCAL2", "POLNGRP", "POLGRP1", "POLGRP2", "POLDEG1", "PSFNAXIS",
                   "PSFAXIS1", "PSFAXIS2", "PSFAXIS3", "PSF_SAMP")


def _check_psfex_header(hdu, where: str) -> None:
    """One-line errors for a PSFEx HDU that DES_PSFEx would misread or reject with a
    traceback (docs/method.md section 12: POLGRP / POLDEG name the dependencies)."""
    h = hdu.header
    missing = [k for k in _PSFEX_REQUIRED if k not in h]
    if missing:
        raise PSFModelError(f"{where}: not a PSFEx PSF file, header lacks {missing}")
    if "PSF_MASK" not in hdu.columns.names:
        raise PSFModelError(f"{where}: not a PSFEx PSF file, no PSF_MASK column")
    n1, n2 = str(h["POLNAME1"]), str(h["POLNAME2"])
    if (h["POLNAXIS"] != 2 or not (n1.startswith("X") and n1.endswith("IMAGE"))
            or not (n2.startswith("Y") and n2.endswith("IMAGE"))):
        raise PSFModelError(f"{where}: unsupported PSFEx polynomial layout: POLNAXIS="
                            f"{h['POLNAXIS']}, POLNAME1={n1!r}, POLNAME2={n2!r} (supported: "
                            "the two axes X*_IMAGE, Y*_IMAGE)")
    if h["POLNGRP"] != 1 or h["POLGRP1"] != 1 or h["POLGRP2"] != 1:
        raise PSFModelError(f"{where}: unsupported PSFEx polynomial layout: POLNGRP="
                            f"{h['POLNGRP']}, POLGRP1={h['POLGRP1']}, POLGRP2={h['POLGRP2']} "
                            "(supported: one group holding x and y)")
    deg = h["POLDEG1"]
    if not (isinstance(deg, (int, np.integer)) and 0 <= deg <= 10):
        raise PSFModelError(f"{where}: unsupported PSFEx polynomial degree POLDEG1={deg!r} "
                            "(supported: 0-10)")
    n_terms = (deg + 1) * (deg + 2) // 2
    if h["PSFNAXIS"] != 3 or h["PSFAXIS3"] != n_terms:
        raise PSFModelError(f"{where}: PSFEx cube layout PSFNAXIS={h['PSFNAXIS']}, PSFAXIS3="
                            f"{h['PSFAXIS3']} does not match POLDEG1={deg} ({n_terms} terms)")
    for key in ("POLSCAL1", "POLSCAL2", "PSF_SAMP"):
        if not (np.isfinite(h[key]) and h[key] > 0):
            raise PSFModelError(f"{where}: PSFEx {key} must be positive, got {h[key]}")
    shape = np.shape(hdu.data["PSF_MASK"])
    if len(hdu.data) < 1 or shape[1:] != (n_terms, h["PSFAXIS2"], h["PSFAXIS1"]):
        raise PSFModelError(f"{where}: PSF_MASK has shape {shape}, the header says "
                            f"({n_terms}, {h['PSFAXIS2']}, {h['PSFAXIS1']})")


class PSFExModel(PSFModel):
    """A PSFEx ``.psf`` model read with ``galsim.des.DES_PSFEx`` (module docstring).

    Parameters
    ----------
    path : str or Path, or an astropy BinTableHDU (e.g. the PSF_MODEL HDU of an exposure file)
        The PSFEx file; its first extension holds the model.
    image_pixel_scale : float
        Arcsec per pixel of the exposure the model describes (PSF_SAMP is in its pixels).
    validity : ValidityBox, optional
        Where the model holds; default POLZERO +- POLSCAL / 2 (converted to 0-based pixels).
    source : str, optional
        Name used in messages (default: the path).
    """

    def __init__(self, path, image_pixel_scale: float, validity: ValidityBox | None = None,
                 source: str | None = None):
        import galsim.des
        from astropy.io import fits

        if isinstance(path, (str, Path)):
            self.source = source or str(path)
            if not Path(path).exists():
                raise PSFModelError(f"{self.source}: no such PSFEx file")
            try:
                with _open_fits(path) as hdul:
                    if len(hdul) < 2:
                        raise PSFModelError(f"{self.source}: not a PSFEx PSF file (no extension "
                                            "HDU with the model)")
                    hdu = hdul[1]
                    hdu = fits.BinTableHDU(data=hdu.data.copy(), header=hdu.header.copy()) \
                        if isinstance(hdu, fits.BinTableHDU) else hdu
            except PSFModelError:
                raise
            except Exception as err:  # astropy raises several types for damaged files
                raise PSFModelError(f"{self.source}: not a readable PSFEx FITS file "
                                    f"({type(err).__name__}: {err})") from None
        else:
            hdu = path
            self.source = source or "PSFEx HDU"
        if not isinstance(hdu, fits.BinTableHDU):
            raise PSFModelError(f"{self.source}: not a PSFEx PSF file (first extension is not "
                                "a binary table)")
        try:
            _check_psfex_header(hdu, self.source)
        except PSFModelError:
            raise
        except Exception as err:  # truncated data: astropy fails when the rows are read
            raise PSFModelError(f"{self.source}: truncated or damaged PSFEx file "
                                f"({type(err).__name__}: {err})") from None
        if not (np.isfinite(image_pixel_scale) and image_pixel_scale > 0):
            raise PSFModelError(f"{self.source}: image pixel scale must be positive, got "
                                f"{image_pixel_scale}")
        try:
            self.psfex = galsim.des.DES_PSFEx(hdu)
        except Exception as err:
            raise PSFModelError(f"{self.source}: GalSim cannot read this PSFEx model "
                                f"({type(err).__name__}: {str(err).splitlines()[0]})") from None
        h = hdu.header
        self.hdu = hdu
        self.image_pixel_scale = float(image_pixel_scale)
        self.psf_samp = float(h["PSF_SAMP"])
        self.degree = int(h["POLDEG1"])
        self.shape = (int(h["PSFAXIS2"]), int(h["PSFAXIS1"]))
        # PSF_SAMP <= 1 and an odd stamp: the file's own samples are the effective PSF.
        # Otherwise (coarser or even-sized) GalSim's profile is drawn at the image scale.
        self._direct = self.psf_samp <= 1 and self.shape[0] % 2 == 1 and self.shape[1] % 2 == 1
        if self._direct:
            self.pixel_scale = self.psf_samp * self.image_pixel_scale
            self._draw_size = None
        else:
            self.pixel_scale = self.image_pixel_scale * min(self.psf_samp, 1.0)
            n = int(np.ceil(max(self.shape) * self.psf_samp / min(self.psf_samp, 1.0)))
            self._draw_size = n + 1 - n % 2
        if validity is None:
            # POLZERO / POLSCAL are the centre and width of the stars' range (FITS pixels).
            hx, hy = 0.5 * float(h["POLSCAL1"]), 0.5 * float(h["POLSCAL2"])
            zx, zy = float(h["POLZERO1"]) - 1.0, float(h["POLZERO2"]) - 1.0
            validity = ValidityBox(zx - hx, zx + hx, zy - hy, zy + hy)
        self.validity = validity

    def basis_images(self) -> np.ndarray | None:
        """The PSF_MASK cube as GalSim reads it (float64, read-only) when the file's samples
        are the effective PSF (PSF_SAMP <= 1, odd stamp); None otherwise (the PSF is then
        drawn from GalSim's profile at the image scale)."""
        if not self._direct:
            return None
        if "_basis" not in self.__dict__:
            basis = np.array(self.psfex.basis, dtype=np.float64)
            basis.setflags(write=False)
            self._basis = basis
        return self._basis

    def _coefficients(self, x: float, y: float) -> np.ndarray:
        # DES_PSFEx.getPSFArray's polynomial terms at FITS (1-based) position (x + 1, y + 1).
        p = self.psfex
        return psfex_terms((x + 1.0 - p.x_zero) / p.x_scale, (y + 1.0 - p.y_zero) / p.y_scale,
                           int(p.fit_order))

    def _evaluate(self, x: float, y: float) -> np.ndarray:
        import galsim

        pos = galsim.PositionD(x + 1.0, y + 1.0)    # FITS (1-based) pixel coordinates
        where = f"{self.source} at (x, y) = ({x:.1f}, {y:.1f})"
        if self._direct:
            # getPSFArray's sum, in float64 (GalSim rounds it to float32): the image is then
            # exactly linear in the basis, which the cells' MetaCalibration transforms use.
            image = np.tensordot(self._coefficients(x, y), self.basis_images(), 1)
        else:
            total = float(np.sum(self.psfex.getPSFArray(pos)))
            if not total > 0:  # GalSim would renormalise a negative PSF to flux 1
                raise PSFModelError(f"{where}: PSF has zero or negative flux ({total:.6g})")
            n = self._draw_size
            scale = self.pixel_scale / self.image_pixel_scale    # image coordinates
            # PSFEx centres its model on sample w // 2 of each axis (SExtractor's and PSFEx's
            # vignet_resample: xc = w / 2), half a sample past the true centre of an even
            # axis, where GalSim's InterpolatedImage puts the profile's origin.
            ny, nx = self.shape
            half = 0.5 * self.psf_samp                            # image pixels
            profile = self.psfex.getPSF(pos).shift(-half * (1 - nx % 2), -half * (1 - ny % 2))
            image = profile.drawImage(nx=n, ny=n, scale=scale, method="no_pixel").array
        return check_psf_image(image, where, normalise=True)


def psfex_hdu(basis, *, poly_zero, poly_scale, psf_samp: float, degree: int,
              extra_header: dict | None = None):
    """The PSFEx binary-table HDU (extension name PSF_DATA) of a polynomial PSF model.

    Parameters
    ----------
    basis : (n_terms, n, n) array
        The PSF_MASK cube: the PSF at scaled position (u, v) is sum_k basis[k] t_k(u, v) with
        the terms of :func:`psfex_terms`; stored as float32, as PSFEx does.
    poly_zero, poly_scale : (2,) floats
        POLZERO1/2 and POLSCAL1/2 in FITS (1-based) pixel coordinates: u = (x_fits - zero) /
        scale. PSFEx sets them to the centre and width of the fitted range.
    psf_samp : float
        PSF_SAMP: image pixels per PSF pixel (0.2 for a 5x oversampled PSF).
    degree : int
        POLDEG1.
    """
    from astropy.io import fits

    basis = np.asarray(basis, dtype=np.float32)
    n_terms = (degree + 1) * (degree + 2) // 2
    if basis.ndim != 3 or basis.shape[0] != n_terms:
        raise PSFModelError(f"psfex_hdu: basis shape {basis.shape} does not fit degree "
                            f"{degree} ({n_terms} terms)")
    col = fits.Column(name="PSF_MASK", format=f"{basis.size}E", dim=str(basis.shape[::-1]),
                      array=basis[None])
    hdu = fits.BinTableHDU.from_columns([col], name="PSF_DATA")
    h = hdu.header
    h["LOADED"] = (0, "number of loaded sources (bsm-ml: none)")
    h["ACCEPTED"] = (0, "number of accepted sources")
    h["POLNAXIS"] = (2, "number of context parameters")
    h["POLGRP1"] = (1, "polynomial group for this context parameter")
    h["POLNAME1"] = ("X_IMAGE", "name of this context parameter")
    h["POLZERO1"] = (float(poly_zero[0]), "offset value for this context parameter")
    h["POLSCAL1"] = (float(poly_scale[0]), "scale value for this context parameter")
    h["POLGRP2"] = (1, "polynomial group for this context parameter")
    h["POLNAME2"] = ("Y_IMAGE", "name of this context parameter")
    h["POLZERO2"] = (float(poly_zero[1]), "offset value for this context parameter")
    h["POLSCAL2"] = (float(poly_scale[1]), "scale value for this context parameter")
    h["POLNGRP"] = (1, "number of polynomial groups")
    h["POLDEG1"] = (int(degree), "polynomial degree for this group")
    h["PSF_FWHM"] = (0.0, "PSF FWHM in image pixels (not computed)")
    h["PSF_SAMP"] = (float(psf_samp), "sampling step of the PSF data (image pixels)")
    h["PSFNAXIS"] = (3, "dimensionality of the PSF data")
    h["PSFAXIS1"] = (int(basis.shape[2]), "number of element along this axis")
    h["PSFAXIS2"] = (int(basis.shape[1]), "number of element along this axis")
    h["PSFAXIS3"] = (int(basis.shape[0]), "number of element along this axis")
    for k, v in (extra_header or {}).items():
        h[k] = v
    return hdu


def write_psfex(path, basis, **kwargs) -> Path:
    """Write a PSFEx ``.psf`` file (primary HDU + :func:`psfex_hdu`) atomically."""
    from astropy.io import fits

    path = Path(path)
    with atomic_path(path) as tmp:
        fits.HDUList([fits.PrimaryHDU(), psfex_hdu(basis, **kwargs)]).writeto(tmp, overwrite=True)
    return path


def fit_psfex_basis(psf_at, box: ValidityBox, degree: int, n_nodes: int | None = None):
    """Least-squares PSFEx basis of a PSF function of position.

    Parameters
    ----------
    psf_at : callable (x, y) -> (n, n) array
        The PSF at 0-based exposure position (x, y).
    box : ValidityBox (finite)
        Range of the fit; POLZERO / POLSCAL are its centre and width (FITS coordinates).
    degree : int
        Polynomial degree.
    n_nodes : int, optional
        Nodes per axis (a Chebyshev grid over the box, which keeps the fit error uniform);
        default degree + 2.

    Returns
    -------
    (basis, poly_zero, poly_scale): the arguments of :func:`psfex_hdu`.
    """
    n_nodes = n_nodes or degree + 2
    zero = np.array([(box.xmin + box.xmax) / 2 + 1.0, (box.ymin + box.ymax) / 2 + 1.0])
    scale = np.array([box.xmax - box.xmin, box.ymax - box.ymin])
    if not np.all(np.isfinite(scale) & (scale > 0)):
        raise PSFModelError(f"fit_psfex_basis: the box must be finite and non-empty, got {box}")
    nodes = 0.5 * np.cos(np.pi * (np.arange(n_nodes) + 0.5) / n_nodes)[::-1]   # in [-1/2, 1/2]
    uu, vv = [a.ravel() for a in np.meshgrid(nodes, nodes)]
    images = np.stack([psf_at(zero[0] - 1.0 + u * scale[0], zero[1] - 1.0 + v * scale[1])
                       for u, v in zip(uu, vv)])
    design = psfex_terms(uu, vv, degree).T                       # (n_nodes^2, n_terms)
    coef, *_ = np.linalg.lstsq(design, images.reshape(len(uu), -1), rcond=None)
    return coef.reshape((-1,) + images.shape[1:]), zero, scale


# -- PSF table ------------------------------------------------------------------------------

class PSFTable(PSFModel):
    """PSF images at listed positions; the image of the nearest listed position is returned.

    Parameters
    ----------
    images : (n_psf, n, n) array
        Effective PSFs (odd size, centred; each is normalised to unit sum).
    positions : (n_psf, 2) array
        (x, y) of each image, 0-based exposure pixels.
    pixel_scale : float
        Arcsec per PSF pixel.
    validity : ValidityBox, optional
        Default: the bounding box of ``positions``.
    """

    def __init__(self, images, positions, pixel_scale: float, validity: ValidityBox | None = None,
                 source: str = "PSF table"):
        from scipy.spatial import cKDTree

        self.source = source
        images = np.asarray(images, dtype=np.float64)
        positions = np.asarray(positions, dtype=np.float64)
        if images.ndim != 3 or len(images) == 0:
            raise PSFModelError(f"{source}: PSF cube must have shape (n_psf, n, n), got "
                                f"{images.shape}")
        if positions.shape != (len(images), 2) or not np.all(np.isfinite(positions)):
            raise PSFModelError(f"{source}: positions must be {len(images)} finite (x, y) pairs, "
                                f"got shape {positions.shape}")
        if not (np.isfinite(pixel_scale) and pixel_scale > 0):
            raise PSFModelError(f"{source}: PSF pixel scale must be positive, got {pixel_scale}")
        self.images = np.stack([check_psf_image(im, f"{source} (PSF {i} at (x, y) = "
                                                f"({positions[i, 0]:g}, {positions[i, 1]:g}))",
                                                normalise=True)
                                for i, im in enumerate(images)])
        self.positions = positions
        self.pixel_scale = float(pixel_scale)
        self.is_constant = len(images) == 1
        self.validity = validity or ValidityBox(positions[:, 0].min(), positions[:, 0].max(),
                                                positions[:, 1].min(), positions[:, 1].max())
        self._tree = cKDTree(positions)

    def _evaluate(self, x: float, y: float) -> np.ndarray:
        return self.images[int(self._tree.query([x, y])[1])].copy()


def write_psf_table(path, images, positions, pixel_scale: float,
                    validity: ValidityBox | None = None) -> Path:
    """Write a PSF table file (module docstring layout) atomically."""
    from astropy.io import fits
    from astropy.table import Table

    path = Path(path)
    cube = fits.ImageHDU(np.asarray(images, dtype=np.float64), name="PSF")
    cube.header["PIXSCALE"] = (float(pixel_scale), "arcsec per PSF pixel")
    if validity is not None:
        for key, v in zip(("VALIDX0", "VALIDX1", "VALIDY0", "VALIDY1"),
                          (validity.xmin, validity.xmax, validity.ymin, validity.ymax)):
            cube.header[key] = float(v)
    pos = np.asarray(positions, dtype=np.float64)
    table = fits.BinTableHDU(Table({"x": pos[:, 0], "y": pos[:, 1]}), name="POSITIONS")
    with atomic_path(path) as tmp:
        fits.HDUList([fits.PrimaryHDU(), cube, table]).writeto(tmp, overwrite=True)
    return path


def _header_pixscale(header, where: str, default):
    """The header's PIXSCALE as a positive float (``default`` if absent); a string or another
    non-number is an error naming ``where`` and the key, never converted or ignored."""
    if "PIXSCALE" not in header:
        return default
    value = header["PIXSCALE"]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)) \
            or not (np.isfinite(value) and value > 0):
        raise PSFModelError(f"{where}: header key PIXSCALE must be a positive number of arcsec, "
                            f"got {value!r}")
    return float(value)


def read_psf_table(path, psf_pixel_scale: float | None = None) -> PSFTable:
    """Read a PSF table file; PIXSCALE from the PSF header, else ``psf_pixel_scale``."""

    path = Path(path)
    try:
        with _open_fits(path) as hdul:
            names = [h.name for h in hdul]
            for need in ("PSF", "POSITIONS"):
                if need not in names:
                    raise PSFModelError(f"{path}: PSF table file lacks HDU {need!r} (has "
                                        f"{names})")
            h = hdul["PSF"].header
            images = np.array(hdul["PSF"].data, dtype=np.float64)
            cols = hdul["POSITIONS"].columns.names
            if "x" not in cols or "y" not in cols:
                raise PSFModelError(f"{path}: HDU POSITIONS needs columns x and y, has {cols}")
            positions = np.column_stack([np.asarray(hdul["POSITIONS"].data["x"], float),
                                         np.asarray(hdul["POSITIONS"].data["y"], float)])
    except PSFModelError:
        raise
    except Exception as err:
        raise PSFModelError(f"{path}: not a readable PSF table file ({type(err).__name__}: "
                            f"{err})") from None
    scale = _header_pixscale(h, f"{path}[PSF]", psf_pixel_scale)
    if scale is None:
        raise PSFModelError(f"{path}: HDU PSF has no PIXSCALE header and no PSF pixel scale was "
                            "given (--psf-pixel-scale); it is never assumed")
    validity = None
    if all(k in h for k in ("VALIDX0", "VALIDX1", "VALIDY0", "VALIDY1")):
        validity = ValidityBox(h["VALIDX0"], h["VALIDX1"], h["VALIDY0"], h["VALIDY1"])
    return PSFTable(images, positions, float(scale), validity, source=str(path))


# -- reading any PSF specification ---------------------------------------------------------


def _split_hdu(spec: str):
    """'file.fits[HDU]' -> (path, HDU name or index, or None)."""
    if spec.endswith("]") and "[" in spec:
        path, hdu = spec[:-1].rsplit("[", 1)
        return path, (int(hdu) if hdu.lstrip("-").isdigit() else hdu)
    return spec, None


def read_psf_model(spec, *, image_pixel_scale: float, psf_pixel_scale: float | None = None
                   ) -> PSFModel:
    """A PSF model from a specification.

    ``spec`` is a :class:`PSFModel` (returned as is), a 2-d array (a :class:`ConstantPSF`;
    needs ``psf_pixel_scale``), or a file name, optionally with an HDU as ``FILE[HDU]``:

    - a PSFEx file (a binary table with a PSF_MASK column) -> :class:`PSFExModel`;
    - a file with HDUs PSF (a cube) and POSITIONS -> :class:`PSFTable`;
    - a 2-d image (the primary HDU, the HDU named PSF, or the one given) -> :class:`ConstantPSF`,
      with PIXSCALE from its header or ``psf_pixel_scale`` (an error if neither: the PSF
      pixel scale is never assumed to be the image's).

    A 2-d image is normalised to unit sum (survey PSF images are often peak-normalised) and
    must be centred (its light centroid on the central pixel). ``image_pixel_scale`` is the
    exposure's (arcsec per pixel; PSFEx's PSF_SAMP is in its pixels).
    """
    from astropy.io import fits

    if isinstance(spec, PSFModel):
        return spec
    if isinstance(spec, np.ndarray):
        if psf_pixel_scale is None:
            raise PSFModelError("PSF array: psf_pixel_scale is required")
        return ConstantPSF(check_psf_image(spec, "PSF array", normalise=True), psf_pixel_scale)
    path, hdu_key = _split_hdu(str(spec))
    if not Path(path).exists():
        raise PSFModelError(f"{path}: no such PSF file")
    try:
        with _open_fits(path) as hdul:
            names = [h.name for h in hdul]
            if hdu_key is not None:
                try:
                    hdu = hdul[hdu_key]
                except (KeyError, IndexError):
                    raise PSFModelError(f"{path}: no HDU {hdu_key!r} (has {names})") from None
            elif "PSF" in names and "POSITIONS" in names:
                hdu = None      # a PSF table
            else:
                hdu = next((h for h in hdul if isinstance(h, fits.BinTableHDU)
                            and "PSF_MASK" in h.columns.names), None)
                if hdu is None:
                    hdu = hdul["PSF"] if "PSF" in names else next(
                        (h for h in hdul if h.data is not None and np.ndim(h.data) == 2), None)
                if hdu is None:
                    raise PSFModelError(f"{path}: no PSFEx table, PSF table or 2-d PSF image "
                                        f"(HDUs {names})")
            if hdu is None:
                kind = "table"
            elif isinstance(hdu, fits.BinTableHDU):
                if "PSF_MASK" not in hdu.columns.names:
                    raise PSFModelError(f"{path}[{hdu.name}]: a binary table without a PSF_MASK "
                                        "column is not a PSFEx model")
                kind = "psfex"
                hdu = fits.BinTableHDU(data=hdu.data.copy(), header=hdu.header.copy())
            else:
                kind = "image"
                data = None if hdu.data is None else np.array(hdu.data, dtype=np.float64)
                header = hdu.header.copy()
                hdu_name = hdu.name or "PRIMARY"
    except PSFModelError:
        raise
    except Exception as err:
        raise PSFModelError(f"{path}: not a readable PSF file ({type(err).__name__}: "
                            f"{err})") from None
    if kind == "table":
        return read_psf_table(path, psf_pixel_scale)
    if kind == "psfex":
        return PSFExModel(hdu, image_pixel_scale, source=str(spec))
    where = f"{path}[{hdu_name}]"
    if data is None or data.ndim != 2:
        raise PSFModelError(f"{where}: expected a 2-d PSF image, got shape "
                            f"{None if data is None else data.shape}")
    scale = _header_pixscale(header, where, psf_pixel_scale)
    if scale is None:
        raise PSFModelError(f"{where}: the PSF image has no PIXSCALE header and no PSF pixel "
                            "scale was given (--psf-pixel-scale); it is never assumed to be "
                            "the image's")
    image = check_psf_image(data, where, normalise=True)
    from bsm_ml.exposure import PSF_CENTRE_TOLERANCE_PIX, psf_centroid_offset

    dx, dy = psf_centroid_offset(image)
    if not (abs(dx) < PSF_CENTRE_TOLERANCE_PIX and abs(dy) < PSF_CENTRE_TOLERANCE_PIX):
        raise PSFModelError(f"{where}: PSF image is off-centre by (dx, dy) = ({dx:.3f}, "
                            f"{dy:.3f}) PSF pixels (docs/method.md section 10)")
    model = ConstantPSF(image, float(scale), source=where)
    total = float(data.sum())
    model.input_sum = total if abs(total - 1.0) >= _UNIT_SUM_TOLERANCE else None
    return model
