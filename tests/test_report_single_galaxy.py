"""Tests of bsm_ml.report.single_galaxy (experiment 1: b of single Sersic galaxies).

The reference cases are Gaussian: a Sersic n = 0.5 galaxy is a Gaussian, and for a Gaussian
galaxy and a Gaussian PSF the KSB anisotropy correction is exact to first order in the PSF
anisotropy (docs/method.md 3), so b = 1 up to O(eps_PSF^2).
"""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from bsm_ml.cli import main
from bsm_ml.measure import measure_stamps
from bsm_ml.report.single_galaxy import (
    SingleGalaxyConfig,
    draw_stamps,
    ellipticity_grid,
    ensemble_boost,
    galaxy_boost,
    psf_quantities,
    psf_spec,
    run_single_galaxy,
)

YAML = Path(__file__).resolve().parents[1] / "training" / "experiments" / "sersic_single.yaml"


def gaussian_run(**kw):
    cfg = dict(name="t", setups=["gaussian"], sersic_n=[0.5], sigma_w_arcsec=[0.2, 0.3],
               eps_psf=0.05, eps_psf_check=[0.1], size_scales=[0.9], n_e=5)
    return run_single_galaxy(SingleGalaxyConfig.from_dict({**cfg, **kw}))


def test_gaussian_psf_gaussian_galaxy_b_is_one():
    """Gaussian PSF: b_sm = 1 within 2%. Gaussian galaxies (n = 0.5, ellipticities
    on a 5 x 5 grid in -0.5..0.5) with the Gaussian PSF (FWHM 0.2", 0.1" pixels, eps_PSF = 0.05).

    Measured: b - 1 = 2.5e-3 (sigma_w = 0.2") and 1.2e-3 (0.3"). The departure is second order
    in eps_PSF (it grows 4.0x from eps 0.05 to 0.1), as expected when KSB is exact to first order.
    """
    df = gaussian_run()
    nominal = df[(df.size_scale == 1.0) & (df.eps_psf == 0.05)]
    assert len(nominal) == 2 and (df.n_flagged == 0).all()
    assert np.all(np.abs(nominal.b - 1) < 0.02)
    for sw in (0.2, 0.3):
        dev = {eps: float(df[(df.size_scale == 1.0) & (df.eps_psf == eps)
                             & (df.sigma_w_arcsec == sw)].b.iloc[0]) - 1 for eps in (0.05, 0.1)}
        assert 3.0 < dev[0.1] / dev[0.05] < 5.0, dev
    # A 10% smaller PSF is still a Gaussian: b stays 1 at the same level.
    assert np.all(np.abs(df[df.size_scale == 0.9].b - 1) < 0.02)


def analytic_round_gaussian_b(sigma_gal, sigma_psf, eps, sigma_w, pixel):
    """b of a round Gaussian galaxy x a Gaussian PSF sheared by g = eps along e1, from analytic
    weighted Gaussian moments (independent of the pixel sums of bsm_ml.measure).

    A Gaussian of covariance C times the weight exp(-r^2 / 2 s^2) is a Gaussian of covariance
    M_ii = C_ii s^2 / (C_ii + s^2) (axes aligned), whose moments are S[W] = A, S[W x^2] = A M11,
    S[W x^4] = 3 A M11^2, S[W x^2 y^2] = A M11 M22. The pixel is approximated by a Gaussian of
    variance pixel^2 / 12 (it enters the image and the effective PSF alike).
    """
    s2 = sigma_w**2
    aw = 1 / (2 * s2)
    shear = np.array([(1 + eps) ** 2, (1 - eps) ** 2]) / (1 - eps**2)
    pix = pixel**2 / 12

    def chi_psm(cov):
        m11, m22 = cov * s2 / (cov + s2)
        t = m11 + m22                                       # per unit amplitude A
        chi = (m11 - m22) / t
        e11 = 3 * m11**2 - 2 * m11 * m22 + 3 * m22**2       # S[W eps1^2]
        x_sm = (1 - 2 * aw * t + aw**2 * e11) / t
        e_sm = (-2 * aw * (m11 - m22) + aw**2 * 3 * (m11**2 - m22**2)) / t
        return chi, x_sm - chi * e_sm

    chi_star, psm_star = chi_psm(sigma_psf**2 * shear + pix)
    chi_img, psm_img = chi_psm(sigma_gal**2 + sigma_psf**2 * shear + pix)
    return chi_img / (psm_img * chi_star / psm_star)


@pytest.mark.parametrize("sigma_w", [0.2, 0.3])
def test_round_galaxy_limit_matches_analytic_gaussian_moments(sigma_w):
    """Round Gaussian galaxy (r_eff 0.3") x Gaussian PSF (FWHM 0.2", eps 0.05) at fine pixels
    (0.02"): chi_round = 0, and the per-galaxy b (pixel sums) equals the analytic Gaussian b to
    1e-6 (measured 1e-8); that b is 1 + O(eps^2) (measured b - 1 = 2.9e-3 / 1.4e-3 for
    sigma_w = 0.2" / 0.3")."""
    pixel, eps = 0.02, 0.05
    stamp = 2 * int(np.ceil(6 * sigma_w / pixel)) + 1
    aniso, rnd = psf_spec("gaussian", eps), psf_spec("gaussian", 0.0)
    shapes = ellipticity_grid(0.5, 1)                        # the round galaxy alone
    m_a, m_r = (measure_stamps(draw_stamps(0.5, 0.3, shapes, spec.galsim(), pixel, stamp),
                               pixel_scale=pixel, sigma_w_arcsec=sigma_w)
                for spec in (aniso, rnd))
    psf = psf_quantities(aniso, pixel, 1, 2 * int(np.ceil(4.5 * sigma_w / pixel)) + 1, sigma_w)
    assert abs(m_r.chi1.iloc[0]) < 1e-10 and abs(m_r.chi2.iloc[0]) < 1e-10
    b = galaxy_boost(m_a, m_r, psf)[0]
    assert ensemble_boost(m_a, m_r, psf) == (pytest.approx(b, rel=1e-12), 0)
    expected = analytic_round_gaussian_b(0.3 / np.sqrt(2 * np.log(2)),
                                         0.2 / (2 * np.sqrt(2 * np.log(2))), eps, sigma_w, pixel)
    assert b == pytest.approx(expected, rel=1e-6)
    assert 0 < expected - 1 < 5e-3


def test_psf_direction_is_projected():
    """A PSF sheared along e2 (45 degrees) gives the same b as along e1 for round Gaussian
    galaxies (the projection u = p / |p| picks component 2)."""
    b = {}
    for angle in (0.0, 45.0):
        df = gaussian_run(psf_angle_deg=angle, n_e=1, sigma_w_arcsec=[0.2], size_scales=[1.0],
                          eps_psf_check=[])
        b[angle] = float(df.b.iloc[0])
    assert b[45.0] == pytest.approx(b[0.0], abs=2e-4)


def test_quick_experiment_end_to_end(tmp_path):
    """`bsm-ml experiment sersic_single --quick` writes finite b for every combination."""
    assert main(["experiment", str(YAML), "--quick", "--out", str(tmp_path)]) == 0
    df = pd.read_csv(tmp_path / "sersic_single_quick.csv")
    cfg = SingleGalaxyConfig.from_dict(yaml.safe_load(YAML.read_text()))
    quick = cfg.resolved(True)
    n_cases = 1 + len(quick.size_scales) + len(quick.eps_psf_check)
    assert len(df) == len(quick.setups) * len(quick.sersic_n) * len(quick.sigma_w_arcsec) * n_cases
    assert np.all(np.isfinite(df.b)) and (df.n_flagged == 0).all()
    meta = json.loads((tmp_path / "sersic_single_quick.json").read_text())
    assert meta["quick"] and meta["cpu_seconds"] > 0 and "experiment" in meta["command"]
    assert (tmp_path / "sersic_single_quick.png").stat().st_size > 0


@pytest.mark.parametrize("bad, message", [({"sersic_nn": [1]}, "sersic_nn"),
                                          ({"e_max": 0.8}, "e_max"),
                                          ({"setups": ["hubble"]}, "setups"),
                                          ({"quick": {"n_fields": 2}}, "quick"),
                                          ({"sigma_w_arcsec": [0.0]}, "sigma_w_arcsec")])
def test_bad_config_names_the_key(bad, message):
    with pytest.raises(ValueError, match=message):
        SingleGalaxyConfig.from_dict({"name": "t", **bad}, "x.yaml")
