"""Detection and photometry with sep, and stamp cutting (docs/method.md section 5).

Images are sky-subtracted (no background is fitted or subtracted). The threshold is relative to
the given per-pixel noise, which on MetaCalibration images is the post-fix noise (docs/method.md 4.5,
10). Conventions: x = column, y = row, 0-based pixels (sep's convention too).

Photometry per detection (SExtractor's AUTO): Kron radius from ``sep.kron_radius`` (6 a), flux
in the ellipse of 2.5 Kron radii, or in a circle of ``min_radius`` pixels when that ellipse is
smaller (faint/small objects); ``r_half_arcsec`` from ``sep.flux_radius`` at half of that flux
within the Kron aperture.

Failures never abort a catalogue: a detection whose shape is degenerate (a, b <= 0, non-finite
theta) or whose photometry sep rejects gets ``FLAGS['SEP_PHOTOMETRY']`` and NaN photometry (sep
is called per object only when the vectorised call raises); apertures truncated by the image edge
get ``FLAGS['IMAGE_EDGE']``; deblender splits closer than ``duplicate_dist`` pixels to a brighter
detection get ``FLAGS['SEP_DEBLEND_DUPLICATE']`` (docs/method.md 11).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pandas as pd

from bsm_ml.catalog import FLAGS

__all__ = ["DetectConfig", "DETECT_COLUMNS", "detect", "detect_arrays", "cut_stamps",
           "stamp_size", "gaussian_kernel"]

#: Columns of the detection table (x, y, flux, ... feed the catalogue of the same names).
DETECT_COLUMNS = {
    "x": "float64", "y": "float64", "flux": "float64", "flux_err": "float64",
    "mag": "float64", "snr": "float64", "r_half_arcsec": "float64", "flags": "int64",
    "sep_flags": "int64", "a": "float64", "b": "float64", "theta": "float64",
    "kron_radius": "float64", "npix": "int64", "peak": "float64",
}


@dataclasses.dataclass
class DetectConfig:
    """Detection settings (loadable from YAML as a mapping of these names).

    thresh : detection threshold in units of the per-pixel noise sigma.
    minarea : minimum number of connected pixels above threshold.
    kernel_fwhm_pix : FWHM (pixels) of the Gaussian smoothing (matched) filter; 0 = none.
    deblend_nthresh, deblend_cont : sep's deblending levels and minimum contrast.
    clean, clean_param : sep's spurious-detection cleaning.
    kron_factor : aperture size in Kron radii (2.5, SExtractor's standard).
    min_radius : minimum circular aperture radius (pixels) for small objects.
    duplicate_dist : deblended detections closer than this (pixels) to a brighter one are
        flagged SEP_DEBLEND_DUPLICATE.
    """

    thresh: float = 1.5
    minarea: int = 5
    kernel_fwhm_pix: float = 2.0
    deblend_nthresh: int = 32
    deblend_cont: float = 0.005
    clean: bool = True
    clean_param: float = 1.0
    kron_factor: float = 2.5
    min_radius: float = 3.5
    duplicate_dist: float = 1.0


def gaussian_kernel(fwhm_pix: float) -> np.ndarray:
    """Normalised round Gaussian filter of the given FWHM (pixels), odd size ~3 FWHM."""
    sigma = fwhm_pix / (2 * np.sqrt(2 * np.log(2)))
    half = max(1, int(np.ceil(1.5 * fwhm_pix)))
    r = np.arange(-half, half + 1)
    k = np.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2 * sigma**2))
    return k / k.sum()


@functools.lru_cache(maxsize=8)
def _cached_kernel(fwhm_pix: float) -> np.ndarray:
    """gaussian_kernel for detect_arrays, which needs it thousands of times (not mutated)."""
    return gaussian_kernel(fwhm_pix)


def _empty_arrays() -> dict:
    return {c: np.empty(0, dtype=t) for c, t in DETECT_COLUMNS.items()}


def _noise_map(noise, shape) -> np.ndarray:
    sig = np.asarray(noise, dtype=np.float64)
    if sig.ndim == 0:
        if not (np.isfinite(sig) and sig > 0):
            raise ValueError(f"noise sigma must be positive and finite, got {float(sig)}")
        return np.full(shape, float(sig))
    if sig.shape != shape:
        raise ValueError(f"noise map shape {sig.shape} differs from image shape {shape}")
    return np.ascontiguousarray(sig)


def _photometry(data, err, mask, x, y, a, b, theta, cfg):
    """Kron (AUTO) flux, error, half-light radius (pixels) and sep flags, vectorised."""
    import sep
    kronrad, kflag = sep.kron_radius(data, x, y, a, b, theta, 6.0, mask=mask)
    flux, ferr, fflag = sep.sum_ellipse(data, x, y, a, b, theta, cfg.kron_factor * kronrad,
                                        err=err, mask=mask, subpix=1)
    flags = kflag | fflag
    # Small objects: a circle of min_radius instead (SExtractor's minimum aperture).
    small = ~(kronrad * np.sqrt(a * b) * cfg.kron_factor >= cfg.min_radius)
    if small.any():
        cflux, cerr, cflag = sep.sum_circle(data, x[small], y[small], cfg.min_radius,
                                            err=err, mask=mask, subpix=1)
        flux[small], ferr[small] = cflux, cerr
        flags[small] |= cflag
    rmax = np.where(small, cfg.min_radius, cfg.kron_factor * kronrad * a)
    rhalf, rflag = sep.flux_radius(data, x, y, rmax, 0.5, normflux=flux, mask=mask, subpix=5)
    return kronrad, flux, ferr, rhalf, flags | rflag


def _photometry_safe(data, err, mask, x, y, a, b, theta, cfg):
    """As _photometry, per object, when the vectorised call raises; failures -> NaN, bad."""
    n = len(x)
    out = [np.full(n, np.nan) for _ in range(4)] + [np.zeros(n, np.int64)]
    bad = np.zeros(n, dtype=bool)
    for i in range(n):
        sl = slice(i, i + 1)
        try:
            res = _photometry(data, err, mask, x[sl], y[sl], a[sl], b[sl], theta[sl], cfg)
        except Exception:  # sep raises plain Exception subclasses for invalid apertures
            bad[i] = True
            continue
        for arr, val in zip(out, res):
            arr[i] = val[0]
    return (*out, bad)


def detect(image: np.ndarray, noise, *, pixel_scale: float, zero_point: float,
           mask: np.ndarray | None = None, config: DetectConfig | None = None) -> pd.DataFrame:
    """Detect objects with sep and measure their AUTO photometry (docs/method.md section 5).

    The table of :func:`detect_arrays` as a DataFrame (same parameters).
    """
    return pd.DataFrame(detect_arrays(image, noise, pixel_scale=pixel_scale,
                                      zero_point=zero_point, mask=mask, config=config))


def detect_arrays(image: np.ndarray, noise, *, pixel_scale: float, zero_point: float,
                  mask: np.ndarray | None = None, config: DetectConfig | None = None,
                  select=None) -> dict:
    """Detect objects with sep and measure their AUTO photometry (docs/method.md section 5).

    A dict of numpy arrays rather than a DataFrame: MetaDetection calls this for every cell
    and type, thousands of times per exposure, and building a small DataFrame costs more than
    the detection.

    Parameters
    ----------
    image : (ny, nx) array
        Sky-subtracted image (e.g. a MetaCalibration image); no background is subtracted.
    noise : float or (ny, nx) array
        Per-pixel noise sigma (not variance) of ``image``: on MetaCalibration images the
        post-fix value, sqrt(MetacalResult.noise_variance[type]).
    pixel_scale : float
        Arcsec per pixel (for ``r_half_arcsec``).
    zero_point : float
        mag = zero_point - 2.5 log10(flux); NaN for flux <= 0.
    mask : (ny, nx) bool array, optional
        True = pixel not used for detection or photometry.
    config : DetectConfig
    select : callable, optional
        ``select(x, y) -> bool array``: which of sep's detections (positions as sep gives them)
        to return. The photometry is run on those only; the duplicate flag still compares
        every detection (a split's brighter twin may be one not selected). MetaDetection
        passes its cell-ownership test, which keeps about 40% of a cell's detections.

    Returns
    -------
    dict from the names of ``DETECT_COLUMNS`` to arrays of its dtypes (x, y 0-based,
    x = column; flux, flux_err in image units; snr = flux / flux_err; flags = FLAGS bits;
    sep_flags = sep's own bits), one entry per detection; arrays of length 0 when nothing is
    detected.
    """
    import sep
    cfg = config or DetectConfig()
    data = np.ascontiguousarray(image, dtype=np.float64)
    if data.ndim != 2:
        raise ValueError(f"image must be 2-d, got shape {data.shape}")
    if mask is not None:
        mask = np.ascontiguousarray(mask, dtype=bool)
        if mask.shape != data.shape:
            raise ValueError(f"mask shape {mask.shape} differs from image shape {data.shape}")
    bad_pix = ~np.isfinite(data)
    if bad_pix.any():
        mask = bad_pix if mask is None else (mask | bad_pix)
        data = np.where(bad_pix, 0.0, data)
    err = _noise_map(noise, data.shape)
    # Dense fields: sep's default sub-object limit (1024) overflows.
    sep.set_sub_object_limit(4096)
    kernel = _cached_kernel(cfg.kernel_fwhm_pix) if cfg.kernel_fwhm_pix > 0 else None
    # sep allocates its pixel stack up front (~44 bytes per entry): 2 entries per pixel of a
    # whole 4000^2 exposure would be 1.4 GB. Start small and grow only if a dense field
    # overflows it; the detections do not depend on the stack size. A small cell cannot need
    # more than 2 entries per pixel, and allocating 300000 per call doubled its extraction time.
    pixstack = min(max(300000, data.size // 16), 2 * data.size)
    while True:
        sep.set_extract_pixstack(pixstack)
        try:
            objs = sep.extract(data, cfg.thresh, err=err, mask=mask, minarea=cfg.minarea,
                               filter_kernel=kernel, deblend_nthresh=cfg.deblend_nthresh,
                               deblend_cont=cfg.deblend_cont, clean=cfg.clean,
                               clean_param=cfg.clean_param)
            break
        except Exception as exc:  # sep raises a bare Exception
            if "pixel buffer full" not in str(exc) or pixstack >= 2 * data.size:
                raise
            pixstack = min(4 * pixstack, 2 * data.size)
    if len(objs) == 0:
        return _empty_arrays()
    x = objs["x"].astype(np.float64)
    y = objs["y"].astype(np.float64)
    duplicate = _duplicates(np.where(np.isfinite(x), x, 0.0), np.where(np.isfinite(y), y, 0.0),
                            objs["flux"], cfg.duplicate_dist)
    if select is not None:
        keep = np.asarray(select(x, y), dtype=bool)
        objs, x, y, duplicate = objs[keep], x[keep], y[keep], duplicate[keep]
    n = len(objs)
    if n == 0:
        return _empty_arrays()
    a = objs["a"].astype(np.float64)
    b = objs["b"].astype(np.float64)
    theta = objs["theta"].astype(np.float64)
    flags = np.zeros(n, dtype=np.int64)
    degenerate = ~(np.isfinite(a) & np.isfinite(b) & np.isfinite(theta) & (a > 0) & (b > 0)
                   & np.isfinite(x) & np.isfinite(y))
    # Give degenerate shapes a harmless unit circle so the vectorised call can run.
    a = np.where(degenerate, 1.0, a)
    b = np.where(degenerate, 1.0, b)
    theta = np.where(degenerate, 0.0, theta)
    x = np.where(np.isfinite(x), x, 0.0)
    y = np.where(np.isfinite(y), y, 0.0)
    try:
        kronrad, flux, ferr, rhalf, sflags = _photometry(data, err, mask, x, y, a, b, theta, cfg)
        failed = np.zeros(n, dtype=bool)
    except Exception:
        kronrad, flux, ferr, rhalf, sflags, failed = _photometry_safe(data, err, mask, x, y, a,
                                                                      b, theta, cfg)
    sflags = sflags.astype(np.int64) | objs["flag"].astype(np.int64)
    bad = degenerate | failed | ~np.isfinite(flux) | ~(ferr > 0) | ~np.isfinite(rhalf)
    flags[bad] |= FLAGS["SEP_PHOTOMETRY"]
    flags[(sflags & (sep.APER_TRUNC | sep.OBJ_TRUNC)) != 0] |= FLAGS["IMAGE_EDGE"]
    flux = np.where(bad, np.nan, flux)
    ferr = np.where(bad, np.nan, ferr)
    rhalf = np.where(bad, np.nan, rhalf)
    flags[duplicate] |= FLAGS["SEP_DEBLEND_DUPLICATE"]
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.where(flux > 0, zero_point - 2.5 * np.log10(np.where(flux > 0, flux, 1.0)),
                       np.nan)
        snr = flux / ferr
    table = {
        "x": objs["x"], "y": objs["y"], "flux": flux, "flux_err": ferr, "mag": mag, "snr": snr,
        "r_half_arcsec": rhalf * pixel_scale, "flags": flags, "sep_flags": sflags,
        "a": objs["a"], "b": objs["b"], "theta": objs["theta"], "kron_radius": kronrad,
        "npix": objs["npix"], "peak": objs["peak"],
    }
    return {c: np.asarray(table[c], dtype=t) for c, t in DETECT_COLUMNS.items()}


@functools.lru_cache(maxsize=256)
def _pairs(n: int):
    """Index pairs i < j of n items (np.triu_indices, which costs more than the search when
    called for every cell image; cached, read-only)."""
    i, j = np.triu_indices(n, k=1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def _duplicates(x, y, flux, dist) -> np.ndarray:
    """Detections within ``dist`` pixels of a brighter one (ties: the later index)."""
    n = len(x)
    dup = np.zeros(n, dtype=bool)
    if n < 2 or dist <= 0:
        return dup
    if n <= 256:
        # All pairs at once: a MetaDetection cell has tens of detections, and building a
        # k-d tree per call cost more than the pairs.
        i, j = _pairs(n)
        close = (x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2 <= dist * dist
        i, j = i[close], j[close]
    else:
        from scipy.spatial import cKDTree
        pairs = cKDTree(np.column_stack([x, y])).query_pairs(dist, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
    dup[np.where(flux[i] >= flux[j], j, i)] = True
    return dup


def stamp_size(sigma_w_arcsec: float, pixel_scale: float, nsigma: float = 5.0,
               margin_pix: float = 0.0) -> int:
    """Odd stamp size (pixels) reaching ``nsigma`` weight widths plus ``margin_pix`` pixels
    from the centre (docs/method.md 3)."""
    if not (sigma_w_arcsec > 0 and pixel_scale > 0):
        raise ValueError(f"sigma_w_arcsec and pixel_scale must be positive, got "
                         f"{sigma_w_arcsec}, {pixel_scale}")
    if not margin_pix >= 0:
        raise ValueError(f"margin_pix must be >= 0, got {margin_pix}")
    return 2 * int(np.ceil(nsigma * sigma_w_arcsec / pixel_scale + margin_pix)) + 1


def cut_stamps(image: np.ndarray, positions, size: int, mask: np.ndarray | None = None,
               image_index=None):
    """Stamps of ``size`` x ``size`` pixels around ``positions``, vectorised over stamps.

    Parameters
    ----------
    image : (ny, nx) array, or (n, ny, nx) with ``image_index``
    positions : (N, 2) array of (x, y) pixel positions (x = column, 0-based)
    size : int
        Stamp side in pixels (odd: the position's nearest pixel is the central one).
    mask : (ny, nx) bool array, optional
        True = bad pixel (the same mask for every image of a stack).
    image_index : (N,) int array, optional
        Which image of the stack ``image`` each stamp is cut from.

    Returns
    -------
    stamps : (N, size, size) float64, 0 outside the image
    masks : (N, size, size) bool, True for pixels outside the image or masked
    origins : (N, 2) int, the image pixel (x0, y0) of stamp pixel [0, 0]: a stamp position
        (xs, ys) is (xs + x0, ys + y0) in the image.
    """
    img = np.asarray(image, dtype=np.float64)
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    size = int(size)
    if size < 1:
        raise ValueError(f"stamp size must be positive, got {size}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions must be finite")
    if image_index is None:
        img, index = img[None], np.zeros(len(pos), dtype=np.int64)
    else:
        index = np.asarray(image_index, dtype=np.int64)
        if img.ndim != 3 or index.shape != (len(pos),):
            raise ValueError(f"image_index needs an (n, ny, nx) image stack and one index per "
                             f"position, got shapes {img.shape} and {index.shape}")
    ny, nx = img.shape[1:]
    origins = (np.floor(pos + 0.5).astype(np.int64) - size // 2)
    off = np.arange(size)
    cols = origins[:, 0, None] + off          # (N, size)
    rows = origins[:, 1, None] + off
    inside = ((rows >= 0) & (rows < ny))[:, :, None] & ((cols >= 0) & (cols < nx))[:, None, :]
    r = np.clip(rows, 0, ny - 1)[:, :, None]
    c = np.clip(cols, 0, nx - 1)[:, None, :]
    stamps = np.where(inside, img[index[:, None, None], r, c], 0.0)
    masks = ~inside
    if mask is not None:
        masks |= np.asarray(mask, dtype=bool)[r, c]
    return stamps, masks, origins
