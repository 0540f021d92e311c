"""Simulated PSFs: ellipticity convention, effective-PSF image (pixel exactly once), errors."""

import dataclasses

import galsim
import numpy as np
import pytest

from bsm_ml.exposure import psf_centroid_offset
from bsm_ml.sim.psf import PSF_GSPARAMS, PSFSpec, draw_finite, effective_psf_image, psf_wing_bound
from bsm_ml.sim.scene import SETUPS

E1, E2 = 0.03, -0.04


def _adaptive_shape(obj, scale):
    """GalSim adaptive moments of a finely sampled drawing WITHOUT the pixel: (g1, g2, sigma)."""
    img = obj.drawImage(nx=401, ny=401, scale=scale, method="no_pixel", dtype=np.float64)
    mom = galsim.hsm.FindAdaptiveMom(img)
    # observed_shape is a galsim.Shear: .g1/.g2 are the reduced-shear (a-b)/(a+b) convention.
    return mom.observed_shape.g1, mom.observed_shape.g2, mom.moments_sigma * scale


@pytest.mark.parametrize("setup", ["euclid", "ground", "gaussian"])
@pytest.mark.parametrize("size_scale", [1.0, 1.3])
def test_psf_has_requested_ellipticity_and_size(setup, size_scale):
    base = SETUPS[setup].psf
    spec = PSFSpec(base.kind, e1=E1, e2=E2, size_scale=size_scale,
                   fwhm_arcsec=base.fwhm_arcsec, beta=base.beta)
    scale = 0.01 if setup != "ground" else 0.02
    g1, g2, sigma = _adaptive_shape(spec.galsim(), scale)
    assert abs(g1 - E1) < 1e-3 and abs(g2 - E2) < 1e-3
    _, _, sigma_round = _adaptive_shape(PSFSpec(base.kind, fwhm_arcsec=base.fwhm_arcsec,
                                                beta=base.beta).galsim(), scale)
    # A shear conserves area: sigma = sqrt(det M)^(1/2) scales only with the dilation.
    assert sigma / sigma_round == pytest.approx(size_scale, rel=1e-3)


def test_double_moffat_core_and_wing_have_opposite_ellipticity():
    spec = PSFSpec("double_moffat", e1=E1, e2=E2, fwhm_arcsec=0.7)
    core, wing = spec.components()
    assert core.flux == pytest.approx(0.7) and wing.flux == pytest.approx(0.3)
    g_core = _adaptive_shape(core, 0.01)
    g_wing = _adaptive_shape(wing, 0.02)
    assert abs(g_core[0] - E1) < 1e-3 and abs(g_core[1] - E2) < 1e-3
    assert abs(g_wing[0] + E1) < 1e-3 and abs(g_wing[1] + E2) < 1e-3
    assert g_wing[2] / g_core[2] == pytest.approx(1.4 / 0.8, rel=0.02)
    # The sum is what is drawn; its ellipticity lies between the two and is smaller than E.
    total = _adaptive_shape(spec.galsim(), 0.01)
    assert np.hypot(total[0], total[1]) < np.hypot(E1, E2)


@pytest.mark.parametrize("setup", ["euclid", "ground", "ground_gradient", "gaussian"])
@pytest.mark.parametrize("oversampling", [None, 3])
def test_stored_psf_is_the_effective_psf(setup, oversampling):
    s = SETUPS[setup]
    spec = PSFSpec(s.psf.kind, e1=E1, e2=E2, fwhm_arcsec=s.psf.fwhm_arcsec, beta=s.psf.beta)
    psf = spec.galsim(PSF_GSPARAMS)
    os_, width = oversampling or s.oversampling, 21
    stored = effective_psf_image(psf, s.pixel_scale, os_, width)
    n = stored.shape[0]
    assert stored.shape == (n, n) and n % 2 == 1 and n >= width * os_
    assert stored.sum() == pytest.approx(1.0, abs=1e-12)
    dx, dy = psf_centroid_offset(stored)
    assert abs(dx) < 1e-3 and abs(dy) < 1e-3
    # Independent: GalSim's ordinary image-scale drawing (pixel integrated by method='auto').
    c = (n - 1) // 2
    half = (width - 1) // 2
    sub = stored[c - half * os_:c + half * os_ + 1:os_, c - half * os_:c + half * os_ + 1:os_]
    auto = psf.drawImage(nx=width, ny=width, scale=s.pixel_scale, method="auto",
                         dtype=np.float64).array
    no_pix = psf.drawImage(nx=width, ny=width, scale=s.pixel_scale, method="no_pixel",
                           dtype=np.float64).array
    twice = galsim.Convolve(psf, galsim.Pixel(s.pixel_scale)).drawImage(
        nx=width, ny=width, scale=s.pixel_scale, method="fft", dtype=np.float64).array
    norm = lambda a: a / a.sum()  # noqa: E731
    err = np.abs(norm(sub) - norm(auto)).max() / norm(auto).max()
    assert err < 2e-4
    # The check can fail: leaving the pixel out or putting it in twice differs by far more.
    assert np.abs(norm(sub) - norm(no_pix)).max() / norm(auto).max() > 50 * err
    assert np.abs(norm(sub) - norm(twice)).max() / norm(auto).max() > 50 * err


def test_psf_sign_variant_is_the_90_degree_rotation():
    s = SETUPS["euclid"]
    spec = PSFSpec("airy", e1=0.06, e2=0.02)
    plus = effective_psf_image(spec.galsim(), s.pixel_scale, 5, 15)
    minus = effective_psf_image(spec.with_sign(-1).galsim(), s.pixel_scale, 5, 15)
    assert np.abs(np.rot90(plus) - minus).max() < 1e-6 * plus.max()
    assert np.abs(plus - minus).max() > 1e-2 * plus.max()


def test_model_error_changes_ellipticity_and_size():
    spec = PSFSpec("moffat", e1=E1, e2=E2, fwhm_arcsec=0.7)
    wrong = spec.with_model_error(delta_e1=0.01, delta_e2=-0.02, delta_r2=0.1)
    g1, g2, sigma = _adaptive_shape(wrong.galsim(), 0.02)
    _, _, sigma0 = _adaptive_shape(spec.galsim(), 0.02)
    assert abs(g1 - (E1 + 0.01)) < 1e-3 and abs(g2 - (E2 - 0.02)) < 1e-3
    assert (sigma / sigma0) ** 2 == pytest.approx(1.1, rel=2e-3)      # R^2 -> 1.1 R^2
    with pytest.raises(ValueError, match="delta_r2"):
        spec.with_model_error(delta_r2=-1.5)


def test_wing_bound_is_an_upper_bound():
    spec = PSFSpec("airy", e1=0.1, e2=0.05, size_scale=1.2)
    p = 0.1
    rho, frac = psf_wing_bound(spec, p, 4.0)
    assert np.all(np.diff(frac) <= 0)
    img = spec.galsim(PSF_GSPARAMS).drawImage(nx=81, ny=81, scale=p, method="auto",
                                              dtype=np.float64).array
    yy, xx = np.mgrid[0:81, 0:81]
    r = np.hypot(xx - 40, yy - 40).ravel() * p
    bound = np.interp(r, rho, frac, left=frac[0])
    assert np.all(img.ravel() <= bound * 1.0001)


def test_bad_psf_parameters():
    with pytest.raises(ValueError, match="unknown PSF kind"):
        PSFSpec("lorentz")
    with pytest.raises(ValueError, match="psf_size_scale"):
        PSFSpec("airy", size_scale=-1)
    with pytest.raises(ValueError, match="oversampling"):
        effective_psf_image(PSFSpec("airy").galsim(), 0.1, 0, 11)


def test_airy_whose_fft_grid_hits_galsims_nan_ring_is_redrawn():
    # This sheared, dilated Airy puts one FFT grid point of GalSim's (2.8) drawing of the
    # effective PSF on the NaN ring of the obscured Airy's Fourier profile: all pixels NaN.
    spec = PSFSpec("airy", e1=0.05344038207709803, e2=-0.054646401822298726,
                   size_scale=0.9981211186530321)
    pixel, oversampling, stamp = 0.1, 5, 33
    eff = galsim.Convolve(spec.galsim(), galsim.Pixel(pixel))
    n, scale = stamp * oversampling + 1 - (stamp * oversampling) % 2, pixel / oversampling
    plain = eff.drawImage(nx=n, ny=n, scale=scale, method="no_pixel").array
    if np.isfinite(plain).all():
        pytest.skip("this GalSim draws the case without NaN; nothing to redraw")
    img = draw_finite(eff, galsim.ImageD(n, n, scale=scale), method="no_pixel").array
    # Independent: a dilation 1e-6 larger moves the ring off the grid points and changes the
    # image by ~1e-6 of its peak.
    nearby = dataclasses.replace(spec, size_scale=spec.size_scale * (1 + 1e-6))
    ref = galsim.Convolve(nearby.galsim(), galsim.Pixel(pixel)).drawImage(
        nx=n, ny=n, scale=scale, method="no_pixel").array
    assert np.isfinite(ref).all()
    np.testing.assert_allclose(img, ref, rtol=0, atol=1e-5 * ref.max())
    psf_img = effective_psf_image(spec.galsim(), pixel, oversampling, stamp)
    # A fresh profile: GalSim keeps what a drawing at other GSParams computed on the object.
    ref_img = effective_psf_image(nearby.galsim(), pixel, oversampling, stamp)
    np.testing.assert_allclose(psf_img, ref_img, rtol=0, atol=1e-5 * ref_img.max())


def test_variation_pattern_at_the_corners():
    from bsm_ml.sim.psf import PSFVariation

    var = PSFVariation.from_dict({"e1": {"x": 0.12, "yy": 0.08}, "e2": {"xy": 0.2},
                                  "size": {"y": 0.1}})
    base = PSFSpec("moffat", e1=0.01, e2=0.0, size_scale=1.5)
    n = 101                                       # u, v = -1/2 at pixel 0, +1/2 at pixel 100
    s = var.spec_at(base, 100.0, 0.0, n)          # u = 1/2, v = -1/2
    assert s.e1 == pytest.approx(0.01 + 0.06 + 0.02)
    assert s.e2 == pytest.approx(0.2 * -0.25)
    assert s.size_scale == pytest.approx(1.5 * (1 - 0.05))
    c = var.spec_at(base, 50.0, 50.0, n)
    assert (c.e1, c.e2, c.size_scale) == (0.01, 0.0, 1.5)
    m = var.with_sign(-1).spec_at(base.with_sign(-1), 100.0, 0.0, n)
    assert (m.e1, m.e2) == pytest.approx((-s.e1, -s.e2))
    assert PSFVariation.from_dict({"e1": {"x": 0.0}}) is None


@pytest.mark.parametrize("pattern, tol_peak, tol_chi", [
    ({"e1": {"x": 0.12}}, 5e-5, 2e-6),
    ({"e1": {"xx": 0.2, "yy": -0.2}, "e2": {"xy": 0.4}, "size": {"x": 0.1}}, 3e-4, 3e-5),
])
def test_psfex_model_of_a_varying_psf_reproduces_the_drawn_psf(tmp_path, pattern, tol_peak,
                                                              tol_chi):
    """The simulation's PSFEx fit (degree 4) against the drawn effective PSF at positions that
    are not fit nodes; then the file written with astropy, read back by GalSim, gives the
    same model to 1e-6 of the peak."""
    from bsm_ml.measure import measure_psf
    from bsm_ml.psfmodel import read_psf_model, write_psfex
    from bsm_ml.sim.psf import PSFVariation, varying_psf_model

    var = PSFVariation.from_dict(pattern)
    base = PSFSpec("moffat", fwhm_arcsec=0.7, beta=2.0)
    n = 300
    model = varying_psf_model(base, var, n, 0.2, 1, 41, 4)
    h = model.hdu.header
    path = write_psfex(tmp_path / "sim.psf", model.hdu.data["PSF_MASK"][0], degree=4,
                       poly_zero=(h["POLZERO1"], h["POLZERO2"]),
                       poly_scale=(h["POLSCAL1"], h["POLSCAL2"]), psf_samp=h["PSF_SAMP"])
    back = read_psf_model(path, image_pixel_scale=0.2)
    for x, y in ((0.0, 0.0), (299.0, 150.0), (75.0, 220.0), (160.0, 10.0)):
        truth = effective_psf_image(var.spec_at(base, x, y, n).galsim(), 0.2, 1, 41)
        got = model.image_at(x, y)
        assert np.abs(got - truth).max() < tol_peak * truth.max()
        a, b = (measure_psf(im, psf_pixel_scale=0.2, image_pixel_scale=0.2, sigma_w_arcsec=0.6)
                for im in (truth, got))
        assert abs(a["psf_chi1"] - b["psf_chi1"]) < tol_chi
        assert abs(a["psf_chi2"] - b["psf_chi2"]) < tol_chi
        assert np.abs(back.image_at(x, y) - got).max() < 1e-6 * got.max()
