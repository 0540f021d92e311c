"""Tests of bsm_ml.measure.ksb: PSF quantities, the anisotropy correction, GalSim's KSB.

Gaussian profiles are drawn exactly (``method='no_pixel'``, float64); see test_measure_moments
for the sampling tolerances.
"""

import galsim
import numpy as np
import pytest

from bsm_ml.measure import correct, measure_psf, measure_stamps, p_gamma

S = 2.0          # weight width, pixels (pixel_scale = 1 unless stated)
N = 64


def draw(prof, n=N, scale=1.0):
    return prof.drawImage(nx=n, ny=n, scale=scale, method="no_pixel", dtype=np.float64).array


def tensor(row, name):
    return np.array([[row[f"{name}11"], row[f"{name}12"]], [row[f"{name}21"], row[f"{name}22"]]])


def psf_tensor(psf, name):
    return np.array([[psf[f"psf_{name}11"], psf[f"psf_{name}12"]],
                     [psf[f"psf_{name}21"], psf[f"psf_{name}22"]]])


def measure_psf_px(prof):
    return measure_psf(draw(prof, 41), psf_pixel_scale=1.0, image_pixel_scale=1.0,
                       sigma_w_arcsec=S)


def corrected(gal, psf_prof, b=1.0):
    psf = measure_psf_px(psf_prof)
    row = measure_stamps(draw(galsim.Convolve(gal, psf_prof))[None], pixel_scale=1.0,
                         sigma_w_arcsec=S).iloc[0]
    return row, psf, correct(row.chi1, row.chi2, row.psm11, row.psm22, psf["p1"], psf["p2"], b)


def elliptical_psf(e):
    return galsim.Gaussian(sigma=1.5).shear(g1=e, g2=0.5 * e)


def test_round_galaxy_correction_exact_to_first_order():
    """Gaussian galaxy x elliptical Gaussian PSF: KSB is exact to first order in e (docs/method.md 3).

    The residual is odd in e, hence O(e^3): at e = 0.05 it is 8.2e-4 |chi*| (component 1), and
    halving e divides it by ~8 (a first-order error would divide it by 2).
    """
    gal = galsim.Gaussian(sigma=2.5)
    residual = {}
    for e in (0.05, 0.025):
        _, psf, (c1, c2) = corrected(gal, elliptical_psf(e))
        assert abs(c1) < 1e-3 * abs(psf["psf_chi1"]) and abs(c2) < 1e-3 * abs(psf["psf_chi2"])
        residual[e] = np.hypot(c1, c2)
    assert 6 < residual[0.05] / residual[0.025] < 10


def test_mean_boost_nulling_residual_is_one():
    """Mean b nulling <chi_corr> over galaxy ellipticities uniform in -0.5..0.5 is 1 within 2%.

    A symmetric grid of intrinsic (e1, e2) in [-0.5, 0.5]^2 has zero mean chi with a round PSF,
    so b = <chi> / <P^sm_aa p_a> per component (docs/method.md 7). Achieved 1.006 and 1.001.
    """
    grid = np.linspace(-0.5, 0.5, 9)
    psf_prof = elliptical_psf(0.05)
    psf = measure_psf_px(psf_prof)
    stamps = np.stack([draw(galsim.Convolve(galsim.Gaussian(sigma=2.5).shear(e1=e1, e2=e2),
                                            psf_prof)) for e1 in grid for e2 in grid])
    df = measure_stamps(stamps, pixel_scale=1.0, sigma_w_arcsec=S)
    assert (df["flags"] == 0).all()
    b1 = df.chi1.sum() / (df.psm11 * psf["p1"]).sum()
    b2 = df.chi2.sum() / (df.psm22 * psf["p2"]).sum()
    assert abs(b1 - 1) < 0.02 and abs(b2 - 1) < 0.02
    # and the correction with that b nulls the mean (linearity in b).
    c1, c2 = correct(df.chi1, df.chi2, df.psm11, df.psm22, psf["p1"], psf["p2"], b1)
    assert abs(c1.mean()) < 1e-12


def test_correct_broadcasting_and_limits():
    chi1, chi2 = np.array([0.1, -0.2]), np.array([0.05, 0.0])
    psm11, psm22 = np.array([0.02, 0.03]), np.array([0.025, 0.01])
    c1, c2 = correct(chi1, chi2, psm11, psm22, 0.5, -0.4, 0.0)
    np.testing.assert_array_equal(c1, chi1)
    np.testing.assert_array_equal(c2, chi2)
    c1, c2 = correct(chi1, chi2, psm11, psm22, 0.5, -0.4, np.array([1.0, 2.0]))
    np.testing.assert_allclose(c1, chi1 - np.array([1.0, 2.0]) * psm11 * 0.5)
    np.testing.assert_allclose(c2, chi2 + np.array([1.0, 2.0]) * psm22 * 0.4)


def _galsim_ksb(gal_img, psf_img):
    res = galsim.hsm.EstimateShear(galsim.Image(gal_img), galsim.Image(psf_img),
                                   shear_est="KSB",
                                   hsmparams=galsim.hsm.HSMParams(ksb_sig_weight=S))
    return np.array([res.corrected_g1, res.corrected_g2])


def _our_ksb(gal_img, psf_img):
    row = measure_stamps(gal_img[None], pixel_scale=1.0, sigma_w_arcsec=S).iloc[0]
    psf = measure_psf(psf_img, psf_pixel_scale=1.0, image_pixel_scale=1.0, sigma_w_arcsec=S)
    chi = np.array([row.chi1, row.chi2])
    chi_corr = np.array(correct(row.chi1, row.chi2, row.psm11, row.psm22, psf["p1"],
                                psf["p2"], 1.0))
    pg = p_gamma(tensor(row, "psh"), tensor(row, "psm"), psf_tensor(psf, "psh"),
                 psf_tensor(psf, "psm"))
    return np.linalg.solve(pg, chi_corr), np.linalg.solve(pg, chi - chi_corr)


GALAXIES = {"gaussian": galsim.Gaussian(sigma=2.5),
            "sersic1.5": galsim.Sersic(n=1.5, half_light_radius=2.5),
            "sersic4": galsim.Sersic(n=4.0, half_light_radius=2.0)}


@pytest.mark.parametrize("name", list(GALAXIES))
def test_agrees_with_galsim_ksb(name):
    """Independent cross-check: GalSim's KSB at the same fixed weight (``ksb_sig_weight = s``,
    HSM's weight is exp(-r^2 / 2 sigma^2) too).

    GalSim's centroid comes from its adaptive moments; for these centred symmetric profiles it
    is the same point. Its tensors differ from Hoekstra et al. (1998) beyond first order in the
    galaxy ellipticity, and its smear tensor has a different isotropic term (docs/method.md 3), so:

    - round PSF (only P^gamma matters): shears agree to first order: relative difference
      1.3e-6 at g = (0.002, 0.001), growing as g^2 (1.3e-4 at g = 0.02); asserted < 1e-5;
    - PSF e = (0.05, -0.03): the two PSF corrections differ by 0.3-1.0% of the correction
      itself (additive, about 5e-4 |e_PSF| in g); asserted < 2%.
    """
    g = (0.002, 0.001)
    gal = GALAXIES[name].shear(g1=g[0], g2=g[1])
    round_psf = galsim.Gaussian(sigma=1.5)
    ours, _ = _our_ksb(draw(galsim.Convolve(gal, round_psf)), draw(round_psf, 41))
    theirs = _galsim_ksb(draw(galsim.Convolve(gal, round_psf)), draw(round_psf, 41))
    np.testing.assert_allclose(ours, theirs, rtol=1e-5)
    np.testing.assert_allclose(ours, g, rtol=0.01)     # KSB recovers the shear of a Gaussian

    psf = galsim.Gaussian(sigma=1.5).shear(g1=0.05, g2=-0.03)
    ours, correction = _our_ksb(draw(galsim.Convolve(gal, psf)), draw(psf, 41))
    theirs = _galsim_ksb(draw(galsim.Convolve(gal, psf)), draw(psf, 41))
    assert np.linalg.norm(correction) > 0.02        # the PSF leaks ~ 0.04 into g uncorrected
    assert np.linalg.norm(ours - theirs) < 0.02 * np.linalg.norm(correction)


def test_psf_units_oversampled_round_gaussian():
    """An oversampled PSF gives P^sm*, T* in IMAGE pixels: compare the round-Gaussian formulas.

    Image pixels 0.1", PSF image 5x oversampled, sigma_psf = 0.15" (v = 2.25 image pix^2),
    sigma_w = 0.2" (s = 2 image pixels).
    """
    scale, over, sigma = 0.1, 5, 0.15
    img = draw(galsim.Gaussian(sigma=sigma), n=41 * over, scale=scale / over)
    psf = measure_psf(img, psf_pixel_scale=scale / over, image_pixel_scale=scale,
                      sigma_w_arcsec=0.2)
    v, s = (sigma / scale) ** 2, 0.2 / scale
    np.testing.assert_allclose(psf["psf_psm11"], s**2 / (2 * v * (v + s**2)), rtol=1e-9)
    np.testing.assert_allclose(psf["psf_psh22"], 2 * s**2 / (v + s**2), rtol=1e-9)
    np.testing.assert_allclose(psf["psf_T_pix2"], 2 * v * s**2 / (v + s**2), rtol=1e-9)
    np.testing.assert_allclose(psf["psf_r2_arcsec2"], 2 * sigma**2, rtol=1e-9)
    assert abs(psf["p1"]) < 1e-12 and abs(psf["p2"]) < 1e-12


@pytest.mark.parametrize("setup", ["ground_moffat", "gaussian_0.2"])
def test_oversampled_psf_gives_native_p(setup):
    """5x oversampled effective PSF and the same effective PSF at native sampling: same p.

    "Same PSF at native sampling" = the continuous effective PSF (optics x pixel) evaluated at
    the image's pixel centres (drawn with method='no_pixel'), i.e. every 5th pixel of the
    oversampled image, not a rebinned image. Both are pixel sums approximating the same
    integrals; the difference is the native sampling error: measured 8e-7 (Moffat beta=2, FWHM
    0.7" at 0.2"/px, sigma_w 0.6") and 2e-4 (Gaussian FWHM 0.2" at 0.1"/px, sigma_w 0.2").
    (For the undersampled Euclid-like Airy at 0.1"/px it is 5e-3 in p1: measure such PSFs
    oversampled.)
    """
    optics, scale, sigma_w, n = {
        "ground_moffat": (galsim.Moffat(beta=2, fwhm=0.7), 0.2, 0.6, 41),
        "gaussian_0.2": (galsim.Gaussian(fwhm=0.2), 0.1, 0.2, 31)}[setup]
    eff = galsim.Convolve(optics.shear(g1=0.05, g2=0.02), galsim.Pixel(scale))
    fine = draw(eff, n=5 * n, scale=scale / 5)
    native = draw(eff, n=n, scale=scale)
    # no_pixel draws surface brightness x pixel area: 25 x smaller values on the fine grid;
    # GalSim's FFT drawings (default gsparams) agree to 1e-3 of the peak for the Moffat.
    np.testing.assert_allclose(25 * fine[2::5, 2::5], native, rtol=0, atol=2e-3 * native.max())
    a = measure_psf(fine, psf_pixel_scale=scale / 5, image_pixel_scale=scale,
                    sigma_w_arcsec=sigma_w)
    b = measure_psf(native, psf_pixel_scale=scale, image_pixel_scale=scale,
                    sigma_w_arcsec=sigma_w)
    np.testing.assert_allclose([a["p1"], a["p2"]], [b["p1"], b["p2"]], rtol=1e-3)
    assert a["p1"] > 0 and a["p2"] > 0


def test_measure_psf_rejects_bad_images():
    good = draw(galsim.Gaussian(sigma=1.5), 41)
    kw = dict(psf_pixel_scale=1.0, image_pixel_scale=1.0, sigma_w_arcsec=S)
    bad = good.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        measure_psf(bad, **kw)
    with pytest.raises(ValueError, match="flagged"):
        measure_psf(good[15:26, 15:26], **kw)          # 11 px < 2 * 4 s
    with pytest.raises(ValueError, match="2-d"):
        measure_psf(good[None], **kw)
    with pytest.raises(ValueError, match="psf_pixel_scale"):
        measure_psf(good, psf_pixel_scale=0.0, image_pixel_scale=1.0, sigma_w_arcsec=S)


def _weighted_chi1(cov, s):
    """chi_1 of a Gaussian of covariance ``cov`` under the round Gaussian weight of width s:
    the weighted second moments are those of the Gaussian of covariance (cov^-1 + I/s^2)^-1."""
    m = np.linalg.inv(np.linalg.inv(cov) + np.eye(2) / s**2)
    return (m[0, 0] - m[1, 1]) / (m[0, 0] + m[1, 1])


def test_local_psf_nulls_the_leakage_of_a_psf_gradient():
    """Isolated noise-free Gaussian galaxies (sigma 2.5 px) in a ring of four orientations
    (|e| = 0.3) at five field positions under a Gaussian PSF (sigma 1.5 px) whose e1 runs
    linearly from -0.06 to +0.06 (docs/method.md 12).

    KSB with the PSF at each galaxy leaves, per position, the ring-mean <chi_corr,1> of the
    O(e^3) residual of the exact-to-first-order correction (9e-5 at e = 0.06, 1.1e-5 at 0.03);
    with the centre's PSF (round, p = 0) it leaves the full anisotropy term
    P^sm_11 (p_1(x) - p_1(centre)), with the round-Gaussian P^sm_11 = s^2 / (2 v (v + s^2)),
    v = a + b, and p_1 = chi*_1 / P^sm*_11 from the analytic weighted polarisation of the
    elliptical PSF (1.3% below the measurement at e = 0.06: the round-galaxy P^sm ignores the
    ring's |e| = 0.3, a second-order effect).
    """
    a, b = 2.5**2, 1.5**2
    psm11 = S**2 / (2 * (a + b) * (a + b + S**2))
    psm_star = S**2 / (2 * b * (b + S**2))
    e_field = np.linspace(-0.06, 0.06, 5)                 # PSF e1 at the five positions
    p_centre = measure_psf_px(galsim.Gaussian(sigma=1.5))["p1"]
    assert abs(p_centre) < 1e-12
    for e_psf in e_field:
        psf = galsim.Gaussian(sigma=1.5).shear(g1=e_psf)
        local = measure_psf_px(psf)
        rows = [measure_stamps(draw(galsim.Convolve(
            galsim.Gaussian(sigma=2.5).shear(e=0.3, beta=angle * galsim.degrees), psf))[None],
            pixel_scale=1.0, sigma_w_arcsec=S).iloc[0] for angle in (0, 45, 90, 135)]
        chi1 = np.array([r.chi1 for r in rows])
        psm = np.array([r.psm11 for r in rows])
        with_local = np.mean(chi1 - psm * local["p1"])
        with_centre = np.mean(chi1 - psm * p_centre)
        # Sheared by g = e_psf: axis ratio q = (1 - g) / (1 + g), area kept (det = b^2).
        q = (1 - e_psf) / (1 + e_psf)
        cov = b * np.diag([1 / q, q])
        expected = psm11 * _weighted_chi1(cov, S) / psm_star
        assert abs(with_local) < 1.5e-4
        assert with_centre == pytest.approx(expected, rel=0.03, abs=1e-5)
        if e_psf != 0:
            assert abs(with_centre) > 30 * abs(with_local)
