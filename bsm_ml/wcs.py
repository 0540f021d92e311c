"""World coordinates of an exposure: (ra, dec) positions and sky-frame polarisations.

docs/method.md section 12. Shapes are measured and calibrated in the pixel frame (x = column,
y = row, 0-based; docs/method.md section 2). For the catalogue they are also given in the sky
frame by transforming the second-moment tensor with the local Jacobian of the WCS,

    M_sky = J M J^T,     J = d(u, v) / d(x, y),

which handles rotation, skew, distortion (SIP and the like, through astropy's ``all_pix2world``)
and flips (det J < 0 reverses the spin-2 angle, i.e. the sign of chi2).

Sky frame and sign convention (the convention of TreeCorr and most weak-lensing catalogues):
the local tangent plane at the galaxy has axes

    u = (ra - ra_0) cos(dec_0)    (towards the east, increasing ra),
    v = dec - dec_0               (towards the north),

so ``chi1_sky > 0`` is elongation along the ra (east-west) direction, ``chi1_sky < 0`` along
dec (north-south), and ``chi2_sky > 0`` along the diagonal between +ra and +dec (north-east to
south-west). An image shown north up, east left has det J < 0 in this frame: its pixel-frame
chi2 and sky-frame chi2 have opposite signs. Surveys that define the sky frame with u towards
the west (-ra) flip the sign of chi2_sky.

The transform of chi is exact for unweighted moments and for any conformal J (rotation, flip,
uniform scale); for a skewed or distorted WCS it is the first-order transform of a fixed
round weight's moments, as everywhere in KSB.
"""

from __future__ import annotations

import numpy as np

__all__ = ["WCSError", "tan_wcs", "check_wcs", "pixel_to_radec", "local_jacobian",
           "sky_polarisation"]


class WCSError(ValueError):
    """Raised for a WCS that cannot be evaluated on the image."""


def tan_wcs(shape, pixel_scale: float, *, ra_deg: float = 150.0, dec_deg: float = 2.0,
            rotation_deg: float = 0.0, flip: bool = False):
    """A gnomonic (TAN) astropy WCS centred on the image.

    Parameters
    ----------
    shape : (ny, nx) image shape; the reference pixel is the image's true centre.
    pixel_scale : arcsec per pixel.
    ra_deg, dec_deg : sky position of the image centre, degrees.
    rotation_deg : angle from north (+dec) to the image's +y axis, measured through east
        (the position angle of the +y axis); 0 gives north up (+y), east left (-x).
    flip : mirror the x axis (east right): det J > 0 in the (u, v) frame of the module doc.
    """
    from astropy.wcs import WCS

    ny, nx = shape
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crpix = [(nx + 1) / 2.0, (ny + 1) / 2.0]   # FITS pixels are 1-based
    w.wcs.crval = [float(ra_deg), float(dec_deg)]
    t = np.deg2rad(rotation_deg)
    s = pixel_scale / 3600.0
    east = 1.0 if flip else -1.0                     # d(u)/dx at rotation 0
    # Columns: the (u, v) direction of +x and +y; +y has position angle t (north through east).
    w.wcs.cd = s * np.array([[east * np.cos(t), np.sin(t)],
                             [-east * np.sin(t), np.cos(t)]])
    w.wcs.set()
    return w


def pixel_to_radec(wcs, x, y) -> tuple[np.ndarray, np.ndarray]:
    """(ra, dec) in degrees of 0-based pixel positions (x = column), distortions included."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ra, dec = wcs.all_pix2world(x, y, 0)
    return np.asarray(ra, dtype=np.float64), np.asarray(dec, dtype=np.float64)


def local_jacobian(wcs, x, y, step: float = 0.5) -> np.ndarray:
    """J = d(u, v)/d(x, y) in arcsec per pixel at each position, shape (N, 2, 2).

    Central differences of ``step`` pixels; u = Delta ra cos(dec), v = Delta dec (module doc),
    with Delta ra wrapped into (-180, 180] degrees.
    """
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    y = np.atleast_1d(np.asarray(y, dtype=np.float64))
    ra0, dec0 = pixel_to_radec(wcs, x, y)
    cosd = np.cos(np.deg2rad(dec0))
    jac = np.empty((len(x), 2, 2))
    for col, (dx, dy) in enumerate(((step, 0.0), (0.0, step))):
        rap, decp = pixel_to_radec(wcs, x + dx, y + dy)
        ram, decm = pixel_to_radec(wcs, x - dx, y - dy)
        dra = (rap - ram + 180.0) % 360.0 - 180.0
        jac[:, 0, col] = dra * cosd * 3600.0 / (2 * step)
        jac[:, 1, col] = (decp - decm) * 3600.0 / (2 * step)
    return jac


def check_wcs(wcs, shape, source: str = "WCS") -> None:
    """Raise WCSError unless the WCS gives finite positions and a non-singular Jacobian at the
    image's centre and corners."""
    ny, nx = shape
    xs = np.array([0.0, nx - 1.0, 0.0, nx - 1.0, (nx - 1) / 2.0])
    ys = np.array([0.0, 0.0, ny - 1.0, ny - 1.0, (ny - 1) / 2.0])
    try:
        ra, dec = pixel_to_radec(wcs, xs, ys)
        jac = local_jacobian(wcs, xs, ys)
    except Exception as err:  # astropy raises several types for broken headers
        msg = " ".join(str(err).split())
        raise WCSError(f"{source}: the WCS cannot be evaluated ({msg})") from err
    det = np.linalg.det(jac) if np.all(np.isfinite(jac)) else np.full(len(xs), np.nan)
    if not (np.all(np.isfinite(ra)) and np.all(np.isfinite(dec)) and np.all(np.isfinite(det))
            and np.all(np.abs(det) > 0)):
        raise WCSError(f"{source}: the WCS gives non-finite or degenerate sky positions on the "
                       f"image (corners and centre)")
    if np.any(np.sign(det) != np.sign(det[-1])):
        raise WCSError(f"{source}: the WCS changes handedness across the image")


def sky_polarisation(jac: np.ndarray, chi1, chi2) -> tuple[np.ndarray, np.ndarray]:
    """Polarisation (chi1, chi2) transformed from the pixel frame to the sky frame (u, v).

    The tensor M = [[1 + chi1, chi2], [chi2, 1 - chi1]] (the second moments over half their
    trace) becomes J M J^T; chi is read back from it (docs/method.md section 2). NaN stays NaN.
    """
    chi1 = np.asarray(chi1, dtype=np.float64)
    chi2 = np.asarray(chi2, dtype=np.float64)
    m = np.empty(chi1.shape + (2, 2))
    m[..., 0, 0] = 1 + chi1
    m[..., 1, 1] = 1 - chi1
    m[..., 0, 1] = m[..., 1, 0] = chi2
    s = jac @ m @ np.swapaxes(jac, -1, -2)
    tr = s[..., 0, 0] + s[..., 1, 1]
    return (s[..., 0, 0] - s[..., 1, 1]) / tr, 2 * s[..., 0, 1] / tr
