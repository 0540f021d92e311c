"""Fixed-Gaussian-weight moments, iterative centroid, chi, P^sm and P^sh (docs/method.md section 3).

Everything is vectorised over a stack of stamps ``stamps[n, row, col]``; there is no Python loop
over stamps. The weight is W(r^2) = exp(-r^2 / (2 s^2)) with s = sigma_w_arcsec / pixel_scale the
same for every stamp. Because W is separable, every weighted moment S[W x^i y^j I] is a pair of
small matrix products (the x factor, then the y factor), so all moments up to fourth order cost
about 5 multiply-adds per pixel.

Conventions (docs/method.md section 2): x = column, y = row, 0-based pixel centres; chi1 > 0 for an
image stretched along x, chi2 > 0 for an image stretched along x = y.

Derivatives of W are with respect to r^2: W' = -W / (2 s^2), W'' = W / (4 s^4). With
a = 1 / (2 s^2) the Hoekstra et al. (1998) tensors of docs/method.md section 3 become sums of plain
weighted moments (T = S[W r^2], E_ab = S[W eps_a eps_b]):

    X^sm_ab T = (S[W] - 2 a T) delta_ab + a^2 E_ab
    e^sm_a T  = -2 a S[W eps_a] + a^2 S[W r^2 eps_a]
    X^sh_ab T = 2 T delta_ab - 2 a E_ab
    e^sh_a    = 2 chi_a - 2 a S[W r^2 eps_a] / T
    P_ab      = X_ab - chi_a e_b            (both tensors)

Normalisation (verified by finite differences in tests/test_measure_ksb.py): convolving an image
with a unit-flux kernel of second moments q_ij (about its centroid) changes chi by
P^sm (q11 - q22, 2 q12) plus an isotropic term that is even in the kernel anisotropy, and
shearing the image by a reduced shear g changes chi by P^sh g, both to first order.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from bsm_ml.catalog import FLAGS

__all__ = ["measure_stamps", "measure_stamp_arrays", "weighted_moments", "find_centroids", "ksb_tensors",
           "SHAPE_FLAGS", "MEASURE_COLUMNS", "MAX_SHIFT_PIX", "STAMP_EDGE_NSIGMA"]

#: Flag bits that make the shape columns NaN (any of them set -> chi, T, P^sm, P^sh, flux_w NaN).
#: Default largest centroid shift (pixels) from a stamp's starting position (CENTROID_SHIFT).
MAX_SHIFT_PIX = 3.0
#: Default reach of a stamp in weight widths s from the centroid (STAMP_EDGE below it;
#: docs/method.md 3: at least 4-5 s). A PSF image must reach it too (its moments are measured
#: the same way).
STAMP_EDGE_NSIGMA = 4.0

SHAPE_FLAGS = (FLAGS["CENTROID_NOT_CONVERGED"] | FLAGS["STAMP_EDGE"] | FLAGS["MASKED_CORE"]
               | FLAGS["NONPOSITIVE_T"] | FLAGS["NONPOSITIVE_PSM"] | FLAGS["CENTROID_SHIFT"])

#: Columns returned by measure_stamps, in order.
MEASURE_COLUMNS = ("x", "y", "chi1", "chi2", "T_pix2", "psm11", "psm22", "psm12", "psm21",
                   "psh11", "psh22", "psh12", "psh21", "flux_w", "flags")

#: flux_w is undefined (NaN, FLUX_W_UNDEFINED) when 1 - T_pix2 / (2 s^2) is at most this: the
#: object is then so much larger than the weight that S[W I] no longer measures its total flux.
FLUX_W_MIN_DENOMINATOR = 0.05


def _basis(d: np.ndarray, s: float, order: int) -> np.ndarray:
    """exp(-d^2 / 2 s^2) d^i for i = 0..order: (N, n) offsets -> (N, order + 1, n)."""
    out = np.empty((d.shape[0], order + 1, d.shape[1]))
    out[:, 0] = np.exp(-d**2 / (2 * s**2))
    for i in range(1, order + 1):                      # powers by products: ** is slow
        out[:, i] = out[:, i - 1] * d
    return out


def weighted_moments(images: np.ndarray, xc: np.ndarray, yc: np.ndarray, s: float,
                     order: int) -> np.ndarray:
    """Weighted moments M[n, i, j] = S[W x^i y^j I] for i, j <= order, about (xc[n], yc[n]).

    Parameters
    ----------
    images : (N, ny, nx) float array, bad pixels already set to 0.
    xc, yc : (N,) centres in pixels (x = column, y = row).
    s : weight width in pixels.
    order : highest power of x (and of y) computed.

    Returns
    -------
    (N, order + 1, order + 1) array; only i + j <= order is needed by the callers.
    """
    n, ny, nx = images.shape
    # The weight factorises: W = exp(-dx^2 / 2s^2) exp(-dy^2 / 2s^2).
    px = _basis(np.arange(nx)[None, :] - xc[:, None], s, order)     # (N, i, nx)
    py = _basis(np.arange(ny)[None, :] - yc[:, None], s, order)     # (N, j, ny)
    row_sums = images @ px.transpose(0, 2, 1)          # (N, ny, i): S_x[W_x x^i I] per row
    return (py @ row_sums).transpose(0, 2, 1)          # (N, i, j)


def find_centroids(images: np.ndarray, x0: np.ndarray, y0: np.ndarray, s: float, *,
                   tol: float = 0.01, max_iter: int = 200, max_shift: float = 3.0):
    """Iterate x_c <- x_c + S[W x] / S[W] (same for y) for all stamps at once (docs/method.md 3).

    Each iteration updates only the stamps still moving (shift >= ``tol`` pixels); converged
    ones are frozen. Iteration stops for a stamp whose weighted flux S[W] is not positive or whose
    centroid moved more than ``max_shift`` pixels from its start.

    Returns
    -------
    xc, yc : (N,) final centroids (pixels).
    flags : (N,) int64, CENTROID_NOT_CONVERGED, CENTROID_SHIFT or NONPOSITIVE_T bits.
    """
    x0 = np.asarray(x0, dtype=float)
    y0 = np.asarray(y0, dtype=float)
    xc, yc = x0.copy(), y0.copy()
    flags = np.zeros(len(xc), dtype=np.int64)
    # Working set: the stamps still iterating plus frozen ones not yet dropped. Copying a stack
    # costs as much as an iteration, so it is compacted only when half of it is frozen.
    work, work_images = np.arange(len(xc)), images
    active = np.ones(len(xc), dtype=bool)              # over the working set
    for _ in range(max_iter):
        if not active.any():
            break
        if active.sum() < len(work) / 2:
            work, work_images, active = work[active], work_images[active], active[active]
        m = weighted_moments(work_images, xc[work], yc[work], s, order=1)
        s0 = m[:, 0, 0]
        bad_flux = active & ~(s0 > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            shift_x = np.where(active & ~bad_flux, m[:, 1, 0] / s0, 0.0)
            shift_y = np.where(active & ~bad_flux, m[:, 0, 1] / s0, 0.0)
        xc[work] += shift_x
        yc[work] += shift_y
        wandered = active & (np.hypot(xc[work] - x0[work], yc[work] - y0[work]) > max_shift)
        flags[work[bad_flux]] |= FLAGS["NONPOSITIVE_T"]
        flags[work[wandered & ~bad_flux]] |= FLAGS["CENTROID_SHIFT"]
        active &= (np.hypot(shift_x, shift_y) >= tol) & ~bad_flux & ~wandered
    flags[work[active]] |= FLAGS["CENTROID_NOT_CONVERGED"]
    return xc, yc, flags


def ksb_tensors(m: np.ndarray, s: float) -> dict:
    """chi, T_pix2, P^sm, P^sh and flux_w from fourth-order weighted moments (docs/method.md 3).

    Parameters
    ----------
    m : (N, 5, 5) moments S[W x^i y^j I] from :func:`weighted_moments` with order 4.
    s : weight width in pixels.

    Returns
    -------
    dict with ``chi`` (N, 2), ``T_pix2`` (N,), ``psm`` and ``psh`` (N, 2, 2; [a, b] = P_ab),
    ``flux_w`` (N,) and ``T`` = S[W r^2] (N,). No validity checks: non-positive T gives inf/NaN.
    """
    a = 1.0 / (2 * s**2)
    s0 = m[:, 0, 0]
    q11, q22, q12 = m[:, 2, 0], m[:, 0, 2], m[:, 1, 1]
    t = q11 + q22                                                    # S[W r^2]
    s_eps = np.stack([q11 - q22, 2 * q12], axis=-1)                  # S[W eps_a]
    s_r2eps = np.stack([m[:, 4, 0] - m[:, 0, 4], 2 * (m[:, 3, 1] + m[:, 1, 3])], axis=-1)
    e12 = 2 * (m[:, 3, 1] - m[:, 1, 3])                              # S[W eps_1 eps_2]
    e_ab = np.stack([np.stack([m[:, 4, 0] - 2 * m[:, 2, 2] + m[:, 0, 4], e12], axis=-1),
                     np.stack([e12, 4 * m[:, 2, 2]], axis=-1)], axis=-2)
    eye = np.eye(2)[None]
    with np.errstate(invalid="ignore", divide="ignore"):
        tt = t[:, None]
        chi = s_eps / tt
        x_sm = ((s0 - 2 * a * t)[:, None, None] * eye + a**2 * e_ab) / tt[:, :, None]
        e_sm = (-2 * a * s_eps + a**2 * s_r2eps) / tt
        x_sh = (2 * t[:, None, None] * eye - 2 * a * e_ab) / tt[:, :, None]
        e_sh = 2 * chi - 2 * a * s_r2eps / tt
        psm = x_sm - chi[:, :, None] * e_sm[:, None, :]
        psh = x_sh - chi[:, :, None] * e_sh[:, None, :]
        t_pix2 = t / s0
        denominator = 1 - t_pix2 / (2 * s**2)
        flux_w = np.where(denominator > FLUX_W_MIN_DENOMINATOR, s0 / denominator, np.nan)
    return {"chi": chi, "T_pix2": t_pix2, "T": t, "psm": psm, "psh": psh, "flux_w": flux_w}


def _as_stack(stamps, masks, centres):
    """Validate the inputs of measure_stamps.

    Returns the stamps with masked pixels set to 0 (float64), the bad-pixel mask (None if no
    pixel is masked) and the (N, 2) starting centres.
    """
    stamps = np.asarray(stamps, dtype=float)
    if stamps.ndim != 3:
        raise ValueError(f"stamps: expected an (N, ny, nx) stack, got shape {stamps.shape}")
    n, ny, nx = stamps.shape
    bad = None
    if masks is not None:
        bad = np.asarray(masks) != 0
        if bad.shape != stamps.shape:
            raise ValueError(f"masks: shape {bad.shape} differs from stamps {stamps.shape}")
        if bad.any():
            stamps = np.where(bad, 0.0, stamps)
        else:
            bad = None
    if centres is None:
        centres = np.tile([(nx - 1) / 2.0, (ny - 1) / 2.0], (n, 1))
    else:
        centres = np.asarray(centres, dtype=float)
        if centres.shape != (n, 2):
            raise ValueError(f"centres: expected shape ({n}, 2) of (x, y), got {centres.shape}")
        if not np.all(np.isfinite(centres)):
            raise ValueError(f"centres: non-finite starting position for stamp(s) "
                             f"{np.flatnonzero(~np.isfinite(centres).all(axis=1)).tolist()}")
    # A stamp's sum is finite unless it holds a NaN or inf (one pass instead of isfinite's two);
    # only suspect stamps are checked pixel by pixel.
    with np.errstate(over="ignore", invalid="ignore"):
        suspect = np.flatnonzero(~np.isfinite(stamps.sum(axis=(1, 2))))
    idx = suspect[~np.isfinite(stamps[suspect]).all(axis=(1, 2))]
    if idx.size:
        raise ValueError(f"stamps: non-finite unmasked pixel(s) in stamp index(es) "
                         f"{idx[:20].tolist()}{' ...' if idx.size > 20 else ''}; mask them")
    return stamps, bad, centres


def measure_stamps(stamps, *, pixel_scale: float, sigma_w_arcsec: float, centres=None,
                   masks=None, centroid_tol_pix: float = 0.01, max_iter: int = 200,
                   max_shift_pix: float = MAX_SHIFT_PIX, edge_nsigma: float = STAMP_EDGE_NSIGMA,
                   core_nsigma: float = 2.0) -> pd.DataFrame:
    """Fixed-weight KSB shape quantities of a stack of stamps (docs/method.md section 3).

    The table of :func:`measure_stamp_arrays` (same parameters and flags) as a DataFrame.
    """
    return pd.DataFrame(measure_stamp_arrays(
        stamps, pixel_scale=pixel_scale, sigma_w_arcsec=sigma_w_arcsec, centres=centres,
        masks=masks, centroid_tol_pix=centroid_tol_pix, max_iter=max_iter,
        max_shift_pix=max_shift_pix, edge_nsigma=edge_nsigma, core_nsigma=core_nsigma))


def measure_stamp_arrays(stamps, *, pixel_scale: float, sigma_w_arcsec: float, centres=None,
                         masks=None, centroid_tol_pix: float = 0.01, max_iter: int = 200,
                         max_shift_pix: float = MAX_SHIFT_PIX, edge_nsigma: float = STAMP_EDGE_NSIGMA,
                         core_nsigma: float = 2.0) -> dict:
    """Fixed-weight KSB shape quantities of a stack of stamps (docs/method.md section 3), as a dict
    of arrays (MetaDetection calls this per cell and type; small DataFrames cost more than the
    moments).

    Parameters
    ----------
    stamps : (N, ny, nx) array, sky-subtracted image units.
    pixel_scale : arcsec per pixel.
    sigma_w_arcsec : width of the Gaussian weight, arcsec (s = sigma_w_arcsec / pixel_scale).
    centres : (N, 2) starting positions (x, y) in stamp pixels; default the stamp centre
        ((nx - 1) / 2, (ny - 1) / 2).
    masks : (N, ny, nx) bool/int, nonzero = bad pixel, excluded from every sum.
    centroid_tol_pix : the centroid iteration stops when the shift is below this (pixels).
    max_iter : iteration cap; about 200 (docs/method.md 11: a low cap makes flags flip between
        sheared copies).
    max_shift_pix : CENTROID_SHIFT if the centroid moves farther than this from its start.
    edge_nsigma : STAMP_EDGE unless the stamp extends >= edge_nsigma * s from the centroid to
        the outermost pixel centre on every side (docs/method.md 3: at least 4-5 s).
    core_nsigma : MASKED_CORE if a masked pixel lies within core_nsigma * s of the centroid.

    Returns
    -------
    dict of arrays in ``MEASURE_COLUMNS`` order, one entry per stamp: ``x``, ``y`` (centroid, stamp pixels, 0-based,
    x = column), ``chi1``, ``chi2``, ``T_pix2`` (S[W r^2] / S[W], pixel^2), ``psm11``,
    ``psm22``, ``psm12``, ``psm21`` (P^sm_ab, pixel^-2), ``psh11``, ``psh22``, ``psh12``,
    ``psh21`` (P^sh_ab), ``flux_w`` (S[W I] / (1 - T_pix2 / (2 s^2)), image units: the total
    flux for a round Gaussian) and ``flags``.

    Flags (bits of :data:`bsm_ml.catalog.FLAGS`):

    - CENTROID_NOT_CONVERGED: the centroid still moved >= centroid_tol_pix after max_iter.
    - CENTROID_SHIFT: the centroid wandered more than max_shift_pix from its start.
    - STAMP_EDGE: the stamp does not extend edge_nsigma * s on every side of the centroid.
    - MASKED_CORE: a masked pixel within core_nsigma * s of the centroid.
    - NONPOSITIVE_T: S[W] <= 0 or T <= 0 (no positive weighted light).
    - NONPOSITIVE_PSM: P^sm_11 <= 0 or P^sm_22 <= 0 (docs/method.md 11: bright flat galaxies).
    - FLUX_W_UNDEFINED: 1 - T_pix2 / (2 s^2) <= 0.05; only flux_w is NaN.

    Any of the first six sets chi, T_pix2, P^sm, P^sh and flux_w to NaN (never garbage);
    x and y keep the last centroid.

    Raises
    ------
    ValueError for malformed inputs and for a non-finite pixel that is not masked (the message
    names the stamp index).
    """
    if not (np.isfinite(pixel_scale) and pixel_scale > 0):
        raise ValueError(f"pixel_scale must be a positive number of arcsec, got {pixel_scale}")
    if not (np.isfinite(sigma_w_arcsec) and sigma_w_arcsec > 0):
        raise ValueError(f"sigma_w_arcsec must be positive, got {sigma_w_arcsec}")
    images, bad, centres = _as_stack(stamps, masks, centres)
    n, ny, nx = images.shape
    s = sigma_w_arcsec / pixel_scale

    xc, yc, flags = find_centroids(images, centres[:, 0], centres[:, 1], s,
                                   tol=centroid_tol_pix, max_iter=max_iter,
                                   max_shift=max_shift_pix)
    reach = edge_nsigma * s
    off_edge = (xc - reach < 0) | (xc + reach > nx - 1) | (yc - reach < 0) | (yc + reach > ny - 1)
    flags[off_edge] |= FLAGS["STAMP_EDGE"]
    if bad is not None:
        r2 = ((np.arange(nx)[None, None, :] - xc[:, None, None]) ** 2
              + (np.arange(ny)[None, :, None] - yc[:, None, None]) ** 2)
        flags[(bad & (r2 < (core_nsigma * s) ** 2)).any(axis=(1, 2))] |= FLAGS["MASKED_CORE"]

    q = ksb_tensors(weighted_moments(images, xc, yc, s, order=4), s)
    flags[~((q["T"] > 0) & (q["T_pix2"] > 0))] |= FLAGS["NONPOSITIVE_T"]
    flags[~((q["psm"][:, 0, 0] > 0) & (q["psm"][:, 1, 1] > 0))] |= FLAGS["NONPOSITIVE_PSM"]
    flags[~np.isfinite(q["flux_w"])] |= FLAGS["FLUX_W_UNDEFINED"]

    nan_rows = (flags & SHAPE_FLAGS) != 0
    out = {"x": xc, "y": yc, "chi1": q["chi"][:, 0], "chi2": q["chi"][:, 1],
           "T_pix2": q["T_pix2"]}
    for name, tensor in (("psm", q["psm"]), ("psh", q["psh"])):
        for a, b in ((0, 0), (1, 1), (0, 1), (1, 0)):
            out[f"{name}{a + 1}{b + 1}"] = tensor[:, a, b]
    out["flux_w"] = q["flux_w"]
    out = {k: np.where(nan_rows, np.nan, v) if k not in ("x", "y") else v
           for k, v in out.items()}
    out["flags"] = flags
    return {k: out[k] for k in MEASURE_COLUMNS}
