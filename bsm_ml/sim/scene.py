"""Simulated fields: layouts, noise, shear, matched variants (docs/method.md sections 6, 10, 11).

One *field* is a set of galaxies at fixed positions with one pixel-noise realisation. It is drawn
in matched *variants* that share galaxies, positions and noise (docs/method.md section 6):

- ``shear_sign``: applied shear +g and -g (m from the difference, c from the sum);
- ``rotation``: every galaxy rotated by 90 degrees in place (its intrinsic polarisation flips
  sign, positions stay), so intrinsic shapes cancel;
- ``psf_sign``: PSF ellipticity +eps and -eps (the PSF-induced additive bias from the difference).

The variants present form a product: [shear_sign, rotation] gives 2 x 2 = 4 exposures, all three
give 8.

Geometry (docs/method.md section 2): pixel (i, j) is ``image[j, i]`` and its centre has coordinates
x = i, y = j (0-based, x = column). The image centre is ((nx - 1)/2, (ny - 1)/2); the shear acts
about it. The shear g = |g| (cos 2 phi, sin 2 phi) with phi = ``shear_angle_deg``; it always
shears the galaxies and, with ``lens_positions``, also maps their positions x -> A(g) x with
GalSim's shear matrix (off by default: in +g/-g pairs lensed positions move against the shared
noise and break the noise pairing, docs/method.md section 11).

Stars (``star_density_arcmin2`` > 0; off by default): point sources drawn through each
variant's PSF, neither lensed nor rotated (:func:`field_stars`); the truth table then lists
them after the galaxies with ``star`` True (docs/method.md 12).

Noise: sigma_pixel = pixel_scale * 10**(-0.4 (mu - ZP)) * noise_factor (docs/method.md section 2).

Drawing (the speed-critical part): each galaxy is a truncated Sersic (``SERSIC_TRUNC`` half-light
radii) convolved with the PSF and drawn by FFT on its own stamp, then added into the image. The
stamp half-width is the galaxy's extent plus the radius beyond which the PSF puts less than
``STAMP_TOLERANCE`` noise sigma into any pixel for the galaxy's flux (``psf.psf_wing_bound``), so
the light left out is below that level everywhere; see benchmarks/sim.md for the measured error.
"""

from __future__ import annotations

import dataclasses
import itertools

import galsim
import numpy as np
import pandas as pd

from ..exposure import Exposure
from ..parallel import single_threaded
from ..wcs import tan_wcs
from .population import Population, StarPopulation
from .psf import (
    PSFSpec,
    PSFVariation,
    draw_finite,
    effective_psf_image,
    psf_wing_bound,
    varying_psf_model,
)

__all__ = ["Setup", "SETUPS", "VARIANTS", "GSPARAMS_TIERS", "gsparams_index", "SERSIC_TRUNC", "STAMP_TOLERANCE",
           "simulate_field", "field_layout", "draw_galaxies", "stamp_half_widths",
           "fft_box_sizes",
           "field_stars", "draw_stars",
           "variant_list", "exposure_id"]


@dataclasses.dataclass(frozen=True)
class Setup:
    """An instrument: PSF family, pixel, noise and the default analysis choices.

    Parameters
    ----------
    name : str
    psf : PSFSpec
        The round nominal PSF (ellipticity and size scale are set per field).
    pixel_scale : float
        Arcsec per pixel.
    noise_mu : float
        Sky noise as a surface brightness, mag/arcsec^2 (1 sigma in 1 arcsec^2).
    sigma_w_arcsec : float
        Default weight width of the shape measurement (stored in the exposure metadata).
    oversampling : int
        Default sampling of the stored PSF image relative to the image pixels.
    psf_stamp_size : int
        Default width of the stored PSF image, image pixels.
    max_stamp_radius_arcsec : float
        Largest galaxy stamp half-width (bright galaxies' PSF wings are cut there).
    zero_point : float
        Magnitude zero point.
    """

    name: str
    psf: PSFSpec
    pixel_scale: float
    noise_mu: float
    sigma_w_arcsec: float
    oversampling: int
    psf_stamp_size: int
    max_stamp_radius_arcsec: float
    zero_point: float = 30.0

    def noise_sigma(self, noise_factor: float = 1.0) -> float:
        """Per-pixel noise sigma in counts: pixel_scale * 10**(-0.4 (mu - ZP)) * noise_factor."""
        return self.pixel_scale * 10 ** (-0.4 * (self.noise_mu - self.zero_point)) * noise_factor


#: The set-ups of docs/method.md section 6.
SETUPS = {
    "euclid": Setup("euclid", PSFSpec("airy"), pixel_scale=0.1, noise_mu=27.7,
                    sigma_w_arcsec=0.2, oversampling=5, psf_stamp_size=51,
                    max_stamp_radius_arcsec=12.8),
    "ground": Setup("ground", PSFSpec("moffat", fwhm_arcsec=0.7, beta=2.0), pixel_scale=0.2,
                    noise_mu=28.1, sigma_w_arcsec=0.6, oversampling=1, psf_stamp_size=41,
                    max_stamp_radius_arcsec=12.8),
    "ground_gradient": Setup("ground_gradient", PSFSpec("double_moffat", fwhm_arcsec=0.7,
                                                        beta=2.0),
                             pixel_scale=0.2, noise_mu=28.1, sigma_w_arcsec=0.6, oversampling=1,
                             psf_stamp_size=41, max_stamp_radius_arcsec=12.8),
    "gaussian": Setup("gaussian", PSFSpec("gaussian", fwhm_arcsec=0.2), pixel_scale=0.1,
                      noise_mu=27.7, sigma_w_arcsec=0.2, oversampling=5, psf_stamp_size=51,
                      max_stamp_radius_arcsec=6.4),
}

VARIANTS = ("shear_sign", "rotation", "psf_sign")

#: (ra, dec) in degrees of every simulated image's centre (its TAN WCS, ``wcs_rotation_deg``).
SKY_CENTRE_DEG = (150.0, 2.0)

#: Galaxy drawing settings, by flux in units of the noise sigma: (largest flux / sigma,
#: GSParams). The stamp (sized by STAMP_TOLERANCE) bounds the FFT box, so GalSim's own box-size
#: criterion (folding_threshold) may be loose. kvalue_accuracy sets the error of the Sersic
#: tables, which scales with flux (1e-5: 1.6e-2 sigma for an m = 20, n = 4 Euclid galaxy; 1e-7:
#: 1.7e-4 sigma); it costs only when a table is built (once per index and tier per process,
#: 20 ms at 1e-5, 180 ms at 1e-7), so faint galaxies use the cheap tables. benchmarks/sim.md.
GSPARAMS_TIERS = tuple(
    (max_snr, galsim.GSParams(folding_threshold=2e-2, maxk_threshold=1e-5, kvalue_accuracy=kacc,
                              maximum_fft_size=16384))
    for max_snr, kacc in ((250.0, 1e-5), (1500.0, 1e-6), (np.inf, 1e-7)))


def gsparams_index(flux_over_sigma) -> np.ndarray:
    """Index into GSPARAMS_TIERS for each galaxy flux (in units of the noise sigma)."""
    return np.searchsorted([t[0] for t in GSPARAMS_TIERS], flux_over_sigma, side="left")


#: Sersic profiles are truncated at this many half-light radii (the half-light radius is that of
#: the truncated profile). A fixed ratio lets every galaxy of one index share one GalSim table.
SERSIC_TRUNC = 4.5

#: Light a stamp may leave out, per pixel, in units of the noise sigma.
STAMP_TOLERANCE = 2e-4

_SERSIC_CACHE: dict = {}


def unit_sersic(n: float, gsparams: galsim.GSParams) -> galsim.Sersic:
    """Unit-flux, unit-half-light-radius truncated Sersic, one object per index (GalSim caches
    its lookup table on the object, so dilating this one is much cheaper than a new Sersic)."""
    key = (float(n), gsparams)
    if key not in _SERSIC_CACHE:
        _SERSIC_CACHE[key] = galsim.Sersic(n, half_light_radius=1.0, trunc=SERSIC_TRUNC,
                                           gsparams=gsparams)
    return _SERSIC_CACHE[key]


def variant_list(variants) -> list[tuple[int, bool, int]]:
    """(shear_sign, rotated, psf_sign) for every matched variant of a field, in file order."""
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        raise ValueError(f"variants: unknown {sorted(unknown)}; choose from {VARIANTS}")
    shear = (1, -1) if "shear_sign" in variants else (1,)
    rot = (False, True) if "rotation" in variants else (False,)
    psf = (1, -1) if "psf_sign" in variants else (1,)
    return list(itertools.product(shear, rot, psf))


def exposure_id(field_id: str, shear_sign: int, rotated: bool, psf_sign: int) -> str:
    """e.g. ``f000003_gp_r1_pm``: shear +g, rotated, PSF ellipticity -eps."""
    pm = {1: "p", -1: "m"}
    return f"{field_id}_g{pm[shear_sign]}_r{int(rotated)}_p{pm[psf_sign]}"


def field_layout(cfg, setup: Setup, population: Population, rng: np.random.Generator):
    """Galaxy positions (source plane, pixels) and intrinsic properties of one field.

    Grid (``layout == 'grid'`` or ``density_factor == 0``): one galaxy per grid cell of
    ``grid_spacing_arcsec`` centred on the image, random sub-pixel offsets uniform in
    [-0.5, 0.5) pixel, magnitudes down to ``grid_faint_mag_limit``. Random: a Poisson number
    of galaxies (mean density_factor x population density x area) uniform over the image widened
    by ``edge_margin_arcsec`` on each side (galaxies just outside put light in), magnitudes down
    to ``faint_mag_limit``.

    Returns a DataFrame with x, y (pixels, source plane) and the population columns.
    """
    n_pix = cfg.image_size
    p = setup.pixel_scale
    centre = (n_pix - 1) / 2.0
    if cfg.layout == "grid" or cfg.density_factor == 0:
        spacing = cfg.grid_spacing_arcsec / p
        n_side = max(int(n_pix // spacing), 1)
        ticks = centre + (np.arange(n_side) - (n_side - 1) / 2.0) * spacing
        gx, gy = np.meshgrid(ticks, ticks)
        n = gx.size
        x = gx.ravel() + rng.uniform(-0.5, 0.5, n)
        y = gy.ravel() + rng.uniform(-0.5, 0.5, n)
        faint = cfg.grid_faint_mag_limit
    else:
        margin = cfg.edge_margin_arcsec / p
        side = n_pix + 2 * margin
        area_arcmin2 = (side * p / 60.0) ** 2
        n = int(rng.poisson(cfg.density_factor * population.density() * area_arcmin2))
        x = rng.uniform(-margin, n_pix - 1 + margin, n)
        y = rng.uniform(-margin, n_pix - 1 + margin, n)
        faint = None
    gals = population.draw(n, rng, zero_point=setup.zero_point, faint_mag_limit=faint)
    gals.insert(0, "y", y)
    gals.insert(0, "x", x)
    return gals


def stamp_half_widths(gals: pd.DataFrame, psf, pixel_scale: float,
                      noise_sigma: float, max_radius_arcsec: float, max_shear: float = 0.0,
                      tolerance: float = STAMP_TOLERANCE) -> np.ndarray:
    """Half-width in pixels of each galaxy's square stamp (see the module doc).

    The galaxy's extent is its truncation radius stretched by its intrinsic ellipticity and by
    the largest applied shear; beyond it the PSF wings must fall below ``tolerance`` x
    ``noise_sigma`` per pixel for the galaxy's flux. ``psf``: a PSFSpec, or a list of them
    (a varying PSF: the bound is the largest of theirs).
    """
    specs = [psf] if isinstance(psf, PSFSpec) else list(psf)
    bounds = [psf_wing_bound(spec, pixel_scale, max_radius_arcsec) for spec in specs]
    rho = bounds[0][0]
    frac = np.max([b[1] for b in bounds], axis=0)
    e = np.hypot(gals["e1_int"], gals["e2_int"]).to_numpy()
    stretch = np.sqrt((1 + e) / (1 - e)) * np.sqrt((1 + max_shear) / (1 - max_shear))
    extent = SERSIC_TRUNC * gals["r_half_arcsec"].to_numpy() * stretch
    need = tolerance * noise_sigma / gals["flux"].to_numpy()
    idx = np.searchsorted(-frac, -need, side="left")
    wing = np.where(idx < rho.size, rho[np.minimum(idx, rho.size - 1)], max_radius_arcsec)
    half = np.ceil(np.minimum(extent + wing, max_radius_arcsec) / pixel_scale).astype(int) + 1
    return half


def fft_box_sizes(half_widths, gals: pd.DataFrame, psf, pixel_scale: float,
                  noise_sigma: float, max_radius_arcsec: float, max_shear: float,
                  tolerance: float) -> np.ndarray:
    """Smallest FFT box in pixels for each galaxy's stamp (``draw_galaxies(fft_sizes=...)``).

    An FFT drawing is periodic: a stamp pixel (within ``half_widths`` of the centre) also
    receives the light of the galaxy's copies one box width away, from at least
    box - half_width from their centres. A box of half_width + w, with w the stamp half-width
    of :func:`stamp_half_widths` at ``tolerance``, keeps each copy's light below ``tolerance``
    noise sigma in every stamp pixel (the nearest copies dominate; benchmarks/sim.md measures the
    sum). The other arguments are those of :func:`stamp_half_widths`.
    """
    wrap = stamp_half_widths(gals, psf, pixel_scale, noise_sigma, max_radius_arcsec,
                             max_shear=max_shear, tolerance=tolerance)
    return np.asarray(half_widths) + wrap


def field_stars(cfg, setup: Setup, rng: np.random.Generator) -> pd.DataFrame:
    """Stars of one field (``star_*`` keys of the config): x, y (pixels, uniform over the
    image), mag, flux. Empty, without any draw from ``rng``, when ``star_density_arcmin2`` is 0.

    Stars are not lensed, and the rotation variant leaves a point source unchanged, so every
    variant has the same stars; they take the PSF of the variant they are drawn in.
    """
    stars = StarPopulation(cfg.star_density_arcmin2, cfg.star_bright_mag, cfg.star_faint_mag,
                           cfg.star_slope)
    n_pix = cfg.image_size
    table = stars.draw((n_pix * setup.pixel_scale / 60.0) ** 2, rng, setup.zero_point)
    n = len(table)
    table.insert(0, "y", rng.uniform(-0.5, n_pix - 0.5, n) if n else np.empty(0))
    table.insert(0, "x", rng.uniform(-0.5, n_pix - 0.5, n) if n else np.empty(0))
    return table


def draw_stars(shape, stars: pd.DataFrame, half_widths, psf, pixel_scale: float,
               noise_sigma: float) -> np.ndarray:
    """Noiseless image of point sources: the PSF with each star's ``flux`` at (``x``, ``y``),
    pixel response included, on stamps of half-width ``half_widths`` pixels (as
    :func:`draw_galaxies`). ``psf``: one GSObject, or a sequence of one per star (the PSF at
    its position). Returns a (ny, nx) float64 array."""
    ny, nx = shape
    image = galsim.ImageD(galsim.BoundsI(0, nx - 1, 0, ny - 1), scale=pixel_scale)
    cols = [stars[c].to_numpy() for c in ("x", "y", "flux")]
    tiers = gsparams_index(cols[2] / noise_sigma)
    psfs = [psf] * len(stars) if isinstance(psf, galsim.GSObject) else list(psf)
    if len(psfs) != len(stars):
        raise ValueError(f"draw_stars: {len(psfs)} PSFs for {len(stars)} stars")
    for x, y, flux, h, tier, star_psf in zip(*cols, half_widths, tiers, psfs):
        ix, iy = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
        bounds = galsim.BoundsI(ix - h, ix + h, iy - h, iy + h)
        overlap = bounds & image.bounds
        if not overlap.isDefined():
            continue
        stamp = galsim.ImageD(bounds, scale=pixel_scale)
        draw_finite(star_psf.withGSParams(GSPARAMS_TIERS[tier][1]).withFlux(flux), stamp,
                    center=galsim.PositionD(x, y), method="auto")
        image[overlap] += stamp[overlap]
    return image.array


#: _draw_stamp calls GalSim's FFT drawing steps, which are internals of GalSim 2.8 that
#: tests/test_sim_scene.py pins bit for bit to its public drawImage; with any other GalSim the
#: stamps are drawn through drawImage itself (the same pixels, without the shared k-images).
GALSIM_DRAWING_STEPS_PINNED = tuple(int(v) for v in galsim.__version__.split(".")[:2]) == (2, 8)


def draw_galaxies(shape, gals: pd.DataFrame, half_widths, psf: galsim.GSObject,
                  pixel_scale: float, noise_sigma: float, shear=(0.0, 0.0),
                  fft_sizes=None) -> np.ndarray:
    """Noiseless image of the galaxies ``gals`` convolved with ``psf``, one stamp each.

    Each galaxy is the unit truncated Sersic of index ``sersic_n`` dilated to ``r_half_arcsec``,
    given ``flux``, sheared by its intrinsic (``e1_int``, ``e2_int``) and then by ``shear`` (the
    lensing shear), centred at image position (``x``, ``y``) in pixels (0-based). Stamps are
    squares of half-width ``half_widths`` pixels around the nearest pixel; the GalSim settings
    follow the flux in units of ``noise_sigma`` (GSPARAMS_TIERS). ``psf`` is one GSObject, or
    a sequence of one per galaxy (a PSF varying across the field, each galaxy drawn with the
    PSF at its own position). ``fft_sizes``: per galaxy, the smallest FFT box in pixels
    (:func:`fft_box_sizes`); None keeps GalSim's own box (at least ``minimum_fft_size``, 128).
    Each stamp is GalSim's FFT drawing (``drawImage(method='auto')``) with, for a constant PSF,
    the PSF's and the pixel's k-images computed once per FFT grid (:func:`_draw_stamp`).
    Returns a (ny, nx) float64 array.
    """
    ny, nx = shape
    image = galsim.ImageD(galsim.BoundsI(0, nx - 1, 0, ny - 1), scale=pixel_scale)
    cols = [gals[c].to_numpy() for c in
            ("x", "y", "flux", "r_half_arcsec", "sersic_n", "e1_int", "e2_int")]
    tiers = gsparams_index(cols[2] / noise_sigma)
    per_galaxy = not isinstance(psf, galsim.GSObject)
    if per_galaxy:
        psf_list = list(psf)
        if len(psf_list) != len(gals):
            raise ValueError(f"draw_galaxies: {len(psf_list)} PSFs for {len(gals)} galaxies")
    else:
        psfs = [psf.withGSParams(gs) for _, gs in GSPARAMS_TIERS]
    if fft_sizes is not None and len(fft_sizes) != len(gals):
        raise ValueError(f"draw_galaxies: {len(fft_sizes)} FFT sizes for {len(gals)} galaxies")
    pixels = [galsim.Pixel(scale=1.0, gsparams=gs) for _, gs in GSPARAMS_TIERS]
    wcs = galsim.PixelScale(pixel_scale)
    # k-images of the PSF and the pixel per (tier, FFT grid): the same for every galaxy drawn
    # on that grid when the PSF is constant. A varying PSF is drawn per galaxy.
    k_cache = None if per_galaxy else {}
    g1, g2 = shear
    for i, (x, y, flux, r_h, n, e1, e2, h, tier) in enumerate(zip(*cols, half_widths, tiers)):
        ix, iy = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
        bounds = galsim.BoundsI(ix - h, ix + h, iy - h, iy + h)
        overlap = bounds & image.bounds
        if not overlap.isDefined():
            continue
        gs = GSPARAMS_TIERS[tier][1]
        gal = unit_sersic(n, gs).dilate(r_h).withFlux(flux)
        gal = gal.shear(g1=e1, g2=e2).shear(g1=g1, g2=g2)
        p = psf_list[i].withGSParams(gs) if per_galaxy else psfs[tier]
        conv = galsim.Convolve(gal, p, gsparams=gs)
        box = None if fft_sizes is None else int(fft_sizes[i])
        stamp = None
        if GALSIM_DRAWING_STEPS_PINNED:
            stamp = _draw_stamp(conv, pixels[tier], wcs, int(h), (x - ix, y - iy), box,
                                None if k_cache is None else k_cache.setdefault(tier, {}))
        if stamp is None:
            # Another GalSim, or non-finite pixels (the Airy's NaN ring on this grid): GalSim's
            # public drawing with draw_finite's nudges, on the same FFT box.
            stamp = galsim.ImageD(bounds, scale=pixel_scale)
            if box is not None:
                conv = conv.withGSParams(minimum_fft_size=galsim.Image.good_fft_size(box))
            draw_finite(conv, stamp, center=galsim.PositionD(x, y), method="auto")
        else:
            stamp.setOrigin(ix - h, iy - h)
        image[overlap] += stamp[overlap]
    return image.array


def _draw_stamp(conv: galsim.Convolution, pixel: galsim.Pixel, wcs: galsim.PixelScale,
                half: int, offset, fft_size, k_cache) -> galsim.Image | None:
    """``conv`` drawn as ``drawImage(stamp, center=..., method='auto')`` draws it by FFT on a
    stamp of half-width ``half`` whose centre pixel is ``offset`` (pixels) from the profile's
    centre, with the same operations in the same order (GalSim 2.8: ``drawImage`` ->
    ``drawFFT``, ``Convolution._drawKImage``, ``Transformation._drawKImage``), so the pixels are
    identical bit for bit (tests/test_sim_scene.py), but:

    - the k-images of ``conv``'s second object (the PSF) and of the pixel are taken from
      ``k_cache`` (a dict, keyed by the FFT grid) when given, not recomputed per galaxy;
    - with ``fft_size``, the FFT box is at least that many pixels and GalSim's own lower
      bound (``minimum_fft_size``) does not apply; otherwise GalSim's box.

    Returns the stamp, bounds centred on (0, 0), or None if a pixel is not finite.
    """
    prof = wcs.profileToImage(conv, flux_ratio=1.0, offset=galsim.PositionD(*offset))
    full = galsim.Convolve(prof, pixel, gsparams=conv.gsparams)
    prof, pixel = full.obj_list
    gal, psf = prof.original.obj_list
    stamp = galsim.ImageD(galsim.BoundsI(-half, half, -half, half), scale=1.0)
    if fft_size is None:
        kimage, n_fft = full.drawFFT_makeKImage(stamp)
    else:
        # drawFFT_makeKImage's rules without minimum_fft_size.
        n_fft = galsim.Image.good_fft_size(max(full.getGoodImageSize(1.0), 2 * half + 1,
                                               fft_size))
        dk = 2.0 * np.pi / n_fft
        n_k = n_fft if n_fft * dk / 2 > full.maxk else int(np.ceil(full.maxk / dk)) * 2
        kimage = galsim.ImageCD(galsim.BoundsI(0, n_k // 2, -(n_k // 2), n_k // 2), scale=dk)
    jac = prof._jac
    gal._drawKImage(kimage, jac)
    key = (n_fft, kimage.bounds, kimage.scale)
    if k_cache is None or key not in k_cache:
        psf_k, pixel_k = kimage.copy(), kimage.copy()
        psf._drawKImage(psf_k, jac)
        pixel._drawKImage(pixel_k)
        if k_cache is None:
            k_cache = {}
        k_cache[key] = (psf_k.array, pixel_k.array)
    psf_k, pixel_k = k_cache[key]
    kimage.array[:, :] *= psf_k
    if prof._has_offset:
        galsim._galsim.ApplyKImagePhases(kimage._image, kimage.scale, 0, prof._dx, prof._dy,
                                         prof._flux_scaling)
    elif abs(prof._flux_scaling - 1.0) > prof.gsparams.kvalue_accuracy:
        kimage.array[:, :] *= prof._flux_scaling
    kimage.array[:, :] *= pixel_k
    full.drawFFT_finish(stamp, kimage, n_fft, False)
    return stamp if np.isfinite(stamp.array).all() else None


@single_threaded
def simulate_field(cfg, rng: np.random.Generator, field_id: str = "f000000",
                   seed: int | None = None, noise: bool = True) -> list[Exposure]:
    """Simulate every matched variant of one field.

    Parameters
    ----------
    cfg : SimConfig
        A resolved per-field config (every value a scalar; ``SimConfig.field_configs``).
    rng : np.random.Generator
        The only source of randomness: galaxies, positions, offsets and pixel noise, all shared
        by the variants.
    field_id : str
    seed : int, optional
        Recorded in the metadata (the seed ``rng`` was made from), for reproducing the field.
    noise : bool
        False gives the noiseless drawings of the same field (the noise is still drawn from
        ``rng``, so everything else is identical; the variance still describes the noise).

    Returns
    -------
    list of Exposure, in ``variant_list(cfg.variants)`` order, each with its truth table.
    """
    setup = SETUPS[cfg.setup]
    p = setup.pixel_scale
    shape = (cfg.image_size, cfg.image_size)
    sigma = setup.noise_sigma(cfg.noise_factor)
    oversampling = cfg.oversampling or setup.oversampling
    psf_stamp = cfg.psf_stamp_size or setup.psf_stamp_size
    sigma_w = cfg.sigma_w_arcsec or setup.sigma_w_arcsec
    population = Population(bright_mag_limit=cfg.bright_mag_limit,
                            faint_mag_limit=cfg.faint_mag_limit, faint_slope=cfg.faint_slope)
    gals = field_layout(cfg, setup, population, rng)
    noise_image = rng.standard_normal(shape) * sigma if noise else 0.0
    # Drawn after the galaxies and the noise, so switching stars on leaves both unchanged.
    stars = field_stars(cfg, setup, rng)
    base_psf = dataclasses.replace(setup.psf, e1=cfg.psf_e1, e2=cfg.psf_e2,
                                   size_scale=cfg.psf_size_scale)
    variation = PSFVariation.from_dict(cfg.psf_variation)
    # The +eps and -eps PSFs are rotations of each other (round base profile), so one wing
    # bound serves both, and every variant uses the same stamps.
    bound_psf = base_psf if variation is None else variation.extremes(base_psf, cfg.image_size)
    half = stamp_half_widths(gals, bound_psf, p, sigma, setup.max_stamp_radius_arcsec,
                             max_shear=abs(cfg.shear))
    fft_sizes = None if cfg.fft_wrap_tolerance is None else fft_box_sizes(
        half, gals, bound_psf, p, sigma, setup.max_stamp_radius_arcsec, abs(cfg.shear),
        cfg.fft_wrap_tolerance)
    if len(stars):
        star_half = stamp_half_widths(stars.assign(r_half_arcsec=0.0, e1_int=0.0, e2_int=0.0),
                                      base_psf if variation is None else
                                      variation.extremes(base_psf, cfg.image_size), p, sigma,
                                      setup.max_stamp_radius_arcsec)
    centre = (np.array(shape[::-1]) - 1) / 2.0
    phi = np.deg2rad(cfg.shear_angle_deg)
    g_unit = np.array([np.cos(2 * phi), np.sin(2 * phi)])
    # cos(90 deg) is 6e-17, not 0: a 45-degree shear must not look like a tiny g1.
    g_unit[np.abs(g_unit) < 1e-12] = 0.0

    wcs = tan_wcs(shape, p, ra_deg=SKY_CENTRE_DEG[0], dec_deg=SKY_CENTRE_DEG[1],
                  rotation_deg=cfg.wcs_rotation_deg)
    exposures = []
    psf_images = {}
    for shear_sign, rotated, psf_sign in variant_list(cfg.variants):
        g1, g2 = shear_sign * cfg.shear * g_unit
        # A round profile sheared by eps and rotated by 90 degrees is the profile sheared by -eps.
        rot = -1.0 if rotated else 1.0
        e1, e2 = rot * gals["e1_int"].to_numpy(), rot * gals["e2_int"].to_numpy()
        xy = np.stack([gals["x"].to_numpy(), gals["y"].to_numpy()]) - centre[:, None]
        if cfg.lens_positions:
            xy = galsim.Shear(g1=g1, g2=g2).getMatrix() @ xy
        xy = xy + centre[:, None]
        drawn = gals.assign(x=xy[0], y=xy[1], e1_int=e1, e2_int=e2)
        true_psf = base_psf.with_sign(psf_sign)
        model_psf = true_psf.with_model_error(cfg.psf_model_delta_e1, cfg.psf_model_delta_e2,
                                              cfg.psf_model_delta_r2)
        psf_model = None
        if variation is None:
            psf = star_psf = true_psf.galsim()
        else:
            # Each galaxy with the PSF at its own (drawn) position; the exposure's model is
            # the PSFEx fit of the model PSF (true one plus the model errors) across the field.
            # psf_image stays the model PSF at the centre, where the variation vanishes.
            signed = variation.with_sign(psf_sign)
            psf = [signed.spec_at(true_psf, x, y, cfg.image_size).galsim()
                   for x, y in zip(drawn["x"], drawn["y"])]
            star_psf = [signed.spec_at(true_psf, x, y, cfg.image_size).galsim()
                        for x, y in zip(stars["x"], stars["y"])]
            psf_model = varying_psf_model(model_psf, signed, int(cfg.image_size), float(p),
                                          int(oversampling), int(psf_stamp),
                                          int(cfg.psf_model_degree))
        image = draw_galaxies(shape, drawn, half, psf, p, sigma, shear=(g1, g2),
                              fft_sizes=fft_sizes) + noise_image
        if len(stars):
            image = image + draw_stars(shape, stars, star_half, star_psf, p, sigma)
        if model_psf not in psf_images:
            psf_images[model_psf] = effective_psf_image(model_psf.galsim(), p, oversampling,
                                                        psf_stamp)
        psf_image = psf_images[model_psf]
        eid = exposure_id(field_id, shear_sign, rotated, psf_sign)
        meta = {
            "exposure_id": eid, "field_id": field_id, "setup": cfg.setup, "seed": seed,
            "true_g1": float(g1), "true_g2": float(g2), "rotated": bool(rotated),
            "psf_sign": int(psf_sign), "true_psf_e1": true_psf.e1, "true_psf_e2": true_psf.e2,
            "shear_sign": int(shear_sign), "sigma_w_arcsec": float(sigma_w),
            **true_psf.meta("psf_"),
            "model_psf_e1": model_psf.e1, "model_psf_e2": model_psf.e2,
            "model_psf_size_scale": float(model_psf.size_scale),
            "psf_model_delta_e1": cfg.psf_model_delta_e1,
            "psf_model_delta_e2": cfg.psf_model_delta_e2,
            "psf_model_delta_r2": cfg.psf_model_delta_r2,
            "noise_mu": setup.noise_mu, "noise_factor": cfg.noise_factor,
            "layout": "grid" if cfg.layout == "grid" or cfg.density_factor == 0 else "random",
            "density_factor": cfg.density_factor, "shear": cfg.shear,
            "shear_angle_deg": cfg.shear_angle_deg, "lens_positions": bool(cfg.lens_positions),
            "n_galaxies": int(len(gals)),
        }
        truth = drawn.copy()
        if cfg.star_density_arcmin2 > 0:
            meta["n_stars"] = int(len(stars))
            truth = pd.concat([truth.assign(star=False),
                               stars.assign(r_half_arcsec=0.0, sersic_n=np.nan, e1_int=0.0,
                                            e2_int=0.0, star=True)], ignore_index=True)
        truth.insert(0, "gal_id", np.arange(len(truth), dtype=np.int64))
        if variation is not None:
            meta["psf_varying"] = True
        exposures.append(Exposure(image=image, psf_image=psf_image,
                                  psf_pixel_scale=p / oversampling, pixel_scale=p,
                                  variance=sigma**2, zero_point=setup.zero_point, meta=meta,
                                  truth=truth.reset_index(drop=True), psf_model=psf_model,
                                  wcs=wcs))
    return exposures
