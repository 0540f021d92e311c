"""MetaCalibration images (docs/method.md section 4) against independent GalSim constructions."""

import types

import galsim
import numpy as np
import pytest

from bsm_ml.exposure import Exposure
from bsm_ml.metadetect.metacal import (
    MCAL_TYPES,
    MetacalError,
    MetacalOperator,
    mcal_shears,
    metacal_images,
    metacalibrate,
)

PIX = 0.1
STEP = 0.01


def _psf_image(profile, scale, n):
    arr = galsim.Convolve(profile, galsim.Pixel(PIX)).drawImage(
        nx=n, ny=n, scale=scale, method="no_pixel").array
    return arr / arr.sum()


def _exposure(image, psf, psf_scale, variance=1.0, mask=None):
    return Exposure(image=image, psf_image=psf, psf_pixel_scale=psf_scale, pixel_scale=PIX,
                    zero_point=30.0, variance=variance, mask=mask)


# Well-sampled anisotropic PSF (Gaussian FWHM 0.5" x pixel) and a sheared exponential galaxy.
OPTICS = galsim.Gaussian(fwhm=0.5).shear(g1=0.05, g2=-0.03)
GAL = galsim.Exponential(half_light_radius=0.4).shear(g1=0.2, g2=0.1)


@pytest.mark.parametrize("psf_scale,npsf,method,tol", [
    (PIX / 5, 101, "fourier", 2e-4),   # 5x oversampled PSF; measured 4.7e-5
    (PIX / 5, 101, "galsim", 2e-4),    # the literal GalSim reference; measured 5.2e-5
    (PIX, 31, "fourier", 5e-4),        # PSF at native sampling
])
def test_sheared_images_match_analytic_truth(psf_scale, npsf, method, tol):
    psf = _psf_image(OPTICS, psf_scale, npsf)
    op = MetacalOperator(psf, psf_scale, PIX, step=STEP)
    psf_int = galsim.InterpolatedImage(galsim.Image(psf, scale=psf_scale),
                                       x_interpolant="lanczos15")
    ny, nx = 66, 64  # non-square: catches x/y swaps
    # The observed image: the galaxy seen through the same (interpolated) effective PSF.
    image = galsim.Convolve(GAL, psf_int).drawImage(nx=nx, ny=ny, scale=PIX,
                                                    method="no_pixel").array
    res = metacalibrate(_exposure(image, psf, psf_scale), step=STEP, fixnoise=False,
                        method=method, operator=op)
    target = psf_int.dilate(1 + 2 * STEP)
    truths = {}
    for t, (g1, g2) in mcal_shears(STEP).items():
        truth = galsim.Convolve(GAL.shear(g1=g1, g2=g2), target).drawImage(
            nx=nx, ny=ny, scale=PIX, method="no_pixel").array
        truths[t] = truth
        err = np.abs(res.images[t] - truth).max() / truth.max()
        assert err < tol, (t, err)
    # The finite-difference response image (what calibrates m) to 1% of its peak.
    for a, b in (("1p", "1m"), ("2p", "2m")):
        r = res.images[a] - res.images[b]
        rt = truths[a] - truths[b]
        assert np.abs(r - rt).max() < 1e-2 * np.abs(rt).max()


def test_reconvolution_psf_is_the_dilated_psf():
    psf = _psf_image(OPTICS, PIX / 5, 101)
    res = metacalibrate(_exposure(np.zeros((32, 32)), psf, PIX / 5), fixnoise=False)
    # Independent: the analytic effective PSF dilated by 1 + 2 step, drawn at the PSF scale.
    eff = galsim.Convolve(OPTICS, galsim.Pixel(PIX))
    draw = dict(nx=101, ny=101, scale=PIX / 5, method="no_pixel", dtype=np.float64)
    # The input PSF was normalised to unit sum inside its box: apply the same factor.
    norm = eff.drawImage(**draw).array.sum()
    expected = eff.dilate(1 + 2 * STEP).drawImage(**draw).array / norm
    assert res.psf_image.shape == psf.shape and res.psf_pixel_scale == PIX / 5
    # lanczos15 interpolation of the 5x oversampled PSF: measured 1.4e-4 of the peak.
    assert np.abs(res.psf_image - expected).max() < 3e-4 * expected.max()
    out = metacal_images(_exposure(np.zeros((32, 32)), psf, PIX / 5), fixnoise=False)
    assert set(out) == set(MCAL_TYPES)
    for img, p in out.values():
        assert img.shape == (32, 32) and img.dtype == np.float64
        assert p is res.psf_image or np.array_equal(p, res.psf_image)


def test_reconvolution_psf_image_is_galsims_dilated_psf_bit_for_bit():
    """psf_meta_image skips GalSim's maxk / stepk search: the pixels of the dilated
    InterpolatedImage drawn in real space the default way, exactly."""
    psf = _psf_image(OPTICS, PIX / 5, 101).astype(np.float64)
    op = MetacalOperator(psf, PIX / 5, PIX, pad=8, psf_transform="direct")
    want = galsim.InterpolatedImage(galsim.Image(psf, scale=PIX / 5), x_interpolant="lanczos15") \
        .dilate(1 + 2 * STEP).drawImage(nx=101, ny=101, scale=PIX / 5, method="no_pixel").array
    np.testing.assert_array_equal(op.psf_meta_image, want.astype(np.float64))


def test_gauss_target_is_round_and_wider_than_the_dilated_psf():
    psf = _psf_image(OPTICS, PIX / 5, 101)
    op = MetacalOperator(psf, PIX / 5, PIX, target="gauss")
    k = np.linspace(0, np.pi / PIX, 50)
    for phi in np.linspace(0, np.pi, 7):
        qx, qy = k * np.cos(phi), k * np.sin(phi)
        mod = np.abs(op.psf_k(1.02 * qx, 1.02 * qy))
        use = mod > 1e-3
        assert np.all(np.abs(op.target_k(qx, qy))[use] <= mod[use] * (1 + 1e-6))
    img = op.psf_meta_image
    q = galsim.Image(img, scale=PIX / 5).FindAdaptiveMom()
    assert abs(q.observed_shape.g1) < 1e-3 and abs(q.observed_shape.g2) < 1e-3


def _euclid_psf(e1=0.05):
    airy = galsim.Airy(lam=800, diam=1.2, obscuration=0.3, scale_unit=galsim.arcsec)
    return _psf_image(airy.shear(g1=e1, g2=0.0), PIX / 5, 129)


def _lag_corr(img, dx, dy):
    """Normalised 2-pt correlation at lag (dx, dy) (x = column) and its error from 4x4 blocks."""
    def corr(a):
        ny, nx = a.shape
        a0 = a[max(0, -dy):ny - max(0, dy), max(0, -dx):nx - max(0, dx)]
        a1 = a[max(0, dy):ny - max(0, -dy) or None, max(0, dx):nx - max(0, -dx) or None]
        return np.mean(a0 * a1) / np.mean(a * a)
    ny, nx = img.shape
    blocks = [corr(img[i * ny // 4:(i + 1) * ny // 4, j * nx // 4:(j + 1) * nx // 4])
              for i in range(4) for j in range(4)]
    return corr(img), np.std(blocks) / 4


@pytest.fixture(scope="module")
def euclid_noise():
    psf = _euclid_psf(e1=0.2)
    rng = np.random.default_rng(11)
    sigma = 2.0
    image = rng.normal(0, sigma, size=(320, 320))
    exp = _exposure(image, psf, PIX / 5, variance=sigma**2)
    op = MetacalOperator(psf, PIX / 5, PIX)
    fixed = metacalibrate(exp, rng=rng, operator=op)
    raw = metacalibrate(exp, fixnoise=False, operator=op)
    return sigma, fixed, raw


def test_noise_fix_makes_correlations_symmetric_under_rotation(euclid_noise):
    sigma, fixed, raw = euclid_noise
    cut = slice(40, -40)
    asym_raw = []
    for t in MCAL_TYPES:
        for (l1, l2) in (((1, 0), (0, 1)), ((1, 1), (1, -1)), ((2, 0), (0, 2))):
            c1, e1 = _lag_corr(fixed.images[t][cut, cut], *l1)
            c2, e2 = _lag_corr(fixed.images[t][cut, cut], *l2)
            assert abs(c1 - c2) < 4 * np.hypot(e1, e2), (t, l1, c1, c2)
            r1, f1 = _lag_corr(raw.images[t][cut, cut], *l1)
            r2, f2 = _lag_corr(raw.images[t][cut, cut], *l2)
            asym_raw.append(abs(r1 - r2) / np.hypot(f1, f2))
    # Without the fix the elliptical PSF's imprint is detected: the measurement can fail.
    assert max(asym_raw) > 5   # measured 8.3


def test_post_fix_noise_variance_about_twice_the_input(euclid_noise):
    sigma, fixed, _ = euclid_noise
    cut = slice(40, -40)
    for t in MCAL_TYPES:
        rms = fixed.images[t][cut, cut].std()
        predicted = np.sqrt(fixed.noise_variance[t])
        # 240^2 correlated pixels: the rms is known to well under 1 %.
        assert abs(rms / predicted - 1) < 0.02, (t, rms, predicted)
        ratio = rms / sigma
        assert 1.2 < ratio < 1.6, (t, ratio)   # close to sqrt(2) (docs/method.md 10); ~1.34 measured


def test_masked_and_nan_pixels_are_contained():
    psf = _euclid_psf()
    rng = np.random.default_rng(3)
    image = rng.normal(size=(96, 96))
    mask = np.zeros(image.shape, np.int32)
    mask[40, 50] = 1
    bad = image.copy()
    bad[40, 50] = np.nan
    op = MetacalOperator(psf, PIX / 5, PIX)
    clean = metacalibrate(_exposure(image, psf, PIX / 5), fixnoise=False, operator=op)
    masked = metacalibrate(_exposure(bad, psf, PIX / 5, mask=mask), fixnoise=False, operator=op)
    assert masked.mask[40, 50] and masked.mask.sum() < 0.2 * image.size
    assert not masked.mask[10, 10]
    for t in MCAL_TYPES:
        assert np.all(np.isfinite(masked.images[t]))
        far = ~masked.mask
        # Outside the flagged footprint the masked pixel's influence is < 1 % of its value.
        assert np.abs(masked.images[t] - clean.images[t])[far].max() < 1e-2 * abs(image[40, 50])\
            + 1e-2


def test_bad_input_gives_clear_errors():
    psf = _euclid_psf()
    exp = _exposure(np.zeros((32, 32)), psf, PIX / 5)
    with pytest.raises(MetacalError, match="rng"):
        metacal_images(exp)                                    # fixnoise without rng
    with pytest.raises(MetacalError, match="non-finite"):
        bad = psf.copy()
        bad[0, 0] = np.nan
        MetacalOperator(bad, PIX / 5, PIX)
    with pytest.raises(MetacalError, match="coarser"):
        MetacalOperator(psf, 2 * PIX, PIX)
    with pytest.raises(MetacalError, match="odd"):
        MetacalOperator(psf[:-1, :-1] / psf[:-1, :-1].sum(), PIX / 5, PIX)
    with pytest.raises(MetacalError, match="spans fewer"):
        MetacalOperator(np.pad([[1.0]], 2), PIX / 50, PIX)    # scale 10x too small
    fake = types.SimpleNamespace(image=np.zeros((8, 8)), psf_image=psf, psf_pixel_scale=PIX / 5,
                                 pixel_scale=PIX, variance=-1.0, mask=None)
    with pytest.raises(MetacalError, match="variance"):
        metacalibrate(fake, fixnoise=False)


@pytest.mark.parametrize("order", [3, 5])
def test_spline_resampler_matches_scipy_map_coordinates(order):
    """The sparse B-spline resampler against scipy's own spline evaluation (periodic grid)."""
    from scipy import ndimage

    from bsm_ml.metadetect.metacal import spline_resampler
    rng = np.random.default_rng(3)
    coeffs = rng.standard_normal((40, 52))
    coords = np.stack([rng.uniform(-3, 43, 400), rng.uniform(-3, 55, 400)])
    expected = ndimage.map_coordinates(coeffs, coords, order=order, mode="grid-wrap",
                                       prefilter=False)
    got = spline_resampler(coords, coeffs.shape, order) @ coeffs.ravel()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_apply_all_equals_apply_one_by_one():
    """Several images through one transform per image and one sparse product per type give
    what each image gives on its own."""
    psf = _psf_image(OPTICS, PIX / 5, 101)
    op = MetacalOperator(psf, PIX / 5, PIX, step=STEP)
    rng = np.random.default_rng(4)
    images = [rng.standard_normal((61, 61)), rng.standard_normal((61, 61))]
    together = op.apply_all(images)
    for image, out in zip(images, together):
        for t in MCAL_TYPES:
            np.testing.assert_allclose(out[t], op.apply(image, t), rtol=0, atol=1e-13)
    with pytest.raises(MetacalError, match="one shape"):
        op.apply_all([images[0], images[0][:-1]])


def test_sheared_noise_level_responds_to_the_step_with_an_anisotropic_psf(euclid_noise):
    """Measured on the pixels: with the e = 0.2 PSF the post-fix noise variance of 1p exceeds
    that of 1m by ~3.6% (first order in step x eps_PSF; a true shear leaves the noise alone),
    as the operator's noise gains predict; run.measurement_variance removes it from the
    thresholds and S/N."""
    from bsm_ml.metadetect.pipeline import measurement_variance
    sigma, fixed, _ = euclid_noise
    inner = {t: fixed.images[t][40:-40, 40:-40] for t in ("1p", "1m", "2p", "2m")}

    def ratio(a, b):
        """var(a) / var(b) - 1 and its error from the scatter of 4 x 4 blocks."""
        n = a.shape[0] // 4
        blocks = [np.var(a[i * n:(i + 1) * n, j * n:(j + 1) * n])
                  / np.var(b[i * n:(i + 1) * n, j * n:(j + 1) * n]) - 1
                  for i in range(4) for j in range(4)]
        return np.var(a) / np.var(b) - 1, np.std(blocks, ddof=1) / 4

    measured, err = ratio(inner["1p"], inner["1m"])
    predicted = fixed.noise_variance["1p"] / fixed.noise_variance["1m"] - 1
    assert predicted > 0.03
    assert abs(measured - predicted) < 3 * err, (measured, predicted, err)
    assert err < 0.25 * predicted                       # the test resolves the effect
    other, err2 = ratio(inner["2p"], inner["2m"])       # the PSF is sheared along e1 only
    assert abs(other) < 3 * err2 + 0.1 * predicted
    used = measurement_variance(fixed.noise_variance)
    assert used["1p"] == used["1m"] and used["noshear"] == fixed.noise_variance["noshear"]


@pytest.mark.parametrize("shape", [(61, 61), (59, 66)])
def test_pruned_transforms_equal_the_full_fine_grid(shape):
    """The folded noshear transform and the pruned sheared ones give what the full 2x grid
    gives: its inverse FFT sampled at the even nodes (noshear) or evaluated with scipy's
    B-spline at S^-1 x about the image centre (sheared; grid-wrap, no prefilter: the kernels
    carry it). Odd and non-square padded grids included."""
    from scipy import ndimage

    from bsm_ml.metadetect.metacal import shear_matrix
    psf = _psf_image(OPTICS, PIX / 5, 101)
    op = MetacalOperator(psf, PIX / 5, PIX, step=STEP)
    image = np.random.default_rng(5).standard_normal(shape)
    padded = op._padded_shape(shape)
    s = op.oversample
    fy, fx = s * padded[0], s * padded[1]
    modes = op._kept_modes(np.fft.rfft2(image[None], s=padded), padded)
    for t in MCAL_TYPES:
        kern, ky_max, _ = op._kernel(padded, t)
        spec = modes[0] * kern
        z = np.zeros((fy, fx // 2 + 1), dtype=complex)
        z[:ky_max + 1, :kern.shape[1]] = spec[:ky_max + 1]
        z[fy - ky_max:, :kern.shape[1]] = spec[ky_max + 1:]
        fine = np.fft.irfft2(z, s=(fy, fx))
        if t == "noshear":
            expected = fine[:shape[0] * s:s, :shape[1] * s:s]
        else:
            sinv = np.linalg.inv(shear_matrix(*mcal_shears(STEP)[t]))
            cy, cx = (shape[0] - 1) / 2, (shape[1] - 1) / 2
            jj, ii = np.indices(shape)
            x = sinv[0, 0] * (ii - cx) + sinv[0, 1] * (jj - cy) + cx
            y = sinv[1, 0] * (ii - cx) + sinv[1, 1] * (jj - cy) + cy
            expected = ndimage.map_coordinates(fine, [s * y, s * x], order=5,
                                               mode="grid-wrap", prefilter=False)
        np.testing.assert_allclose(op.apply(image, t), expected, rtol=0,
                                   atol=1e-12 * np.abs(expected).max())


def test_psf_dft_mapped_equals_the_plain_sum_for_any_matrix():
    """The factored sum (with the Taylor series for the A10 term) against the plain sum over
    every pixel of P_m exp(-i (A q) . x_m), for a diagonal, a g2-shear and a general matrix."""
    from bsm_ml.metadetect.metacal import psf_dft_mapped

    psf = _psf_image(OPTICS, PIX / 5, 41)
    ps = PIX / 5
    ys = (np.arange(41) - 20) * ps
    qx = np.linspace(0, 1.5 * np.pi / PIX, 9)
    qy = np.linspace(-1.5 * np.pi / PIX, 1.5 * np.pi / PIX, 11)
    mats = [np.diag([1.02, 0.99]), 1.02 * np.array([[1, -0.01], [-0.01, 1]]),
            np.array([[1.01, 0.03], [-0.02, 0.97]])]
    got = psf_dft_mapped(psf, ps, mats, qx, qy)
    yy, xx = np.meshgrid(ys, ys, indexing="ij")
    for a, d in zip(mats, got):
        for j, ky in enumerate(qy):
            for i, kx in enumerate(qx):
                wx, wy = a @ np.array([kx, ky])
                want = np.sum(psf * np.exp(-1j * (wx * xx + wy * yy)))
                assert abs(d[j, i] - want) < 1e-10


def test_direct_psf_transform_gives_the_table_operator():
    """Kernels without the PSF k-table and noise gains on the cell-shaped kernels: the images
    and gains of the operator built with the table, for an anisotropic 5x oversampled PSF."""
    psf = _psf_image(OPTICS, PIX / 5, 101)
    table = MetacalOperator(psf, PIX / 5, PIX, step=STEP, pad=8)
    direct = MetacalOperator(psf, PIX / 5, PIX, step=STEP, pad=8, psf_transform="direct",
                             gain_shape=(61, 61))
    image = np.random.default_rng(7).standard_normal((61, 61))
    a, b = table.apply_all([image])[0], direct.apply_all([image])[0]
    for t in MCAL_TYPES:
        # The table's cubic interpolation is accurate to ~1e-6 (MetacalOperator); measured 8e-7.
        np.testing.assert_allclose(b[t], a[t], rtol=0, atol=2e-6 * np.abs(a[t]).max())
    # Gains: the band-edge ringing of the response sums over the FFT period of the image the
    # unit pixel is in: the cell's here, a 133-pixel image (sheared types) or a 33-pixel one
    # (noshear) by default. Measured for this well-sampled PSF: 1.3-1.4e-4 (sheared) and
    # 1.4e-3 (noshear; the sums converge towards the cell's value as the image grows); for the
    # 5x oversampled Euclid-like Airy <= 8e-6. What matters for selection, the ratio of the
    # gains of the types of a pair (1p / 1m, 2p / 2m), agrees to 1e-5.
    g_table = {t: table.noise_gain(t) for t in MCAL_TYPES}
    g_direct = {t: direct.noise_gain(t) for t in MCAL_TYPES}
    for t in MCAL_TYPES:
        assert g_direct[t] == pytest.approx(g_table[t], rel=2e-3 if t == "noshear" else 3e-4)
    for plus, minus in (("1p", "1m"), ("2p", "2m")):
        assert g_direct[plus] / g_direct[minus] == pytest.approx(
            g_table[plus] / g_table[minus], rel=1e-5)
    with pytest.raises(MetacalError, match="psf_transform"):
        MetacalOperator(psf, PIX / 5, PIX, psf_transform="fft")


def test_psf_transforms_are_linear_in_the_image_and_can_be_given():
    """The transforms of a PSF that is a weighted sum of two images are the weighted sums of
    theirs; given to an operator (set_psf_transforms), they make the images of the operator
    built from the summed PSF itself (to 1e-10 of the peak: the series' truncation)."""
    p1 = _psf_image(OPTICS, PIX / 5, 101).astype(np.float64)      # the sum not in float32
    p2 = _psf_image(galsim.Gaussian(fwhm=0.3), PIX / 5, 101).astype(np.float64)
    mix = 0.3 * p1 + 0.7 * p2
    kw = dict(step=STEP, pad=8, psf_transform="direct", gain_shape=(61, 61))
    own = MetacalOperator(mix, PIX / 5, PIX, **kw)
    den, num = own.psf_transforms((61, 61), np.stack([p1, p2]), tol=1e-16)
    given = MetacalOperator(mix, PIX / 5, PIX, **kw)
    given.set_psf_transforms((61, 61), 0.3 * den[0] + 0.7 * den[1],
                             {t: 0.3 * v[0] + 0.7 * v[1] for t, v in num.items()})
    image = np.random.default_rng(3).standard_normal((61, 61))
    a, b = own.apply_all([image])[0], given.apply_all([image])[0]
    for t in MCAL_TYPES:
        np.testing.assert_allclose(b[t], a[t], rtol=0, atol=1e-10 * np.abs(a[t]).max())
    with pytest.raises(MetacalError, match="already built"):
        given.set_psf_transforms((61, 61), den[0], {t: v[0] for t, v in num.items()})
    with pytest.raises(MetacalError, match="den must be"):
        MetacalOperator(mix, PIX / 5, PIX, **kw).set_psf_transforms(
            (61, 61), den[0][:-1], {t: v[0] for t, v in num.items()})
    with pytest.raises(MetacalError, match="psf_transform='direct'"):
        MetacalOperator(mix, PIX / 5, PIX, pad=8).psf_transforms((61, 61))


def _ground_psf():
    """The ground set-up's PSF (Moffat beta = 2, FWHM 0.7") with its pixel, at 0.2" pixels."""
    arr = galsim.Convolve(galsim.Moffat(beta=2.0, fwhm=0.7).shear(g1=0.03),
                          galsim.Pixel(0.2)).drawImage(nx=41, ny=41, scale=0.2,
                                                       method="no_pixel").array
    return arr / arr.sum()


def test_size_noise_factor_is_the_variance_of_the_size_statistic_in_pure_noise():
    """``size_noise_factor`` (docs/method.md 5.8) against Monte Carlo: white noise through the
    noshear map plus the 90-degree rotated noise-fix image (4.5), the size's linear response
    a = W (r^2 - T*) summed at 36 well separated points per image; var(L) / (the images'
    measured pixel variance x sum a^2) equals the factor within 4 of its error (sqrt(2 / N)
    relative), and differs from the white-noise value 1 by far more."""
    from bsm_ml.metadetect.pipeline import size_noise_factor

    scale, s, t_psf = 0.2, 3.0, 6.0          # sigma_w = 0.6"; T* about the PSF's (pixel^2)
    op = MetacalOperator(_ground_psf(), scale, scale, step=STEP, pad=8)
    factor = size_noise_factor(op, s, t_psf)
    sp, nper, n_images = 40, 6, 60
    y, x = np.indices((sp, sp)) - sp // 2
    a = np.exp(-(x**2 + y**2) / (2 * s * s)) * (x**2 + y**2 - t_psf)
    rng = np.random.default_rng(8)
    sums, pixel_var = [], []
    for _ in range(n_images):
        science, fix = rng.normal(0.0, 1.0, (2, sp * nper, sp * nper))
        image = op.apply(science, "noshear") + np.rot90(op.apply(np.rot90(fix), "noshear"), -1)
        cells = image.reshape(nper, sp, nper, sp).transpose(0, 2, 1, 3)
        sums.append(np.sum(cells * a, axis=(2, 3)).ravel())
        pixel_var.append(np.var(image[sp:-sp, sp:-sp]))
    n = nper * nper * n_images
    ratio = np.var(np.concatenate(sums)) / (np.mean(pixel_var) * np.sum(a * a))
    err = ratio * np.sqrt(2.0 / n)
    assert abs(ratio - factor) < 4 * err, (ratio, err, factor)   # measured 1.30 +- 0.04 against 1.318
    assert factor - 1 > 5 * err
