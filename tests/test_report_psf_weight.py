"""PSF ellipticity versus the weight width: analytic Gaussian case and the gradient PSF."""

import numpy as np
import pytest

from bsm_ml.measure import ellipticity_from_chi
from bsm_ml.report.psf_weight import psf_ellipticity_vs_weight


def test_sheared_gaussian_matches_the_analytic_weighted_polarisation():
    # A Gaussian of covariance C times a round Gaussian weight of width s is a Gaussian of
    # covariance M = (C^-1 + I / s^2)^-1: chi = (M11 - M22, 2 M12) / (M11 + M22). The pixel
    # (0.1" box, variance 0.1^2 / 12 per axis) adds to C; it is not Gaussian, which matters
    # less the wider the weight (6e-3 relative at 0.1", 3e-4 at 0.4", 5e-5 at 1").
    from bsm_ml.sim.scene import SETUPS
    fwhm = SETUPS["gaussian"].psf.fwhm_arcsec
    sigma0 = fwhm / (2 * np.sqrt(2 * np.log(2)))
    e1 = 0.05
    # A round Gaussian sheared by g = e1 (|g| = (a - b) / (a + b)): axes a, b with a * b = sigma0^2.
    q = (1 - e1) / (1 + e1)
    a2, b2 = sigma0**2 / q, sigma0**2 * q
    pixel_var = SETUPS["gaussian"].pixel_scale ** 2 / 12
    C = np.diag([a2 + pixel_var, b2 + pixel_var])
    rows = psf_ellipticity_vs_weight("gaussian", [0.4, 1.0, 3.0], e1=e1)
    for r in rows:
        M = np.linalg.inv(np.linalg.inv(C) + np.eye(2) / r["sigma_w_arcsec"] ** 2)
        chi = (M[0, 0] - M[1, 1]) / (M[0, 0] + M[1, 1])
        assert r["psf_chi1"] == pytest.approx(chi, rel=1e-3)
        assert abs(r["psf_chi2"]) < 1e-8


def test_gradient_psf_ellipticity_falls_with_weight_width_where_the_moffats_rises():
    # A round weight dilutes a single Moffat's ellipticity less the wider it is; the double
    # Moffat's wing (30%, sheared by -e) counts more the wider the weight.
    single = [r["eps1"] for r in psf_ellipticity_vs_weight("ground", [0.6, 1.5], e1=0.05)]
    double = [r["eps1"] for r in psf_ellipticity_vs_weight("ground_gradient", [0.6, 1.5],
                                                           e1=0.05)]
    assert 0 < single[0] < single[1] < 0.05
    assert 0 < double[1] < double[0] < single[0]


def test_ellipticity_from_chi_inverts_chi_of_a_shear():
    e = np.array([0.03, 0.1, 0.3])
    chi = 2 * e / (1 + e**2)
    np.testing.assert_allclose(ellipticity_from_chi(chi, 0 * chi)[0], e, rtol=1e-12)
