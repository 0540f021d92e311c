"""MetaCalibration images: deconvolve, shear, reconvolve, and the correlated-noise fix.

docs/method.md section 4. For an image I with effective PSF P (optics x pixel, possibly oversampled)
the five MetaCalibration images are

    O_t = [ (I_int * P_int^-1) sheared by g_t ] * P_meta,      drawn with method='no_pixel',

with ``I_int``, ``P_int`` the lanczos15 ``InterpolatedImage`` of the image and of the PSF,
``g_t`` = (0, 0), (+-step, 0), (0, +-step) for noshear, 1p, 1m, 2p, 2m, and the reconvolution
PSF ``P_meta`` the PSF dilated by (1 + 2 step) (the paper's choice; it stays anisotropic) or
optionally a round Gaussian times the pixel (``target="gauss"``). The pixel enters once, via
``P_meta``, which contains it.

Two implementations of the same continuous model:

``method="galsim"``
    The literal GalSim construction (``Convolve(Deconvolve)...shear...drawImage(no_pixel)``),
    the reference (:func:`metacal_galsim_reference`).

``method="fourier"`` (default; 1.8 s per 1000^2 exposure against GalSim's 2.2 s with the
    quintic spline, 1.3 s with ``spline_order=3``: benchmarks/metacal.md)
    Shearing commutes with convolution (area-preserving map), so with S the shear matrix

        O_t(x) = Q_t(S^-1 x),    Q_t^(q) = I_int^(q) P_meta^(S^-1 q) / P_int^(q),

    i.e. deconvolution and reconvolution with the *sheared-back* target are one exact
    multiplication in k-space on the FFT grid of the (zero-padded) image, where I_int^ is the
    image DFT times the lanczos15 transform (exactly GalSim's model). Q_t is band-limited by the
    lanczos kernel (|k| < ~1.07 pi / pixel plus ripples), so it is computed on a 2x oversampled
    grid and evaluated at the sheared positions S^-1 x with a quintic (or cubic) B-spline
    whose prefilter is applied in k-space (the same FFT); noshear needs no resampling (its
    pixels are the even nodes of the fine grid: the spectrum folded onto the image's own grid
    gives them with a quarter-size FFT), and the sheared types transform only the fine-grid
    rows the spline reads. The error of a quintic spline at 2x oversampling is
    <= (w / (2 pi - w))^6 for a mode at w: 1e-5 at half the image Nyquist frequency, 1.4e-3
    at the Nyquist frequency, where the signal is weak. The PSF's k-values at sheared
    arguments are interpolated (cubic spline) from an exact DFT table 16x oversampled
    (error ~1e-6). Measured: max |image - analytic truth| / peak =
    4.7e-5 (GalSim reference: 5.2e-5; the two agree to 1e-5). On white noise they differ near
    the Nyquist frequency: GalSim's InterpolatedImage truncates k at its computed maxk ~ pi /
    pixel, dropping the lanczos band just beyond it, which this implementation keeps.

Correlated-noise fix (docs/method.md section 4.5): a pure-noise image with the same variance (scalar
or map; zero on masked pixels, like the science image) is rotated by 90 degrees, run through the
identical operator, rotated back and added. The post-fix noise variance is twice the (nearly
unit) variance gain of the operator times the input variance (:attr:`MetacalResult.noise_variance`).

Masks: masked (or non-finite) pixels are set to zero before the FFT, so they cannot poison it;
every output pixel within the operator's impulse-response radius (plus the shear displacement)
of a masked pixel is marked in :attr:`MetacalResult.mask`, so downstream stages flag objects that
touch it.

Conventions (docs/method.md section 2): arrays ``I[row, col]``, x = column; shear about the array's
true centre (GalSim's convention), so positions map with the shear matrix about that centre.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import scipy.fft as sfft
from scipy import ndimage

from bsm_ml.catalog import MCAL_TYPES

__all__ = [
    "MCAL_TYPES", "MetacalError", "MetacalOperator", "MetacalResult", "metacal_images",
    "metacalibrate", "metacalibrate_many", "metacal_galsim_reference", "mcal_shears",
]


_LANCZOS_ORDER = 15
_PSF_TABLE_OVERSAMPLE = 16


class MetacalError(ValueError):
    """Raised for MetaCalibration input that would give silently wrong images."""


def mcal_shears(step: float) -> dict:
    """Shear (g1, g2) of each MetaCalibration type (docs/method.md section 4.4)."""
    return {"noshear": (0.0, 0.0), "1p": (step, 0.0), "1m": (-step, 0.0),
            "2p": (0.0, step), "2m": (0.0, -step)}


def shear_matrix(g1: float, g2: float) -> np.ndarray:
    """GalSim's shear matrix S (x, y order): a profile sheared by g is f(S^-1 x)."""
    g2sq = g1 * g1 + g2 * g2
    return np.array([[1 + g1, g2], [g2, 1 - g1]]) / np.sqrt(1 - g2sq)


@functools.lru_cache(maxsize=4)
def _lanczos():
    import galsim
    return galsim.Lanczos(_LANCZOS_ORDER)  # conserve_dc=True, as the 'lanczos15' string


def _lanczos_k(u: np.ndarray) -> np.ndarray:
    """Fourier transform of GalSim's lanczos15 interpolant; u in radians per sample."""
    u = np.asarray(u, dtype=np.float64)
    return _lanczos().kval(np.ascontiguousarray(u.ravel())).reshape(u.shape)


def _bspline_k(w: np.ndarray, order: int) -> np.ndarray:
    """DFT of the cubic or quintic B-spline sampled at integers (the prefilter's denominator)."""
    if order == 3:
        return (4.0 + 2.0 * np.cos(w)) / 6.0
    return (66.0 + 52.0 * np.cos(w) + 2.0 * np.cos(2.0 * w)) / 120.0


def _bspline(x: np.ndarray, order: int) -> np.ndarray:
    """The centred cardinal B-spline of ``order`` (3 or 5) at x (support |x| < (order + 1) / 2)."""
    half = (order + 1) / 2
    out = np.zeros_like(x, dtype=np.float64)
    for k in range(order + 2):
        out += (-1) ** k * math.comb(order + 1, k) * np.maximum(x + half - k, 0.0) ** order
    return out / math.factorial(order)


def spline_resampler(coords: np.ndarray, grid_shape, order: int):
    """Sparse matrix evaluating a B-spline of ``order`` with coefficients on a periodic grid.

    ``coords`` (2, N): fractional (row, column) positions in grid samples. The returned CSR
    matrix M (N x grid size) gives the spline values M @ c.ravel() for coefficients c of
    ``grid_shape``: what ``scipy.ndimage.map_coordinates(c, coords, order=order,
    mode='grid-wrap', prefilter=False)`` computes, as one sparse product that applies to
    many coefficient arrays at once (MetaCalibration resamples the image and the noise-fix
    image of a cell at the same positions, and every cell of an exposure has the same shape).
    """
    import scipy.sparse as sp
    fy, fx = grid_shape
    n = coords.shape[1]
    taps = np.arange(order + 1) - (order - 1) // 2             # offsets of the floor sample
    weights, indices = [], []
    for axis, size in ((0, fy), (1, fx)):
        u = coords[axis]
        base = np.floor(u).astype(np.int64)
        weights.append(_bspline((u - base)[:, None] - taps[None, :], order))   # (N, taps)
        indices.append((base[:, None] + taps[None, :]) % size)
    wy, wx = weights
    iy, ix = indices
    data = (wy[:, :, None] * wx[:, None, :]).reshape(n, -1)
    cols = (iy[:, :, None] * fx + ix[:, None, :]).reshape(n, -1)
    rows = np.repeat(np.arange(n), data.shape[1])
    return sp.csr_matrix((data.ravel(), (rows, cols.ravel())), shape=(n, fy * fx))


def _check_psf(psf_image, psf_pixel_scale, pixel_scale) -> np.ndarray:
    p = np.asarray(psf_image)
    if p.ndim != 2 or p.shape[0] % 2 == 0 or p.shape[1] % 2 == 0:
        raise MetacalError(f"psf_image must be 2-d with odd sizes, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise MetacalError(f"psf_image has {int((~np.isfinite(p)).sum())} non-finite pixels")
    if not (np.isfinite(psf_pixel_scale) and psf_pixel_scale > 0
            and np.isfinite(pixel_scale) and pixel_scale > 0):
        raise MetacalError(f"pixel scales must be positive, got psf_pixel_scale="
                           f"{psf_pixel_scale}, pixel_scale={pixel_scale}")
    if psf_pixel_scale > pixel_scale * (1 + 1e-9):
        raise MetacalError(f"psf_pixel_scale {psf_pixel_scale} arcsec is coarser than the image "
                           f"pixel_scale {pixel_scale} arcsec; the PSF must be sampled at least "
                           f"as finely as the image")
    total = p.sum()
    if not abs(total - 1.0) < 1e-3:
        raise MetacalError(f"psf_image must have unit sum, got {total:.6g}")
    if min(p.shape) * psf_pixel_scale < 3 * pixel_scale:
        raise MetacalError(f"psf_image {p.shape} at {psf_pixel_scale} arcsec spans fewer than 3 "
                           f"image pixels of {pixel_scale} arcsec; wrong psf_pixel_scale?")
    return np.asarray(p, dtype=np.float64)


@functools.lru_cache(maxsize=16)
def _shared_resampler(shape, padded, s: int, sinv: tuple, order: int):
    """The resampling matrix of :meth:`MetacalOperator._resampler` (cached across operators)."""
    # Output pixel (row j, col i) at x = S^-1 (i - cx, j - cy) about the true centre;
    # fine-grid node m sits at m / s - c.
    sinv = np.reshape(sinv, (2, 2))
    m_yx = s * np.array([[sinv[1, 1], sinv[1, 0]], [sinv[0, 1], sinv[0, 0]]])
    c = np.array([(shape[0] - 1) / 2, (shape[1] - 1) / 2])
    offset = s * c - m_yx @ c
    jj, ii = np.indices(shape)
    coords = m_yx @ np.stack([jj.ravel(), ii.ravel()]).astype(np.float64) + offset[:, None]
    return spline_resampler(coords, (s * padded[0], s * padded[1]), order)


@functools.lru_cache(maxsize=16)
def _pruned_resampler(shape, padded, s: int, sinv: tuple, order: int):
    """:func:`_shared_resampler` restricted to the fine-grid rows it reads: (rows, matrix).

    The spline taps of a cell's output pixels touch ~140 of the 168 rows of a 67-pixel cell's
    fine grid; the inverse FFT's last pass is then run on those rows only, and the matrix's
    columns index the rows kept (row ``rows[i]`` becomes row ``i``).
    """
    import scipy.sparse as sp
    full = _shared_resampler(shape, padded, s, sinv, order)
    fx = s * padded[1]
    row_of = full.indices // fx
    rows = np.unique(row_of)
    position = np.zeros(s * padded[0], dtype=np.int64)
    position[rows] = np.arange(len(rows))
    cols = position[row_of] * fx + full.indices % fx
    matrix = sp.csr_matrix((full.data, cols, full.indptr), shape=(full.shape[0], len(rows) * fx))
    rows.flags.writeable = False
    return rows, matrix


#: Relative bound on the truncation error of the series in :func:`psf_dft_mapped` (the
#: k-table's cubic interpolation, the other way, is accurate to ~1e-6 of P^(0)).
PSF_DFT_SERIES_TOL = 1e-10


def psf_dft_mapped(psf_image: np.ndarray, psf_pixel_scale: float, matrices,
                   qx: np.ndarray, qy: np.ndarray, tol: float = PSF_DFT_SERIES_TOL) -> list:
    """The PSF image's DFT at the mapped frequencies A q of a tensor grid, without a k-table.

    Returns, for each 2 x 2 matrix A (x, y order; e.g. the dilation times a type's inverse
    shear) of ``matrices``, D[j, i] = sum_m P_m exp(-i (A q_ij) . x_m) for q_ij = (qx[i], qy[j])
    (arcsec^-1), x_m the pixel centres about the image centre (arcsec). With
    (A q) . x = qx (A00 x + A10 y) + qy (A01 x + A11 y), three of the four terms factor: the
    sum over rows y at A11 qy, a phase in (qy, x) and the sum over columns x at A00 qx, each a
    matrix product. The fourth, exp(-i A10 qx y), is summed as its Taylor series in A10 qx y:
    exact for a diagonal A (noshear, 1p, 1m); for the g2 types truncated after the first order
    n whose remainder bound sum_m |P_m| |A10 qx_max y_m|^(n+1) / (n+1)! is below ``tol``
    sum_m |P_m| (n ~ 11 at A10 = 0.01 for a 5" PSF stamp at the Euclid-like k_cut). Matrices
    with the same A11 and |A10| (the 2p and 2m types) share the sum over rows.
    """
    p = np.asarray(psf_image, dtype=np.float64)
    my, mx = p.shape
    ys = (np.arange(my) - (my - 1) / 2) * psf_pixel_scale
    xs = (np.arange(mx) - (mx - 1) / 2) * psf_pixel_scale
    qx = np.asarray(qx, dtype=np.float64)
    row_weight = np.abs(p).sum(axis=1)
    rows = {}                          # (A11, |A10|) -> the row sums of P y^k, (j, n, x)
    out = []
    for a in matrices:
        a = np.asarray(a, dtype=np.float64)
        key = (float(a[1, 1]), abs(float(a[1, 0])))
        if key not in rows:
            z = abs(a[1, 0]) * np.abs(qx).max() * np.abs(ys)     # |A10 qx y| bound per row
            n, term = 0, row_weight * z
            while a[1, 0] != 0 and term.sum() > tol * row_weight.sum():
                n += 1
                term = term * z / (n + 1)
            powers = ys[:, None] ** np.arange(n + 1)[None, :]                 # (y, n)
            stack = (powers[:, :, None] * p[:, None, :]).reshape(my, -1)      # (y, n * x)
            phase = a[1, 1] * np.outer(qy, ys)        # real products: half a complex one's cost
            rows[key] = (np.cos(phase) @ stack - 1j * (np.sin(phase) @ stack)).reshape(
                len(qy), n + 1, mx)
        g = rows[key] * np.exp(-1j * a[0, 1] * np.outer(qy, xs))[:, None, :]
        h = g @ np.exp(-1j * a[0, 0] * np.outer(xs, qx))                      # (j, n, i)
        coef = -1j * a[1, 0] * qx
        d = h[:, -1]
        for k in range(h.shape[1] - 2, -1, -1):          # Horner: sum_k h_k coef^k / k!
            d = h[:, k] + d * coef / (k + 1)
        out.append(d)
    return out


@functools.lru_cache(maxsize=64)
def _gain_resampler(shape, padded, s: int, sinv: tuple, order: int, offset: tuple):
    """Resampling matrix of the pixels around a unit pixel at the centre of ``shape`` that the
    shear has moved by (S^-1 - 1) ``offset`` (x, y; see :meth:`MetacalOperator.noise_gain`)."""
    sinv = np.reshape(sinv, (2, 2))
    cy, cx = shape[0] // 2, shape[1] // 2
    jj, ii = np.indices(shape)
    d = np.stack([ii.ravel() - cx, jj.ravel() - cy]).astype(np.float64)    # (x, y) offsets
    u = sinv @ d + ((sinv - np.eye(2)) @ np.asarray(offset, dtype=np.float64))[:, None]
    coords = s * np.stack([cy + u[1], cx + u[0]])
    return spline_resampler(coords, (s * padded[0], s * padded[1]), order)


class MetacalOperator:
    """The five MetaCalibration maps for one PSF, reusable over many images (cells).

    Parameters
    ----------
    psf_image : (my, mx) array
        Effective PSF (pixel included), odd sizes, centred on the central pixel, unit sum.
    psf_pixel_scale, pixel_scale : float
        Arcsec per pixel of the PSF image and of the images to be processed.
    step : float
        MetaCalibration shear gamma (docs/method.md 4.4; Delta gamma = 2 step).
    target : {"dilate", "gauss"}
        Reconvolution PSF: the PSF dilated by (1 + 2 |step|) (default, docs/method.md 4.3), or a round
        Gaussian convolved with the image pixel, with the smallest sigma whose transform lies
        below the dilated PSF's modulus |P^((1 + 2 step) k)| everywhere inside the image band
        |k_x|, |k_y| <= pi / pixel_scale where that modulus exceeds 1e-3 (so the reconvolution
        does not amplify noise where the PSF carries signal).
    pad : int
        Zero padding (image pixels) on each side before the FFT; must exceed the impulse
        response radius so that the cyclic convolution equals the linear one.
    spline_order : {5, 3}
        B-spline order of the sheared resampling on the 2x grid: 5 (error <= 1.4e-3 at the
        image Nyquist frequency, 1e-5 at half of it) or 3 (1.2e-2 and 4e-4; ~2x faster).
    k_cut : float
        Largest |k_x|, |k_y| kept, in units of pi / pixel_scale (<= 2, the fine-grid Nyquist).
        The lanczos15 transform is < 6e-4 beyond 1.5.
    psf_kmin : float
        Regularisation of the deconvolution: 1 / P^ becomes P^* / (|P^|^2 + psf_kmin^2), which
        is exact to 1e-10 where |P^| > 1e-5 psf_kmin and smoothly drops k-modes that the PSF
        has suppressed (0 / 0 beyond its band limit; the signal there is < psf_kmin).
    mask_threshold : float
        A masked input pixel marks every output pixel where the impulse response exceeds
        ``mask_threshold`` times its peak (:attr:`mask_radius`).
    psf_transform : {"table", "direct"}
        How the dilated target's transform at the sheared frequencies is evaluated: cubic
        interpolation in a 16x oversampled k-table of the PSF (built at construction, ~0.3 s
        for a 255^2 PSF image), or :func:`psf_dft_mapped` on each kernel's grid (no table,
        several times cheaper; the two agree to the table's ~1e-6 of P^(0)). "direct" applies to the "dilate"
        target; the "gauss" target's sigma still builds the table.
    gain_shape : (ny, nx), optional
        Measure :meth:`noise_gain` on the kernels of images of this shape (the cells), with the
        unit pixel at the centre and the sheared output positions moved as they are in the
        larger image of the default; None: the default, an image large enough for the moves.
        The band-edge ringing of the response sums over the FFT period of the shape, so the
        gains differ from the default's by up to ~1.5e-4 (sheared types) and 1.5e-3 (noshear,
        whose default image is 4 pad + 1 pixels wide) for a well-sampled PSF, <= 8e-6 for the
        5x oversampled Euclid-like Airy, and their ratios within a pair (1p / 1m, 2p / 2m) by
        < 1e-5 (tests/test_metadetect_metacal.py).

    The operator caches its k-space kernels per padded image shape: process cells of one shape.
    """

    def __init__(self, psf_image, psf_pixel_scale: float, pixel_scale: float, *,
                 step: float = 0.01, target: str = "dilate", pad: int = 32,
                 k_cut: float = 1.5, psf_kmin: float = 1e-5, mask_threshold: float = 1e-2,
                 spline_order: int = 5, psf_transform: str = "table", gain_shape=None):
        self.psf_image = _check_psf(psf_image, psf_pixel_scale, pixel_scale)
        if psf_transform not in ("table", "direct"):
            raise MetacalError(f"psf_transform must be 'table' or 'direct', got "
                               f"{psf_transform!r}")
        self.psf_transform = psf_transform
        self.gain_shape = None if gain_shape is None else tuple(int(n) for n in gain_shape)
        if target not in ("dilate", "gauss"):
            raise MetacalError(f"target must be 'dilate' or 'gauss', got {target!r}")
        if not (np.isfinite(step) and 0 < step < 0.1):
            raise MetacalError(f"step must be in (0, 0.1), got {step}")
        if not 1.0 < k_cut <= 2.0:
            raise MetacalError(f"k_cut must be in (1, 2], got {k_cut}")
        self.psf_pixel_scale = float(psf_pixel_scale)
        self.pixel_scale = float(pixel_scale)
        self.step = float(step)
        self.target = target
        self.pad = int(pad)
        self.oversample = 2
        self.q_cut = k_cut * np.pi / self.pixel_scale
        self.psf_kmin = float(psf_kmin)
        self.mask_threshold = float(mask_threshold)
        if spline_order not in (3, 5):
            raise MetacalError(f"spline_order must be 3 or 5, got {spline_order}")
        self.spline_order = int(spline_order)
        self.shears = mcal_shears(self.step)
        self.dilation = 1.0 + 2.0 * abs(self.step)
        self._inverse_shears = {t: np.linalg.inv(shear_matrix(*g)) for t, g in self.shears.items()}
        self._table = None
        if psf_transform == "table":
            self._build_psf_table()
        self.gauss_sigma = self._gauss_sigma() if target == "gauss" else None
        self._kernels = {}
        self._impulse = {}

    # -- the PSF's Fourier transform (GalSim's InterpolatedImage model) ------------------
    def _psf_dft(self, qy: np.ndarray, qx: np.ndarray) -> np.ndarray:
        """Exact DFT sum_m P_m exp(-i q.x_m) on the tensor grid qy x qx (arcsec^-1)."""
        my, mx = self.psf_image.shape
        ys = (np.arange(my) - (my - 1) / 2) * self.psf_pixel_scale
        xs = (np.arange(mx) - (mx - 1) / 2) * self.psf_pixel_scale
        ey = np.exp(-1j * np.outer(qy, ys))
        ex = np.exp(-1j * np.outer(xs, qx))
        return ey @ self.psf_image @ ex

    def _build_psf_table(self):
        # Table of the PSF DFT for interpolation at sheared/dilated arguments; the DFT is
        # band-limited in position to the stamp, so 16x the critical k-sampling makes cubic
        # interpolation accurate to ~(1/31)^4 ~ 1e-6.
        extent = max(self.psf_image.shape) * self.psf_pixel_scale
        self._dq = 2 * np.pi / (_PSF_TABLE_OVERSAMPLE * extent)
        qmax = self.q_cut * self.dilation * (1 + 3 * abs(self.step)) + 4 * self._dq
        self._nq = int(np.ceil(qmax / self._dq))
        q = self._dq * np.arange(-self._nq, self._nq + 1)
        table = self._psf_dft(q, q)
        self._table = (ndimage.spline_filter(table.real, order=3, mode="nearest"),
                       ndimage.spline_filter(table.imag, order=3, mode="nearest"))

    def release_psf_table(self) -> None:
        """Free the PSF's k-table (tens of MB; rebuilt, identically, when a kernel for a new
        image shape needs it). MetaDetection with a PSF varying across the exposure keeps one
        operator per cell, whose kernels are built once."""
        self._table = None

    def psf_k(self, qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
        """FT of the lanczos15-interpolated PSF at arbitrary (qx, qy), arcsec^-1 (interpolated)."""
        if self._table is None:
            self._build_psf_table()
        cy = qy / self._dq + self._nq
        cx = qx / self._dq + self._nq
        if np.any(np.abs(qx) > self._dq * (self._nq - 2)) or np.any(
                np.abs(qy) > self._dq * (self._nq - 2)):
            raise AssertionError("PSF k-table too small")  # internal invariant
        coords = np.stack([cy.ravel(), cx.ravel()])
        table_re, table_im = self._table
        re = ndimage.map_coordinates(table_re, coords, order=3, prefilter=False)
        im = ndimage.map_coordinates(table_im, coords, order=3, prefilter=False)
        lk = _lanczos_k(qx * self.psf_pixel_scale) * _lanczos_k(qy * self.psf_pixel_scale)
        return (re + 1j * im).reshape(qx.shape) * lk

    def _gauss_sigma(self) -> float:
        # Smallest sigma with exp(-sigma^2 k^2 / 2) pix(k) <= |P^(dilation k)| in the image band.
        band = np.pi / self.pixel_scale
        kk = np.linspace(band / 64, band, 64)
        phi = np.linspace(0, np.pi, 73)
        qx = np.outer(np.cos(phi), kk)
        qy = np.outer(np.sin(phi), kk)
        inside = (np.abs(qx) <= band) & (np.abs(qy) <= band)
        mod = np.abs(self.psf_k(self.dilation * qx, self.dilation * qy))
        pix = np.abs(np.sinc(qx * self.pixel_scale / (2 * np.pi))
                     * np.sinc(qy * self.pixel_scale / (2 * np.pi)))
        # Where the PSF has (almost) no power the condition is moot: the signal is gone.
        use = inside & (mod > 1e-3)
        ratio = np.minimum(mod / pix, 1.0)
        sig2 = -2 * np.log(ratio[use]) / (qx[use] ** 2 + qy[use] ** 2)
        return float(np.sqrt(max(sig2.max(), 0.0)))

    def target_k(self, qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
        """FT of the reconvolution PSF P_meta at (qx, qy)."""
        if self.target == "dilate":
            return self.psf_k(self.dilation * qx, self.dilation * qy)
        s = self.gauss_sigma
        pix = (np.sinc(qx * self.pixel_scale / (2 * np.pi))
               * np.sinc(qy * self.pixel_scale / (2 * np.pi)))
        return np.exp(-0.5 * s * s * (qx * qx + qy * qy)) * pix

    def target_galsim(self, real_space: bool = False):
        """P_meta as a GalSim object (for drawing and for the reference implementation).

        ``real_space``: for real-space drawing only, without the search for the transform's
        extent (maxk, stepk), which is most of the object's cost and which such a drawing does
        not use (the same pixels, bit for bit)."""
        import galsim
        if self.target == "dilate":
            extent = dict(calculate_maxk=False, calculate_stepk=False) if real_space else {}
            psf = galsim.InterpolatedImage(galsim.Image(self.psf_image, scale=self.psf_pixel_scale),
                                           x_interpolant=f"lanczos{_LANCZOS_ORDER}", **extent)
            return psf.dilate(self.dilation)
        return galsim.Convolve(galsim.Gaussian(sigma=self.gauss_sigma),
                               galsim.Pixel(self.pixel_scale))

    @functools.cached_property
    def psf_meta_image(self) -> np.ndarray:
        """P_meta drawn (no_pixel: it contains the pixel) at psf_pixel_scale, the PSF's shape."""
        my, mx = self.psf_image.shape
        im = self.target_galsim(real_space=True).drawImage(nx=mx, ny=my,
                                                           scale=self.psf_pixel_scale,
                                                           method="no_pixel")
        return im.array.astype(np.float64)

    # -- k-space kernels per padded shape --------------------------------------------------
    def _padded_shape(self, shape) -> tuple[int, int]:
        return tuple(sfft.next_fast_len(n + 2 * self.pad, real=True) for n in shape)

    def _kernel_grid(self, padded: tuple[int, int]):
        """The kernels' frequencies: indices ky (fft order), kx (rfft) on the oversampled grid
        of ``padded`` kept by |q| <= q_cut, and q = (qy, qx) in arcsec^-1."""
        ny, nx = padded
        s = self.oversample
        p = self.pixel_scale
        ky_max = min(int(np.floor(self.q_cut * ny * p / (2 * np.pi))), s * ny // 2 - 1)
        kx_max = min(int(np.floor(self.q_cut * nx * p / (2 * np.pi))), s * nx // 2 - 1)
        ky = np.concatenate([np.arange(0, ky_max + 1), np.arange(-ky_max, 0)])
        kx = np.arange(0, kx_max + 1)
        return ky, kx, 2 * np.pi * ky / (ny * p), 2 * np.pi * kx / (nx * p)

    def psf_transforms(self, shape, images=None, tol: float = PSF_DFT_SERIES_TOL):
        """The PSF transforms in the kernels of images of ``shape`` (docs/method.md 4.3).

        Returns (den, num): den (n, ky, kx) the lanczos-interpolated transform P^(q) on the
        kernel grid, num {type: (n, ky, kx)} the dilated target's P^(dilation S_t^-1 q)
        (:func:`psf_dft_mapped`, series to ``tol``), for each of ``images`` (n, my, mx) at
        ``psf_pixel_scale``; default the operator's PSF (n = 1). Both are linear in the image:
        for a PSF that is a combination sum_k c_k B_k of basis images (a PSFEx model), the
        coefficient-weighted sums of the basis images' transforms are the PSF's, and
        :meth:`set_psf_transforms` gives them to an operator. "direct" psf_transform with
        the "dilate" target only.
        """
        if not (self.psf_transform == "direct" and self.target == "dilate"):
            raise MetacalError("psf_transforms needs psf_transform='direct' and target='dilate'")
        images = self.psf_image[None] if images is None else np.asarray(images, np.float64)
        if images.ndim != 3 or images.shape[1:] != self.psf_image.shape:
            raise MetacalError(f"psf_transforms: images must be (n,) + {self.psf_image.shape}, "
                               f"got {images.shape}")
        _, _, qy, qx = self._kernel_grid(self._padded_shape(shape))
        QX, QY = np.meshgrid(qx, qy)
        ps = self.psf_pixel_scale
        a = [self.dilation * self._inverse_shears[t] for t in MCAL_TYPES]
        lk = [(_lanczos_k((m[0, 0] * QX + m[0, 1] * QY) * ps),
               _lanczos_k((m[1, 0] * QX + m[1, 1] * QY) * ps)) for m in a]
        lk_den = _lanczos_k(qx * ps)[None, :] * _lanczos_k(qy * ps)[:, None]
        my, mx = self.psf_image.shape
        ey = np.exp(-1j * np.outer(qy, (np.arange(my) - (my - 1) / 2) * ps))
        ex = np.exp(-1j * np.outer((np.arange(mx) - (mx - 1) / 2) * ps, qx))
        den = np.stack([ey @ im @ ex * lk_den for im in images])
        maps = [psf_dft_mapped(im, ps, a, qx, qy, tol) for im in images]
        num = {t: np.stack([d[i] * lk[i][0] * lk[i][1] for d in maps])
               for i, t in enumerate(MCAL_TYPES)}
        return den, num

    def set_psf_transforms(self, shape, den, num) -> None:
        """Use the PSF transforms (den (ky, kx), num {type: (ky, kx)}, as one image's
        :meth:`psf_transforms`) for the kernels of images of ``shape``, instead of computing
        them from the PSF image; before the first image of that shape is processed."""
        padded = self._padded_shape(shape)
        ky, kx, _, _ = self._kernel_grid(padded)
        if any((padded, t) in self._kernels for t in MCAL_TYPES):
            raise MetacalError("set_psf_transforms: kernels for this shape are already built")
        for name, arr in [("den", den)] + [(t, num[t]) for t in MCAL_TYPES]:
            if np.shape(arr) != (len(ky), len(kx)):
                raise MetacalError(f"set_psf_transforms: {name} must be {(len(ky), len(kx))}, "
                                   f"got {np.shape(arr)}")
        self._kernels[("den", padded)] = np.asarray(den)
        self._kernels[("num", padded)] = {t: np.asarray(num[t]) for t in MCAL_TYPES}

    def _kernel(self, padded: tuple[int, int], mcal_type: str):
        key = (padded, mcal_type)
        if key in self._kernels:
            return self._kernels[key]
        ny, nx = padded
        s = self.oversample
        p = self.pixel_scale
        # Frequencies kept: |q| <= q_cut on the oversampled grid (fft order in y, rfft in x).
        ky, kx, qy, qx = self._kernel_grid(padded)
        ky_max = int(ky.max())
        QX, QY = np.meshgrid(qx, qy)
        lk = _lanczos_k(qx * p)[None, :] * _lanczos_k(qy * p)[:, None]
        den_key = ("den", padded)       # the same for every type: computed once per shape
        num_key = ("num", padded)       # "direct": all five types at once (2p, 2m share work)
        direct = self.psf_transform == "direct" and self.target == "dilate"
        if direct and num_key not in self._kernels:
            d, nums = self.psf_transforms(tuple(n - 2 * self.pad for n in padded))
            self._kernels[den_key] = d[0]
            self._kernels[num_key] = {t: v[0] for t, v in nums.items()}
        if den_key not in self._kernels:
            self._kernels[den_key] = self._psf_dft(qy, qx) * (
                _lanczos_k(qx * self.psf_pixel_scale)[None, :]
                * _lanczos_k(qy * self.psf_pixel_scale)[:, None])
        den = self._kernels[den_key]
        sinv = np.linalg.inv(shear_matrix(*self.shears[mcal_type]))
        if direct:
            num = self._kernels[num_key].pop(mcal_type)
        else:
            num = self.target_k(sinv[0, 0] * QX + sinv[0, 1] * QY,
                                sinv[1, 0] * QX + sinv[1, 1] * QY)
        # Regularised division: exact where |P^| >> psf_kmin, smoothly zero where the PSF
        # carries no signal (a sharp cut there would ring in real space).
        kern = lk * num * np.conj(den) / (np.abs(den) ** 2 + self.psf_kmin ** 2)
        # The factor oversample^2 turns the fine inverse DFT into samples of Q (module
        # docstring). Sheared types: B-spline prefilter applied here, in k-space. noshear
        # needs no resampling (its output pixels are fine-grid nodes).
        kern = kern * (s * s)
        if mcal_type != "noshear":
            w_y = 2 * np.pi * ky / (s * ny)
            w_x = 2 * np.pi * kx / (s * nx)
            kern = kern / (_bspline_k(w_y, self.spline_order)[:, None]
                           * _bspline_k(w_x, self.spline_order)[None, :])
        # Gather map from the rfft2 of the padded image (kx > nx/2 via Hermitian symmetry).
        direct = kx <= nx // 2
        gather = dict(ky=ky % ny, ky_neg=(-ky) % ny, kx_direct=kx[direct],
                      kx_conj=(nx - kx[~direct]) % nx, n_direct=int(direct.sum()))
        out = (kern, ky_max, gather)
        self._kernels[key] = out
        return out

    def inverse_shear(self, mcal_type: str) -> np.ndarray:
        """S^-1 of a type's shear (x, y order)."""
        return self._inverse_shears[mcal_type]

    def _kept_modes(self, f: np.ndarray, padded) -> np.ndarray:
        """The k-modes the kernels keep (|q| <= q_cut, the same for every type), gathered from
        the rfft2s ``f`` (n, ...) of n images zero-padded to ``padded``."""
        kern, _, gth = self._kernel(padded, "noshear")
        spec = np.empty((len(f),) + kern.shape, dtype=np.complex128)
        nd = gth["n_direct"]
        spec[:, :, :nd] = f[:, gth["ky"][:, None], gth["kx_direct"][None, :]]
        spec[:, :, nd:] = np.conj(f[:, gth["ky_neg"][:, None], gth["kx_conj"][None, :]])
        return spec

    def _type_pixels(self, modes: np.ndarray, padded, shape, mcal_type: str) -> list:
        """Output images of ``shape`` of one type from n images' :meth:`_kept_modes`.

        Q_t lives on the 2x oversampled grid (module docstring); one batched inverse FFT for
        all n images, doing only the work the output pixels need:

        - noshear: its output pixels are the even fine-grid nodes, which are the samples of the
          spectrum folded onto the image's own padded grid (k and k +- N give the same phase
          at even nodes), so a quarter-size inverse FFT gives them;
        - sheared types: the B-spline coefficients on the fine grid, the first pass of the
          inverse FFT on the spectrum's non-zero columns only, the last pass on the rows the
          spline reads (:func:`_pruned_resampler`), then one sparse product for all n.

        Both equal the full fine-grid transform sampled or resampled at the output pixels to
        rounding (1e-15 of the peak; tests/test_metadetect_metacal.py).
        """
        kern, ky_max, _ = self._kernel(padded, mcal_type)
        spec = modes * kern
        n, nk = len(spec), kern.shape[1]
        s = self.oversample
        if mcal_type == "noshear":
            py, px = padded
            folded = np.zeros((n, py, nk), dtype=np.complex128)
            folded[:, :ky_max + 1] = spec[:, :ky_max + 1]
            folded[:, py - ky_max:] += spec[:, ky_max + 1:]
            # The half spectrum of the folded grid: bin b gets kx = b and, via Hermitian
            # symmetry, kx = b - px (conj of (-ky, px - b)), where px - b < nk.
            half = np.zeros((n, py, px // 2 + 1), dtype=np.complex128)
            m = min(nk, px // 2 + 1)
            half[:, :, :m] = folded[:, :, :m]
            b = np.arange(px - nk + 1, px // 2 + 1)
            if len(b):
                half[:, :, b] += np.conj(folded[:, (-np.arange(py)) % py][:, :, px - b])
            # irfft2 normalises by 1 / (py px), the fine grid's by 1 / (s^2 py px).
            out = sfft.irfft2(half, s=(py, px))[:, :shape[0], :shape[1]] * (1.0 / (s * s))
            return list(np.ascontiguousarray(out))
        fy, fx = s * padded[0], s * padded[1]
        z = np.zeros((n, fy, nk), dtype=np.complex128)
        z[:, :ky_max + 1] = spec[:, :ky_max + 1]
        z[:, fy - ky_max:] = spec[:, ky_max + 1:]
        rows, matrix = self._resampler(shape, mcal_type)
        coeffs = sfft.irfft(sfft.ifft(z, axis=1)[:, rows], n=fx, axis=2)
        values = matrix @ coeffs.reshape(n, -1).T
        return [v.reshape(shape) for v in values.T]

    def _resampler(self, shape, mcal_type: str):
        """The fine-grid rows read and the sparse map from them to the output pixels of a
        sheared type (:func:`_pruned_resampler`).

        It depends on the shape, the shear and the spline only, not on the PSF, so operators
        of different PSFs (one per cell with a varying PSF model) share it."""
        return _pruned_resampler(tuple(shape), self._padded_shape(shape), self.oversample,
                                 tuple(self.inverse_shear(mcal_type).ravel()),
                                 self.spline_order)

    def apply_all(self, images: list) -> list[dict]:
        """MetaCalibration images of every type for several finite images of one shape.

        Returns one ``{type: image}`` per input. The inputs are Fourier transformed once for
        all five types (one batched FFT), each type's fine-grid coefficients are one batched
        inverse FFT, and the sheared types resample all inputs in one sparse product.
        """
        images = [np.asarray(im, dtype=np.float64) for im in images]
        shape = images[0].shape
        if any(im.shape != shape for im in images):
            raise MetacalError("apply_all: the images must have one shape")
        padded = self._padded_shape(shape)
        modes = self._kept_modes(sfft.rfft2(np.stack(images), s=padded), padded)
        out = [{} for _ in images]
        for t in MCAL_TYPES:
            for o, p in zip(out, self._type_pixels(modes, padded, shape, t)):
                o[t] = p
        return out

    def apply(self, image: np.ndarray, mcal_type: str) -> np.ndarray:
        """MetaCalibration image of type ``mcal_type`` for a finite image (same shape, float64).

        No noise fix, no mask handling: see :func:`metacalibrate`.
        """
        image = np.asarray(image, dtype=np.float64)
        padded = self._padded_shape(image.shape)
        modes = self._kept_modes(sfft.rfft2(image[None], s=padded), padded)
        return self._type_pixels(modes, padded, image.shape, mcal_type)[0]

    def impulse_response(self, mcal_type: str) -> np.ndarray:
        """Response to a unit pixel at the centre of a (4 pad + 1)^2 image (cached)."""
        if mcal_type not in self._impulse:
            n = 4 * self.pad + 1
            delta = np.zeros((n, n))
            delta[n // 2, n // 2] = 1.0
            self._impulse[mcal_type] = self.apply(delta, mcal_type)
        return self._impulse[mcal_type]

    def noise_gain(self, mcal_type: str) -> float:
        """Output/input variance ratio for white noise: the sum of the squared impulse response.

        For sheared types it is averaged over unit pixels that the shear moves by fractions
        (fx, fy) of a pixel spread over [0, 1/2]^2 (a Latin square), because the spline
        resampling damps the band edge by a fraction-dependent amount (~2 % in variance).
        """
        key = ("gain", mcal_type)
        if key not in self._impulse:
            fracs = [(0.0, 0.0)] if mcal_type == "noshear" else [
                (0.0, 0.25), (0.125, 0.5), (0.25, 0.0), (0.375, 0.375), (0.5, 0.125)]
            offsets = [(int(round(fx / self.step)), int(round(fy / self.step)))
                       for fx, fy in fracs]
            if self.gain_shape is not None and mcal_type == "noshear":
                delta = np.zeros(self.gain_shape)
                delta[self.gain_shape[0] // 2, self.gain_shape[1] // 2] = 1.0
                gains = [np.sum(self.apply(delta, mcal_type) ** 2)]
            elif self.gain_shape is not None:
                gains = self._gains_in(self.gain_shape, mcal_type, offsets)
            else:
                n = 2 * (max(max(o) for o in offsets) + 2 * self.pad) + 1
                gains = []
                for ox, oy in offsets:
                    delta = np.zeros((n, n))
                    delta[n // 2 + oy, n // 2 + ox] = 1.0
                    gains.append(np.sum(self.apply(delta, mcal_type) ** 2))
            self._impulse[key] = float(np.mean(gains))
        return self._impulse[key]

    def linear_noise_factor(self, weights) -> float:
        """How much the noise of the noshear image correlates for the linear statistic
        L = sum_i w_i O_i (docs/method.md 5.8):

            var(L) / (sigma_O^2 sum_i w_i^2) = sum_j (O^T w)_j^2 / (G sum_i w_i^2)

        for white input noise, with sigma_O^2 = G var_in the image's pixel variance
        (:meth:`noise_gain`): 1 for white output noise. The noshear map is a convolution whose
        impulse response h has |h^| = |h~^|, so |O^T w| = |O w| for a ``weights`` array that
        holds the pattern with room for the response around it (the output is cut to its
        shape). The 90-degree rotated noise-fix image adds the same for a pattern symmetric
        under that rotation, so the ratio holds for the post-fix noise too."""
        w = np.asarray(weights, dtype=np.float64)
        return float(np.sum(self.apply(w, "noshear") ** 2)
                     / (self.noise_gain("noshear") * np.sum(w ** 2)))

    def _gains_in(self, shape, mcal_type: str, offsets) -> list:
        """The sums of squares of :meth:`noise_gain` from a unit pixel at the centre of an
        image of ``shape``: its fine-grid response, resampled where the pixels around the unit
        pixel at ``offset`` (x, y) of the large image land (the output positions relative to
        that pixel are S^-1 d + (S^-1 - 1) offset for integer d). Equal to the large image's
        sums where the response has decayed within ``shape`` (it is the same continuous map)."""
        delta = np.zeros(shape)
        delta[shape[0] // 2, shape[1] // 2] = 1.0
        padded = self._padded_shape(shape)
        modes = self._kept_modes(sfft.rfft2(delta[None], s=padded), padded)
        kern, ky_max, _ = self._kernel(padded, mcal_type)
        spec = modes[0] * kern
        s = self.oversample
        fy, fx = s * padded[0], s * padded[1]
        # The B-spline coefficients on the whole fine grid (the response's tails included).
        z = np.zeros((fy, fx // 2 + 1), dtype=np.complex128)
        z[:ky_max + 1, :kern.shape[1]] = spec[:ky_max + 1]
        z[fy - ky_max:, :kern.shape[1]] = spec[ky_max + 1:]
        coeffs = sfft.irfft2(z, s=(fy, fx)).ravel()
        sinv = tuple(self.inverse_shear(mcal_type).ravel())
        return [float(np.sum((_gain_resampler(tuple(shape), padded, self.oversample, sinv,
                                              self.spline_order, tuple(o)) @ coeffs) ** 2))
                for o in offsets]

    @functools.cached_property
    def mask_radius(self) -> float:
        """Radius (pixels) beyond which a masked pixel's influence is < mask_threshold.

        Measured on the impulse responses of all five types, with the unit pixel placed where
        the shear moves it by half a pixel (the resampled band-edge ringing is widest there).
        """
        off = int(round(0.5 / self.step))
        n = 2 * (off + 2 * self.pad) + 1
        c = n // 2
        y, x = np.indices((n, n)) - c
        radius = 0.0
        for t in MCAL_TYPES:
            delta = np.zeros((n, n))
            delta[c, c + off] = 1.0
            h = np.abs(self.apply(delta, t))
            sx, sy = shear_matrix(*self.shears[t]) @ np.array([off, 0.0])
            big = h > self.mask_threshold * h.max()
            radius = max(radius, float(np.hypot(x[big] - sx, y[big] - sy).max()))
        return radius


@dataclasses.dataclass
class MetacalResult:
    """The five MetaCalibration images of one exposure (or cell) and their noise.

    Attributes
    ----------
    images : dict str -> (ny, nx) float64 array
        One image per type in ``MCAL_TYPES``, at the exposure's pixel scale and shape.
    psf_image : (my, mx) float64 array
        The reconvolution PSF P_meta drawn at ``psf_pixel_scale`` (same for all five types).
    psf_pixel_scale : float
        Arcsec per pixel of ``psf_image``.
    noise_variance : dict str -> float or (ny, nx) array
        Per-pixel noise variance of each image after the fix (2 x gain x input variance; the
        gain is ~1 for the dilated target). Detection thresholds and S/N use it (docs/method.md 4.5).
    mask : (ny, nx) bool array
        True where an output pixel is within reach of a masked input pixel (flag objects there).
    step, target : the MetaCalibration settings used.
    """

    images: dict
    psf_image: np.ndarray
    psf_pixel_scale: float
    noise_variance: dict
    mask: np.ndarray
    step: float
    target: str

    def as_dict(self) -> dict:
        """{type: (image, psf_image)}, the :func:`metacal_images` return value."""
        return {t: (self.images[t], self.psf_image) for t in MCAL_TYPES}


def metacal_galsim_reference(image: np.ndarray, operator: MetacalOperator) -> dict:
    """The literal GalSim construction of docs/method.md section 4 (the reference): {type: image}."""
    import galsim
    p = operator.pixel_scale
    img = galsim.InterpolatedImage(galsim.Image(np.asarray(image, np.float64), scale=p),
                                   x_interpolant=f"lanczos{_LANCZOS_ORDER}")
    psf = galsim.InterpolatedImage(galsim.Image(operator.psf_image,
                                                scale=operator.psf_pixel_scale),
                                   x_interpolant=f"lanczos{_LANCZOS_ORDER}")
    deconvolved = galsim.Convolve(img, galsim.Deconvolve(psf))
    target = operator.target_galsim()
    ny, nx = np.shape(image)
    out = {}
    for t, (g1, g2) in operator.shears.items():
        obj = galsim.Convolve(deconvolved.shear(g1=g1, g2=g2), target)
        out[t] = obj.drawImage(nx=nx, ny=ny, scale=p, method="no_pixel").array.astype(np.float64)
    return out


def _check_exposure(exposure):
    for name in ("image", "psf_image", "psf_pixel_scale", "pixel_scale", "variance"):
        if not hasattr(exposure, name):
            raise MetacalError(f"exposure has no attribute {name!r}; pass a bsm_ml Exposure")


def metacalibrate(exposure, *, step: float = 0.01, target: str = "dilate",
                  fixnoise: bool = True, rng: np.random.Generator | None = None,
                  method: str = "fourier", operator: MetacalOperator | None = None,
                  unit_noise: np.ndarray | None = None) -> MetacalResult:
    """MetaCalibration images of an Exposure with the correlated-noise fix (docs/method.md 4).

    Parameters
    ----------
    exposure : Exposure
        Image (sky-subtracted), effective PSF image (any oversampling), variance, mask.
    step : float
        Shear step gamma (0.01).
    target : {"dilate", "gauss"}
        Reconvolution PSF (see :class:`MetacalOperator`).
    fixnoise : bool
        Add the 90-degree-rotated, identically processed noise image (needs ``rng``).
    rng : numpy.random.Generator
        Source of the noise image; required when ``fixnoise``.
    method : {"fourier", "galsim"}
        Fast k-space implementation or the literal GalSim reference (same model).
    operator : MetacalOperator, optional
        Reuse precomputed kernels across cells of one exposure (must match PSF and settings).
    unit_noise : (ny, nx) array, optional
        A standard-normal field to use for the noise image instead of a draw from ``rng``
        (scaled by the per-pixel sigma). MetaDetection passes slices of one field per
        exposure, so overlapping cells, and the matched variants of a simulated field, see the
        same noise-fix realisation at the same pixel.

    Returns
    -------
    MetacalResult
    """
    return metacalibrate_many([exposure], step=step, target=target, fixnoise=fixnoise, rng=rng,
                              method=method, operator=operator,
                              unit_noises=None if unit_noise is None else [unit_noise])[0]


def metacalibrate_many(exposures, *, step: float = 0.01, target: str = "dilate",
                       fixnoise: bool = True, rng: np.random.Generator | None = None,
                       method: str = "fourier", operator: MetacalOperator | None = None,
                       unit_noises=None) -> list[MetacalResult]:
    """:func:`metacalibrate` of several exposures (cells) with one PSF, one result each.

    The same images as one :func:`metacalibrate` call per exposure, computed together: the
    inputs of one shape (every cell's image and its noise-fix image) share one sparse
    resampling product per type (:meth:`MetacalOperator.apply_all`), which for the small cells
    of MetaDetection costs a quarter of one product per cell. ``operator`` (built from the first
    exposure if None) must match every exposure's PSF; ``unit_noises`` is None (draws from
    ``rng``, one per exposure in order) or one field per exposure.
    """
    exposures = list(exposures)
    if unit_noises is not None and len(unit_noises) != len(exposures):
        raise MetacalError(f"unit_noises has {len(unit_noises)} fields for {len(exposures)} "
                           f"exposures")
    if method not in ("fourier", "galsim"):
        raise MetacalError(f"method must be 'fourier' or 'galsim', got {method!r}")
    for exposure in exposures:
        _check_exposure(exposure)
    if operator is None and exposures:
        operator = MetacalOperator(exposures[0].psf_image, exposures[0].psf_pixel_scale,
                                   exposures[0].pixel_scale, step=step, target=target)
    prepared = [_metacal_inputs(e, operator, step, target, fixnoise, rng,
                                None if unit_noises is None else unit_noises[i])
                for i, e in enumerate(exposures)]
    inputs = [im for p in prepared for im in p["inputs"]]
    if method == "galsim":
        outputs = [metacal_galsim_reference(im, operator) for im in inputs]
    else:
        outputs = [None] * len(inputs)
        by_shape = {}
        for i, im in enumerate(inputs):
            by_shape.setdefault(im.shape, []).append(i)
        for index in by_shape.values():
            for i, out in zip(index, operator.apply_all([inputs[i] for i in index])):
                outputs[i] = out
    results, i = [], 0
    for p in prepared:
        n = len(p["inputs"])
        results.append(_metacal_result(p, outputs[i:i + n], operator, step, target, fixnoise))
        i += n
    return results


def _metacal_inputs(exposure, operator, step, target, fixnoise, rng, unit_noise) -> dict:
    """Checked inputs of one exposure: its image (bad pixels zeroed) and, with the fix, the
    90-degree-rotated noise image; plus what :func:`_metacal_result` needs."""
    if unit_noise is not None and np.shape(unit_noise) != np.shape(exposure.image):
        raise MetacalError(f"unit_noise has shape {np.shape(unit_noise)}, the image "
                           f"{np.shape(exposure.image)}")
    if fixnoise and unit_noise is None and not isinstance(rng, np.random.Generator):
        raise MetacalError("fixnoise=True needs rng, a numpy.random.Generator (the noise image "
                           f"must be reproducible); got {type(rng).__name__}")
    if (operator.step != step or operator.target != target
            or operator.pixel_scale != exposure.pixel_scale
            or operator.psf_image.shape != np.shape(exposure.psf_image)
            or not np.array_equal(operator.psf_image, exposure.psf_image)):
        raise MetacalError("operator was built for another PSF, pixel scale, step or target")

    image = np.asarray(exposure.image, dtype=np.float64)
    mask = getattr(exposure, "mask", None)
    good = np.isfinite(image) if mask is None else (np.asarray(mask) == 0) & np.isfinite(image)
    image = np.where(good, image, 0.0)
    variance = exposure.variance
    var_map = np.broadcast_to(np.asarray(variance, dtype=np.float64), image.shape)
    if not np.all(np.isfinite(var_map[good]) & (var_map[good] > 0)):
        raise MetacalError("variance must be positive and finite on unmasked pixels")

    inputs = [image]
    if fixnoise:
        if unit_noise is None:
            unit_noise = rng.standard_normal(image.shape)
        noise = unit_noise * np.sqrt(np.where(good, var_map, 0.0))
        inputs.append(np.ascontiguousarray(np.rot90(noise)))
    return dict(inputs=inputs, good=good, variance=variance, var_map=var_map)


def _metacal_result(prepared, outputs, operator, step, target, fixnoise) -> MetacalResult:
    """The MetacalResult of one exposure from the MetaCalibration images of its inputs."""
    images = outputs[0]
    if fixnoise:
        for t in MCAL_TYPES:
            images[t] = images[t] + np.rot90(outputs[1][t], k=-1)

    variance, var_map, good = prepared["variance"], prepared["var_map"], prepared["good"]
    factor = 2.0 if fixnoise else 1.0
    scalar = np.ndim(variance) == 0
    noise_variance = {t: factor * operator.noise_gain(t) * (float(variance) if scalar
                                                             else var_map.copy())
                      for t in MCAL_TYPES}

    if good.all():
        out_mask = np.zeros(good.shape, dtype=bool)
    else:
        # Footprint of masked pixels: impulse-response radius plus the largest shear move.
        shift = abs(step) * 0.5 * np.hypot(*good.shape) * 1.01 + 1.0
        dist = ndimage.distance_transform_edt(good)
        out_mask = dist <= operator.mask_radius + shift
    return MetacalResult(images=images, psf_image=operator.psf_meta_image,
                         psf_pixel_scale=operator.psf_pixel_scale,
                         noise_variance=noise_variance, mask=out_mask, step=step, target=target)


def metacal_images(exposure, *, step: float = 0.01, target: str = "dilate",
                   fixnoise: bool = True, rng: np.random.Generator | None = None) -> dict:
    """MetaCalibration images of an Exposure (docs/method.md section 4).

    Returns ``{type: (image, psf_image)}`` for type in noshear, 1p, 1m, 2p, 2m: the image at the
    exposure's pixel scale and shape, and the reconvolution PSF P_meta drawn at
    ``exposure.psf_pixel_scale`` with the input PSF's shape (both float64). The post-fix noise
    variance and the mask of pixels touched by masked input are in :func:`metacalibrate`'s
    :class:`MetacalResult`, which this wraps.
    """
    return metacalibrate(exposure, step=step, target=target, fixnoise=fixnoise,
                         rng=rng).as_dict()
