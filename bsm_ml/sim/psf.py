"""Simulated PSFs (docs/method.md section 6) and the effective-PSF image stored with an exposure.

Profiles (all in arcsec, before the pixel):

- ``airy``: Euclid-like, wavelength 800 nm, diameter 1.2 m, obscuration 0.3;
- ``moffat``: ground-based, beta = 2, FWHM 0.7";
- ``double_moffat``: an ellipticity gradient: a core Moffat with 0.8 x the FWHM and 70% of the flux,
  sheared by g = eps, plus a wing Moffat with 1.4 x the FWHM and 30% of the flux, sheared by
  g = -eps (the same |eps| rotated by 90 degrees);
- ``gaussian``: FWHM 0.2" (the case where KSB is nearly exact).

Anisotropy: a PSF "with ellipticity eps" is the round profile sheared by g = (e1, e2) (docs/method.md
section 2); ``size_scale`` dilates it (R^2 scales by size_scale^2).

The stored PSF image is the EFFECTIVE PSF (optics convolved with the image pixel, the pixel
entering exactly once; docs/method.md section 10): ``Convolve(psf, Pixel(pixel_scale))`` drawn with
``method='no_pixel'`` at ``pixel_scale / oversampling``, odd size, centred on the central pixel,
normalised to unit sum. Sampled at every ``oversampling``-th pixel from the centre it equals the
image-scale drawing ``psf.drawImage(scale=pixel_scale)`` (up to the normalisation).
"""

from __future__ import annotations

import dataclasses
import functools

import galsim
import numpy as np

__all__ = ["PSF_KINDS", "PSFSpec", "effective_psf_image", "draw_finite", "psf_wing_bound",
           "PSF_GSPARAMS", "PSFVariation", "VARIATION_TERMS", "varying_psf_model"]

PSF_KINDS = ("airy", "moffat", "double_moffat", "gaussian")

#: Accurate settings for drawing the stored PSF image (done once per exposure).
#: folding_threshold 2e-3 gives pixel errors of 6e-6 of the peak for the Euclid Airy against a
#: 4x tighter reference, in 0.2 s (1e-3: 7e-7 in 1 s).
PSF_GSPARAMS = galsim.GSParams(folding_threshold=2e-3, maxk_threshold=1e-5,
                               kvalue_accuracy=1e-6, maximum_fft_size=16384)


@dataclasses.dataclass(frozen=True)
class PSFSpec:
    """Parameters of one simulated PSF.

    Parameters
    ----------
    kind : str
        One of ``PSF_KINDS``.
    e1, e2 : float
        Ellipticity (shear-like; the profile is the round one sheared by g = (e1, e2)). For
        ``double_moffat`` this is the core's; the wing has (-e1, -e2).
    size_scale : float
        Dilation of the profile (1 = the nominal size).
    fwhm_arcsec : float
        FWHM of the Moffat (and, scaled by 0.8 / 1.4, of the double Moffat's components) or of the
        Gaussian; unused for the Airy.
    beta : float
        Moffat index.
    lam_nm, diam_m, obscuration : float
        Airy parameters.
    """

    kind: str
    e1: float = 0.0
    e2: float = 0.0
    size_scale: float = 1.0
    fwhm_arcsec: float = 0.7
    beta: float = 2.0
    lam_nm: float = 800.0
    diam_m: float = 1.2
    obscuration: float = 0.3

    def __post_init__(self):
        if self.kind not in PSF_KINDS:
            raise ValueError(f"unknown PSF kind {self.kind!r}; choose one of {PSF_KINDS}")
        if not (np.isfinite(self.size_scale) and self.size_scale > 0):
            raise ValueError(f"psf_size_scale must be positive, got {self.size_scale}")
        if not np.hypot(self.e1, self.e2) < 1:
            raise ValueError(f"PSF ellipticity |(e1, e2)| = |({self.e1}, {self.e2})| must be < 1")

    def with_sign(self, sign: int) -> "PSFSpec":
        """The psf_sign variant: ellipticity multiplied by ``sign`` (+1 or -1)."""
        return dataclasses.replace(self, e1=sign * self.e1, e2=sign * self.e2)

    def with_model_error(self, delta_e1=0.0, delta_e2=0.0, delta_r2=0.0) -> "PSFSpec":
        """A wrong PSF model: ellipticity + (delta_e1, delta_e2) and R^2 -> R^2 (1 + delta_r2).

        R^2 = P11 + P22 scales with the square of the dilation, so the size error is a dilation
        by sqrt(1 + delta_r2) of the profile before the pixel.
        """
        if not 1 + delta_r2 > 0:
            raise ValueError(f"psf_model_delta_r2 must be > -1, got {delta_r2}")
        return dataclasses.replace(self, e1=self.e1 + delta_e1, e2=self.e2 + delta_e2,
                                   size_scale=self.size_scale * np.sqrt(1 + delta_r2))

    def round_profile(self, gsparams=None) -> galsim.GSObject:
        """The profile before shear and dilation (for double_moffat: the sum, unsheared)."""
        return self._build(0.0, 0.0, gsparams)

    def galsim(self, gsparams=None) -> galsim.GSObject:
        """The (anisotropic, dilated) optical PSF as a GalSim object, unit flux, no pixel."""
        return self._build(self.e1, self.e2, gsparams).dilate(self.size_scale)

    def components(self, gsparams=None):
        """The double Moffat's (core, wing) sheared components (one item for other kinds)."""
        if self.kind != "double_moffat":
            return [self.galsim(gsparams)]
        core, wing = self._double_moffat_parts(gsparams)
        return [core.shear(g1=self.e1, g2=self.e2).dilate(self.size_scale),
                wing.shear(g1=-self.e1, g2=-self.e2).dilate(self.size_scale)]

    def _double_moffat_parts(self, gsparams):
        core = galsim.Moffat(beta=self.beta, fwhm=0.8 * self.fwhm_arcsec, flux=0.7,
                             gsparams=gsparams)
        wing = galsim.Moffat(beta=self.beta, fwhm=1.4 * self.fwhm_arcsec, flux=0.3,
                             gsparams=gsparams)
        return core, wing

    def _build(self, e1, e2, gsparams):
        if self.kind == "airy":
            base = galsim.Airy(lam=self.lam_nm, diam=self.diam_m, obscuration=self.obscuration,
                               scale_unit=galsim.arcsec, gsparams=gsparams)
        elif self.kind == "moffat":
            base = galsim.Moffat(beta=self.beta, fwhm=self.fwhm_arcsec, gsparams=gsparams)
        elif self.kind == "gaussian":
            base = galsim.Gaussian(fwhm=self.fwhm_arcsec, gsparams=gsparams)
        else:
            core, wing = self._double_moffat_parts(gsparams)
            return galsim.Sum(core.shear(g1=e1, g2=e2), wing.shear(g1=-e1, g2=-e2))
        return base.shear(g1=e1, g2=e2)

    def meta(self, prefix: str = "psf_") -> dict:
        """Scalar parameters for the exposure metadata (the ellipticity has its own keys)."""
        return {f"{prefix}{k}": v for k, v in dataclasses.asdict(self).items()
                if k not in ("e1", "e2")}


def effective_psf_image(psf: galsim.GSObject, pixel_scale: float, oversampling: int,
                        stamp_size: int) -> np.ndarray:
    """The effective PSF (pixel included once) as an odd, centred, unit-sum array.

    Parameters
    ----------
    psf : GSObject
        Optical PSF, no pixel.
    pixel_scale : float
        Image pixel scale in arcsec (the pixel that is convolved in).
    oversampling : int
        The PSF image is sampled at ``pixel_scale / oversampling``.
    stamp_size : int
        Width in image pixels; the array has ``stamp_size * oversampling`` pixels, plus one if
        that is even, so that the PSF centre falls on the central pixel.
    """
    if int(oversampling) != oversampling or oversampling < 1:
        raise ValueError(f"oversampling must be a positive integer, got {oversampling}")
    if int(stamp_size) != stamp_size or stamp_size < 3:
        raise ValueError(f"psf_stamp_size must be an integer >= 3, got {stamp_size}")
    n = int(stamp_size) * int(oversampling)
    n += 1 - n % 2
    eff = galsim.Convolve(psf, galsim.Pixel(pixel_scale, gsparams=PSF_GSPARAMS),
                          gsparams=PSF_GSPARAMS)
    img = draw_finite(eff, galsim.ImageD(n, n, scale=pixel_scale / oversampling),
                      method="no_pixel").array
    return img / img.sum()


def draw_finite(profile: galsim.GSObject, image: galsim.Image, **kwargs) -> galsim.Image:
    """``profile.drawImage(image=image, **kwargs)``, redrawn where GalSim returns NaN pixels.

    GalSim's (2.8) obscured Airy has NaN Fourier values in a narrow ring (for obscuration 0.3 at
    |k| = 0.47697 of the cut-off, relative width ~1e-8); a sheared and dilated Airy puts an FFT
    grid point in it about once in a few hundred PSFs (seen for e = (0.0534, -0.0546), size
    scale 0.998), and the whole drawing is NaN. A larger FFT does not help (its grid contains
    the old points), so the profile is redrawn dilated by 1 + 1e-7, 1e-6, then 1e-5 (R^2 changed
    by at most 2e-5, below GalSim's 1e-5-of-the-peak drawing accuracy of the PSF at
    PSF_GSPARAMS), which moves the ring off the grid. Raises ValueError if all stay non-finite.
    """
    profile.drawImage(image=image, **kwargs)
    for nudge in (1e-7, 1e-6, 1e-5):
        if np.isfinite(image.array).all():
            return image
        profile.dilate(1 + nudge).drawImage(image=image, **kwargs)
    if not np.isfinite(image.array).all():
        raise ValueError(f"GalSim drew non-finite pixels for {profile!r}, also dilated by up "
                         "to 1 + 1e-5")
    return image


def psf_wing_bound(spec: PSFSpec, pixel_scale: float, r_max_arcsec: float):
    """Upper bound on the PSF light one image pixel receives at distance >= rho.

    Returns ``(rho, frac)``: increasing radii in arcsec and the largest fraction of the PSF flux
    that any image pixel whose centre lies at least ``rho`` from the PSF centre can receive,
    non-increasing. A source of flux F truncated at radius t then puts less than F * frac(rho)
    into any pixel beyond t + rho, which sizes the drawing stamps (scene.py).

    The bound is built from each round component's radial profile: a shear g shrinks no radius
    by more than sqrt((1 - |g|) / (1 + |g|)) and a dilation s scales radii by s and surface
    brightness by 1 / s^2; a pixel reaches half a diagonal closer to the centre than its own
    centre; the components' bounds add.
    """
    fine = pixel_scale / 20.0                       # resolves the Airy rings (period ~1.4 px)
    r = np.arange(0.0, r_max_arcsec + fine, fine)
    total = np.zeros_like(r)
    if spec.kind == "double_moffat":
        parts = spec._double_moffat_parts(None)
    else:
        parts = [spec.round_profile()]
    e = np.hypot(spec.e1, spec.e2)
    shrink = np.sqrt((1 - e) / (1 + e)) / spec.size_scale
    for prof in parts:
        sb = np.array([prof.xValue(galsim.PositionD(ri, 0.0)) for ri in r * shrink])
        total += np.maximum.accumulate(sb[::-1])[::-1] / spec.size_scale**2
    # 1.05: margin for ring peaks between the radial samples.
    return r + pixel_scale / np.sqrt(2), 1.05 * total * pixel_scale**2


#: Monomials of the PSF variation, in the scaled field coordinates u, v (module doc).
VARIATION_TERMS = ("x", "y", "xx", "xy", "yy")
VARIATION_QUANTITIES = ("e1", "e2", "size")


@dataclasses.dataclass(frozen=True)
class PSFVariation:
    """A PSF varying smoothly across the field (docs/method.md sections 6, 12).

    With u = (x - x_c) / (n - 1) and v = (y - y_c) / (n - 1) (0-based pixels, image centre
    (x_c, y_c), width n: u, v run from -1/2 to +1/2), the PSF at (x, y) is the base PSF with

        e1(x, y) = e1_0 + poly_e1(u, v),    e2(x, y) = e2_0 + poly_e2(u, v),
        size_scale(x, y) = size_scale_0 (1 + poly_size(u, v)),

    each ``poly`` = c_x u + c_y v + c_xx u^2 + c_xy u v + c_yy v^2 (a linear gradient and a
    quadratic pattern). Example: e1 from -0.06 to +0.06 across the field is ``e1: {x: 0.12}``
    with ``psf_e1: 0``. The psf_sign variant flips every ellipticity term (the whole pattern).

    Parameters
    ----------
    e1, e2, size : tuple of (term, coefficient) pairs, terms from ``VARIATION_TERMS``.
    """

    e1: tuple = ()
    e2: tuple = ()
    size: tuple = ()

    @classmethod
    def from_dict(cls, d, source: str = "psf_variation") -> "PSFVariation | None":
        """From the SimConfig mapping ``{e1: {x: .., xx: ..}, e2: {...}, size: {...}}``;
        None for an empty or missing mapping (a constant PSF)."""
        if not d:
            return None
        if not isinstance(d, dict):
            raise ValueError(f"{source}: must be a mapping of {list(VARIATION_QUANTITIES)} to "
                             f"{{term: coefficient}}, got {d!r}")
        unknown = set(d) - set(VARIATION_QUANTITIES)
        if unknown:
            raise ValueError(f"{source}: unknown quantity {sorted(unknown)}; known "
                             f"{list(VARIATION_QUANTITIES)}")
        out = {}
        for q, terms in d.items():
            if not isinstance(terms, dict) or set(terms) - set(VARIATION_TERMS):
                raise ValueError(f"{source}: {q} must map terms {list(VARIATION_TERMS)} to "
                                 f"numbers, got {terms!r}")
            for t, c in terms.items():
                if isinstance(c, bool) or not isinstance(c, (int, float)) or not np.isfinite(c):
                    raise ValueError(f"{source}: {q}.{t} must be a finite number, got {c!r}")
            out[q] = tuple(sorted((t, float(c)) for t, c in terms.items() if c != 0))
        var = cls(**out)
        return var if (var.e1 or var.e2 or var.size) else None

    @staticmethod
    def _poly(terms, u, v):
        mono = {"x": u, "y": v, "xx": u * u, "xy": u * v, "yy": v * v}
        return sum(c * mono[t] for t, c in terms) if terms else 0.0 * u

    def spec_at(self, base: PSFSpec, x, y, image_size: int) -> PSFSpec:
        """The PSFSpec at pixel (x, y) of a field of width ``image_size``, from ``base`` (whose
        e1, e2, size_scale are the values at the centre)."""
        c = (image_size - 1) / 2.0
        u, v = (x - c) / (image_size - 1), (y - c) / (image_size - 1)
        return dataclasses.replace(base, e1=float(base.e1 + self._poly(self.e1, u, v)),
                                   e2=float(base.e2 + self._poly(self.e2, u, v)),
                                   size_scale=float(base.size_scale
                                                    * (1 + self._poly(self.size, u, v))))

    def with_sign(self, sign: int) -> "PSFVariation":
        """The psf_sign variant of the pattern (ellipticity terms times ``sign``)."""
        flip = lambda terms: tuple((t, sign * c) for t, c in terms)  # noqa: E731
        return dataclasses.replace(self, e1=flip(self.e1), e2=flip(self.e2))

    def extremes(self, base: PSFSpec, image_size: int) -> list[PSFSpec]:
        """The specs at the corners, edge midpoints and centre (where a quadratic pattern takes
        its extremes), for bounds such as the PSF wing extent."""
        ticks = (0.0, (image_size - 1) / 2.0, image_size - 1.0)
        return [self.spec_at(base, x, y, image_size) for x in ticks for y in ticks]


@functools.lru_cache(maxsize=8)
def varying_psf_model(base: PSFSpec, variation: PSFVariation, image_size: int,
                      pixel_scale: float, oversampling: int, stamp_size: int, degree: int):
    """The PSFEx model (``bsm_ml.psfmodel.PSFExModel``) of a varying simulated PSF.

    The effective PSF images (:func:`effective_psf_image`) of ``variation.spec_at(base, ...)``
    on a (degree + 2)^2 Chebyshev grid over the image are fitted by the PSFEx polynomial of
    ``degree`` in (x, y) (``bsm_ml.psfmodel.fit_psfex_basis``); PSF_SAMP = 1 / oversampling.
    Cached: the fields of a run share it. The fit reproduces the drawn PSF to ~1e-5 of its
    peak for the experiments' patterns at degree 4 (tests/test_sim_psf.py), about GalSim's own
    drawing accuracy at PSF_GSPARAMS.
    """
    from bsm_ml.psfmodel import PSFExModel, ValidityBox, fit_psfex_basis, psfex_hdu

    drawn = {}

    def psf_at(x, y):
        spec = variation.spec_at(base, x, y, image_size)
        if spec not in drawn:
            drawn[spec] = effective_psf_image(spec.galsim(), pixel_scale, oversampling,
                                              stamp_size)
        return drawn[spec]

    box = ValidityBox(0.0, image_size - 1.0, 0.0, image_size - 1.0)
    basis, zero, scale = fit_psfex_basis(psf_at, box, degree)
    hdu = psfex_hdu(basis, poly_zero=zero, poly_scale=scale, psf_samp=1.0 / oversampling,
                    degree=degree)
    return PSFExModel(hdu, image_pixel_scale=pixel_scale, source="simulated PSF model")
