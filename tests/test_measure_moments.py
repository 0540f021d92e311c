"""Tests of bsm_ml.measure.moments: analytic Gaussian moments, finite differences, flags.

Tolerances: Gaussians of sigma >= 1.5 pixels drawn with ``method='no_pixel'`` in float64 on
stamps extending > 8 sigma have pixel sums equal to the integrals up to aliasing terms
~exp(-2 pi^2 sigma_eff^2) < 1e-15 and truncation < 1e-13, so analytic checks use rtol 1e-9.
Galaxies that are not Gaussian are drawn by FFT (GalSim's accuracy ~1e-5 of the peak).
"""

import galsim
import numpy as np
import pytest

from bsm_ml.catalog import FLAGS
from bsm_ml.measure import MEASURE_COLUMNS, SHAPE_FLAGS, measure_stamps

S = 2.0          # weight width, pixels (pixel_scale = 1)
N = 64           # stamp size


def draw(prof, n=N, offset=None):
    return prof.drawImage(nx=n, ny=n, scale=1.0, method="no_pixel", dtype=np.float64,
                          offset=offset).array


def gaussian_with_cov(cov, flux=1.0):
    """A GalSim Gaussian with covariance matrix ``cov`` (pixel^2, [x, y] order)."""
    lo = np.linalg.cholesky(cov)
    return galsim.Gaussian(sigma=1.0, flux=flux).transform(lo[0, 0], lo[0, 1], lo[1, 0], lo[1, 1])


def measure(images, **kw):
    images = np.asarray(images)
    if images.ndim == 2:
        images = images[None]
    return measure_stamps(images, pixel_scale=1.0, sigma_w_arcsec=S, **kw)


def tensor(row, name):
    return np.array([[row[f"{name}11"], row[f"{name}12"]], [row[f"{name}21"], row[f"{name}22"]]])


@pytest.mark.parametrize("v", [1.5**2, 2.5**2, 4.0**2])
def test_round_gaussian_polarisabilities(v):
    """docs/method.md 3: P^sm_aa = s^2 / (2 v (v + s^2)), P^sh_aa = 2 s^2 / (v + s^2), no off-diag."""
    row = measure(draw(galsim.Gaussian(sigma=np.sqrt(v), flux=3.0))).iloc[0]
    psm = S**2 / (2 * v * (v + S**2))
    psh = 2 * S**2 / (v + S**2)
    np.testing.assert_allclose([row.psm11, row.psm22], psm, rtol=1e-9)
    np.testing.assert_allclose([row.psh11, row.psh22], psh, rtol=1e-9)
    np.testing.assert_allclose([row.psm12, row.psm21], 0, atol=1e-12 * psm)
    np.testing.assert_allclose([row.psh12, row.psh21], 0, atol=1e-12)
    np.testing.assert_allclose([row.chi1, row.chi2], 0, atol=1e-12)
    # T_pix2 = S[W r^2]/S[W] = 2u with u = v s^2 / (v + s^2); flux_w is the total flux.
    np.testing.assert_allclose(row.T_pix2, 2 * v * S**2 / (v + S**2), rtol=1e-9)
    np.testing.assert_allclose(row.flux_w, 3.0, rtol=1e-9)
    assert row["flags"] == 0


def test_elliptical_gaussian_weighted_moments():
    """Weighted covariance of a Gaussian C times the weight is (C^-1 + s^-2 I)^-1."""
    cov = np.array([[9.0, 2.0], [2.0, 4.0]])
    row = measure(draw(gaussian_with_cov(cov))).iloc[0]
    u = np.linalg.inv(np.linalg.inv(cov) + np.eye(2) / S**2)
    np.testing.assert_allclose(row.T_pix2, np.trace(u), rtol=1e-9)
    np.testing.assert_allclose([row.chi1, row.chi2],
                               [(u[0, 0] - u[1, 1]) / np.trace(u), 2 * u[0, 1] / np.trace(u)],
                               rtol=1e-9)


def test_smear_polarisability_finite_difference_gaussian():
    """Convolving with a unit-flux kernel of second moments q changes chi by P^sm (q11-q22, 2q12).

    Gaussian galaxy (covariance C) convolved with a Gaussian kernel K is the Gaussian C + K,
    drawn exactly. Kernels K+- = k (I +- a sigma) share their trace, so the isotropic part of the
    smear cancels in chi(K+) - chi(K-) = P^sm(C + k I) (Delta q) + O(k^3); achieved 5e-9.
    """
    cov = np.array([[9.0, 1.5], [1.5, 5.0]])
    k, a = 1e-3, 0.5
    p_mid = tensor(measure(draw(gaussian_with_cov(cov + k * np.eye(2)))).iloc[0], "psm")
    for sigma in (np.diag([1.0, -1.0]), np.array([[0.0, 1.0], [1.0, 0.0]])):
        plus, minus = (measure(draw(gaussian_with_cov(cov + k * (np.eye(2) + sgn * a * sigma))))
                       .iloc[0] for sgn in (1, -1))
        dchi = np.array([plus.chi1 - minus.chi1, plus.chi2 - minus.chi2])
        dq = 2 * k * a * np.array([sigma[0, 0] - sigma[1, 1], 2 * sigma[0, 1]])
        pred = p_mid @ dq
        assert np.abs(dchi - pred).max() < 1e-6 * np.abs(pred).max()


def test_smear_polarisability_finite_difference_sersic():
    """Same for a sheared Sersic (n = 2.5) behind a Gaussian PSF (FFT-drawn); achieved 2e-6."""
    gal = galsim.Sersic(n=2.5, half_light_radius=2.0).shear(e1=0.25, e2=0.15)
    cov_psf = 1.5**2 * np.eye(2)
    k, a = 1e-3, 0.5

    def observe(kern):
        return measure(draw(galsim.Convolve(gal, gaussian_with_cov(cov_psf + kern)))).iloc[0]

    p_mid = tensor(observe(k * np.eye(2)), "psm")
    for sigma in (np.diag([1.0, -1.0]), np.array([[0.0, 1.0], [1.0, 0.0]])):
        plus, minus = observe(k * (np.eye(2) + a * sigma)), observe(k * (np.eye(2) - a * sigma))
        dchi = np.array([plus.chi1 - minus.chi1, plus.chi2 - minus.chi2])
        pred = p_mid @ (2 * k * a * np.array([sigma[0, 0] - sigma[1, 1], 2 * sigma[0, 1]]))
        assert np.abs(dchi - pred).max() < 1e-4 * np.abs(pred).max()


@pytest.mark.parametrize("gal", [
    galsim.Gaussian(sigma=2.5).shear(g1=0.3, g2=-0.2),
    galsim.Convolve(galsim.Sersic(n=1.5, half_light_radius=2.5).shear(e1=0.2, e2=-0.1),
                    galsim.Gaussian(fwhm=3.0)),
], ids=["gaussian", "sersic_psf"])
def test_shear_polarisability_finite_difference(gal):
    """Shearing the observed image by a reduced shear g changes chi by P^sh g (first order).

    Symmetric differences with g = 1e-3 leave O(g^2) relative error; achieved < 3e-5.
    """
    g = 1e-3
    p_sh = tensor(measure(draw(gal)).iloc[0], "psh")
    for comp in (0, 1):
        gv = np.zeros(2)
        gv[comp] = g
        plus = measure(draw(gal.shear(g1=gv[0], g2=gv[1]))).iloc[0]
        minus = measure(draw(gal.shear(g1=-gv[0], g2=-gv[1]))).iloc[0]
        dchi = np.array([plus.chi1 - minus.chi1, plus.chi2 - minus.chi2])
        pred = p_sh @ (2 * gv)
        assert np.abs(dchi - pred).max() < 2e-4 * np.abs(pred).max()


def test_sign_conventions():
    """+g1 (GalSim) stretches along x = column: chi1 > 0; +g2 along x = y: chi2 > 0."""
    base = galsim.Gaussian(sigma=2.5)
    r1 = measure(draw(base.shear(g1=0.1))).iloc[0]
    r2 = measure(draw(base.shear(g2=0.1))).iloc[0]
    assert r1.chi1 > 0.05 and abs(r1.chi2) < 1e-12
    assert r2.chi2 > 0.05 and abs(r2.chi1) < 1e-12
    # An image stretched along columns by hand (numpy axis 1 = x) agrees.
    y, x = np.mgrid[0:N, 0:N] - (N - 1) / 2
    assert measure(np.exp(-x**2 / 18 - y**2 / 8)).iloc[0].chi1 > 0


def test_centroid_and_stack_independence():
    """Per-stamp starts: centroids found (x = column), and a stack equals stamps one by one."""
    rng = np.random.default_rng(1)
    offsets = rng.uniform(-1.5, 1.5, size=(6, 2))
    stamps = np.stack([draw(galsim.Sersic(n=1.0, half_light_radius=2.0 + 0.3 * i)
                            .shear(g1=0.1 * i - 0.2, g2=0.05), offset=tuple(off))
                       for i, off in enumerate(offsets)])
    centres = np.full((6, 2), (N - 1) / 2) + rng.uniform(-1, 1, size=(6, 2))
    df = measure(stamps, centres=centres)
    assert list(df.columns) == list(MEASURE_COLUMNS)
    np.testing.assert_allclose(df[["x", "y"]].to_numpy(), (N - 1) / 2 + offsets, atol=0.02)
    assert (df["flags"] == 0).all()
    for i in range(6):
        one = measure(stamps[i], centres=centres[i:i + 1]).iloc[0]
        np.testing.assert_allclose(df.iloc[i].to_numpy(float), one.to_numpy(float), rtol=1e-12)


def _shape_columns_nan(row):
    return all(np.isnan(row[c]) for c in MEASURE_COLUMNS if c not in ("x", "y", "flags"))


def test_flags_masked_core_and_masked_nan_ignored():
    img = draw(galsim.Gaussian(sigma=2.5))
    masks = np.zeros((3, N, N), dtype=np.uint8)
    stamps = np.stack([img] * 3)
    masks[0, N // 2, N // 2] = 1                # inside 2 s: MASKED_CORE
    masks[1, 2, 3] = 1                          # far away: excluded, no flag
    stamps[1, 2, 3] = np.nan                    # a masked NaN is not an error
    df = measure(stamps, masks=masks)
    assert df["flags"][0] == FLAGS["MASKED_CORE"] and _shape_columns_nan(df.iloc[0])
    assert df["flags"][1] == 0
    clean = img.copy()
    clean[2, 3] = 0.0
    np.testing.assert_allclose(df.iloc[1].to_numpy(float),
                               measure(clean).iloc[0].to_numpy(float), rtol=1e-12)


def test_flags_edge_shift_convergence():
    gal = galsim.Gaussian(sigma=2.5)
    near_edge = draw(gal, offset=(-(N - 1) / 2 + 6, 0))      # centre at x = 6 < 4 s = 8
    df = measure(near_edge, centres=[[6.0, (N - 1) / 2]])
    assert df["flags"][0] & FLAGS["STAMP_EDGE"] and _shape_columns_nan(df.iloc[0])
    assert abs(df.x[0] - 6.0) < 0.05                          # x, y are kept

    centred = draw(gal)
    far_start = measure(centred, centres=[[(N - 1) / 2 + 5, (N - 1) / 2]])
    assert far_start["flags"][0] == FLAGS["CENTROID_SHIFT"] and _shape_columns_nan(far_start.iloc[0])

    # A galaxy much larger than the weight converges slowly (factor v / (v + s^2) per step).
    big = draw(galsim.Gaussian(sigma=8.0), n=96, offset=(1.0, 0.0))
    start = [[47.5 - 1.0, 47.5]]
    few = measure(big, centres=start, max_iter=5)
    assert few["flags"][0] & FLAGS["CENTROID_NOT_CONVERGED"] and _shape_columns_nan(few.iloc[0])
    enough = measure(big, centres=start)
    assert not enough["flags"][0] & FLAGS["CENTROID_NOT_CONVERGED"]
    assert abs(enough.x[0] - 48.5) < 0.2


def test_flags_nonpositive_psm_and_t():
    """A thin ring at r = 1.7 s has X^sm ~ 1 - t + t^2/8 < 0 (t = r^2/s^2); a negative image."""
    y, x = np.mgrid[0:N, 0:N] - (N - 1) / 2
    ring = np.exp(-(np.hypot(x, y) - 1.7 * S) ** 2 / (2 * 0.3**2))
    df = measure(np.stack([ring, -draw(galsim.Gaussian(sigma=2.5))]))
    # (T_pix2 = 2.9 s^2 > 2 s^2 also makes flux_w undefined.)
    assert df["flags"][0] & SHAPE_FLAGS == FLAGS["NONPOSITIVE_PSM"]
    assert _shape_columns_nan(df.iloc[0])
    assert df["flags"][1] & FLAGS["NONPOSITIVE_T"] and _shape_columns_nan(df.iloc[1])


def test_flux_w_undefined_for_huge_object():
    """v = 30 s^2: 1 - T/(2 s^2) = s^2/(v + s^2) = 1/31 < 0.05: flux_w NaN, shapes kept."""
    row = measure(draw(galsim.Gaussian(sigma=np.sqrt(30) * S), n=160)).iloc[0]
    assert row["flags"] == FLAGS["FLUX_W_UNDEFINED"]
    assert np.isnan(row.flux_w) and np.isfinite(row.chi1) and row.psm11 > 0


def test_nan_pixel_is_an_error_naming_the_stamp():
    stamps = np.stack([draw(galsim.Gaussian(sigma=2.5))] * 3)
    stamps[1, 10, 10] = np.nan
    with pytest.raises(ValueError, match=r"index\(es\) \[1\]"):
        measure(stamps)


def test_bad_arguments():
    img = draw(galsim.Gaussian(sigma=2.5))
    with pytest.raises(ValueError, match="stack"):
        measure_stamps(img, pixel_scale=1.0, sigma_w_arcsec=S)
    with pytest.raises(ValueError, match="masks"):
        measure(img, masks=np.zeros((1, 5, 5)))
    with pytest.raises(ValueError, match="centres"):
        measure(img, centres=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="sigma_w_arcsec"):
        measure_stamps(img[None], pixel_scale=1.0, sigma_w_arcsec=0.0)
    empty = measure_stamps(np.zeros((0, 8, 8)), pixel_scale=1.0, sigma_w_arcsec=S)
    assert len(empty) == 0 and list(empty.columns) == list(MEASURE_COLUMNS)
