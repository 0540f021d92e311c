"""Masked pixels before MetaCalibration: noise-consistent interpolation, and whom to flag.

docs/method.md section 12. MetaCalibration deconvolves: a masked pixel set to zero is a sharp
hole whose ringing reaches every output pixel within the operator's impulse-response radius
(more than 100 pixels for an oversampled optical PSF), so flagging every detection within that
radius flags large parts of an image with a few bad columns. Instead, as production
MetaDetection does, the masked pixels are filled before MetaCalibration:

- the science image gets a smooth interpolation from its good neighbours (normalised Gaussian
  convolution over the good pixels, widened until every masked pixel has enough good
  neighbours) plus fresh Gaussian noise of the local variance, so the filled image has the noise
  of a real one and no edge;
- the noise-fix image is drawn on every pixel, masked ones included (with the interpolated
  variance), so it keeps matching the science image's noise.

Only detections whose own weight aperture reaches a masked pixel are flagged
(``FLAGS['MASKED_NEIGHBOUR']``): those with a masked pixel within the flagging radius

    r_flag = n_sigma * sqrt(s^2 + sigma_PSF^2)        (image pixels),

s the weight width and sigma_PSF = FWHM_PSF / 2.355 (the effective PSF), i.e. where the PSF-
broadened weight has fallen to exp(-n_sigma^2 / 2) of its peak (1.1% for the default 3). The
mask is a property of the detector, so the flag is evaluated on the unsheared mask in all five
images. Noise detections inside a large masked block are flagged the same way.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["interpolate_masked", "fill_masked", "mask_flag_radius", "masked_neighbour"]

#: A masked pixel is interpolated once the good pixels carry at least this fraction of the
#: Gaussian's weight around it; otherwise the Gaussian is widened (x2) and tried again.
MIN_GOOD_WEIGHT = 0.05


def interpolate_masked(values: np.ndarray, bad: np.ndarray, sigma_pix: float) -> np.ndarray:
    """``values`` with the ``bad`` pixels replaced by a normalised Gaussian convolution of the
    good ones (width ``sigma_pix``, doubled until each bad pixel has good neighbours)."""
    values = np.asarray(values, dtype=np.float64)
    bad = np.asarray(bad, dtype=bool)
    out = values.copy()
    if not bad.any():
        return out
    good = (~bad).astype(np.float64)
    num_in = np.where(bad, 0.0, values)
    todo = bad.copy()
    sigma = max(float(sigma_pix), 0.5)
    while todo.any():
        den = ndimage.gaussian_filter(good, sigma, mode="constant", truncate=3.0)
        num = ndimage.gaussian_filter(num_in, sigma, mode="constant", truncate=3.0)
        ok = todo & (den > MIN_GOOD_WEIGHT)
        out[ok] = num[ok] / den[ok]
        todo &= ~ok
        if sigma > 2 * max(values.shape):
            out[todo] = float(np.median(values[~bad]))   # unreachable with any good pixel
            break
        sigma *= 2.0
    return out


def fill_masked(image: np.ndarray, variance, bad: np.ndarray, sigma_pix: float,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | float]:
    """(filled image, variance with the masked pixels interpolated): module doc.

    ``variance`` is a scalar or a map (its values on bad pixels are not used). The fresh noise
    is one standard-normal draw per bad pixel from ``rng``, in row-major order.
    """
    bad = np.asarray(bad, dtype=bool)
    if np.ndim(variance) == 0:
        var = float(variance)
        var_bad = np.full(int(bad.sum()), var)
    else:
        var = interpolate_masked(variance, bad, sigma_pix)
        var_bad = var[bad]
    smooth = interpolate_masked(image, bad, sigma_pix)
    filled = np.asarray(image, dtype=np.float64).copy()
    filled[bad] = smooth[bad] + np.sqrt(var_bad) * rng.standard_normal(int(bad.sum()))
    return filled, var


def mask_flag_radius(sigma_w_pix: float, psf_fwhm_pix: float, n_sigma: float = 3.0) -> float:
    """r_flag = n_sigma sqrt(s^2 + (FWHM / 2.355)^2), image pixels (module doc)."""
    psf_sigma = psf_fwhm_pix / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    return float(n_sigma * np.hypot(sigma_w_pix, psf_sigma))


def masked_neighbour(bad: np.ndarray, x, y, radius_pix: float) -> np.ndarray:
    """True for positions (x = column, 0-based) with a ``bad`` pixel within ``radius_pix``
    (pixel centres; the position is rounded to its pixel)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    out = np.zeros(x.shape, dtype=bool)
    if not np.any(bad) or x.size == 0:
        return out
    dist = ndimage.distance_transform_edt(~np.asarray(bad, dtype=bool))
    h, w = dist.shape
    fin = np.isfinite(x) & np.isfinite(y)
    ix = np.clip(np.round(x[fin]).astype(int), 0, w - 1)
    iy = np.clip(np.round(y[fin]).astype(int), 0, h - 1)
    out[fin] = dist[iy, ix] <= radius_pix
    return out
