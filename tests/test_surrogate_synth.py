"""A synthetic catalogue with a known b_true(x) for the surrogate tests, and checks of it.

The catalogue follows the schema of bsm_ml.catalog with Gaussian-galaxy KSB quantities
(docs/method.md 3: P^sm = s_w^2 / (2 v (v + s_w^2)) for per-axis variance v, weighted size
T = 2 v s_w^2 / (v + s_w^2)), a PSF that varies between exposures (size, |eps|, direction), and
observed polarisations built so that the diagonal correction with b_true removes the PSF part
exactly:

    chi = chi_int + g + b_true(x) * (psm11 p1, psm22 p2)

chi_int is Gaussian with sigma_e = 0.26 per component (the realistic shape noise), g a shear
drawn per galaxy (zero mean, independent of every feature, so the null condition holds on the
whole sample) with R = 1.

Power (why the numbers below): a strongly anisotropic PSF, |eps| 0.10-0.18 (chi* ~ 0.2-0.35),
and small galaxies (r_half ~ 0.22" at 0.1"/pixel, s_w = 0.2") give s = P^sm |p| ~ 0.03. b_true
varies with rms ~0.3, so the scalar b_sm leaves residuals ~0.3 * 0.03 ~ 1e-2 in bins of a
feature, against a bin error of 0.26 / sqrt(1e4) ~ 2.6e-3 for 20 bins of 2e5 rows: ~4 sigma per
bin, chi^2 in the hundreds.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from bsm_ml.catalog import validate_catalogue

PIXEL_SCALE = 0.1      # arcsec / pixel
SIGMA_W_PIX = 2.0      # sigma_w = 0.2 arcsec
ZERO_POINT = 30.0
SIGMA_E = 0.26


def b_true_of(mag_w, r_half_arcsec, psf_r2_arcsec2, chi_perp):
    """The smooth known boost: depends on magnitude, size, PSF size and |chi_perp|."""
    return (1.0 + 0.3 * np.tanh((mag_w - 22.5) / 1.2)
            - 0.25 * np.tanh(np.log10(r_half_arcsec / 0.22) / 0.15)
            + 0.6 * (psf_r2_arcsec2 / 0.026 - 1.0)
            + 0.8 * (np.abs(chi_perp) - 0.2))


def _gauss_psm(v):
    return SIGMA_W_PIX ** 2 / (2.0 * v * (v + SIGMA_W_PIX ** 2))


def _gauss_T(v):
    return 2.0 * v * SIGMA_W_PIX ** 2 / (v + SIGMA_W_PIX ** 2)


def make_catalogue(rng: np.random.Generator, n: int, *, n_exposures: int = 100,
                   shear_sigma: float = 0.0, truth_noise: float | None = None,
                   flagged_fraction: float = 0.01, size_scale: float = 1.0,
                   b_true=b_true_of):
    """(catalogue, b_true): ``n`` noshear rows; see the module docstring.

    shear_sigma: rms per component of the per-galaxy shear g (true_g1, true_g2 columns).
    truth_noise: if not None, add the simulation-truth columns chi_round1/2 = chi_int + g +
    N(0, truth_noise) (the same galaxy measured with a round PSF).
    flagged_fraction: rows with a non-positive P^sm_11 and the NONPOSITIVE_PSM flag.
    size_scale: factor on every galaxy's half-light radius (another population).
    b_true: callable(mag_w, r_half_arcsec, psf_r2_arcsec2, chi_perp) -> the boost that nulls
    the PSF part (default ``b_true_of``).
    """
    # Exposures: PSF size, ellipticity and direction, noise.
    psf_sig = rng.uniform(0.9, 1.4, n_exposures)                      # pixels
    psf_v = psf_sig ** 2
    psf_eps = rng.uniform(0.10, 0.18, n_exposures)
    psf_ang = rng.uniform(0.0, np.pi, n_exposures)
    psf_chi_abs = 2.0 * psf_eps / (1.0 + psf_eps ** 2)
    psf_psm = _gauss_psm(psf_v)
    noise = rng.uniform(0.8, 1.2, n_exposures)
    e = rng.integers(0, n_exposures, n)
    pchi1 = psf_chi_abs[e] * np.cos(2 * psf_ang[e])
    pchi2 = psf_chi_abs[e] * np.sin(2 * psf_ang[e])
    p1, p2 = pchi1 / psf_psm[e], pchi2 / psf_psm[e]
    psf_r2 = 2.0 * psf_v[e] * PIXEL_SCALE ** 2

    # Galaxies.
    mag_w = rng.uniform(19.5, 25.0, n)
    snr = 10 ** (0.4 * (27.2 - mag_w)) * np.exp(rng.normal(0, 0.1, n)) / noise[e]
    r_half = size_scale * 0.22 * 10 ** (-0.05 * (mag_w - 22.0) + rng.normal(0, 0.12, n))
    v = (r_half / PIXEL_SCALE) ** 2 / (2 * np.log(2)) + psf_v[e]     # observed, pixel^2
    psm0 = _gauss_psm(v)
    psm11 = psm0 * (1 + rng.normal(0, 0.03, n))
    psm22 = psm0 * (1 + rng.normal(0, 0.03, n))
    chi_int = rng.normal(0.0, SIGMA_E, (2, n))
    g = rng.normal(0.0, shear_sigma, (2, n)) if shear_sigma > 0 else np.zeros((2, n))
    chi0 = chi_int + g
    norm = np.hypot(p1, p2)
    chi_perp0 = (-chi0[0] * p2 + chi0[1] * p1) / norm
    b_true = b_true(mag_w, r_half, psf_r2, chi_perp0)
    chi1 = chi0[0] + b_true * psm11 * p1
    chi2 = chi0[1] + b_true * psm22 * p2

    flags = np.zeros(n, dtype=np.int64)
    bad = rng.random(n) < flagged_fraction
    psm11 = np.where(bad, -np.abs(psm11), psm11)
    flags[bad] = 1 << 4

    flux_w = 10 ** (-0.4 * (mag_w - ZERO_POINT))
    mag = mag_w + rng.normal(0, 0.05, n)
    flux = 10 ** (-0.4 * (mag - ZERO_POINT))
    psh = 2 * SIGMA_W_PIX ** 2 / (v + SIGMA_W_PIX ** 2)
    cat = pd.DataFrame({
        "exposure_id": np.char.add("exp", e.astype(str)),
        "field_id": np.char.add("f", e.astype(str)),
        "mcal_type": "noshear", "x": rng.uniform(0, 4000, n), "y": rng.uniform(0, 4000, n),
        "flux": flux, "flux_err": flux / snr, "mag": mag, "snr": snr, "r_half_arcsec": r_half,
        "flags": flags, "chi1": chi1, "chi2": chi2, "T_pix2": _gauss_T(v),
        "psm11": psm11, "psm22": psm22, "psm12": np.zeros(n), "psm21": np.zeros(n),
        "psh11": psh, "psh22": psh, "psh12": np.zeros(n), "psh21": np.zeros(n),
        "psf_chi1": pchi1, "psf_chi2": pchi2, "psf_psm11": psf_psm[e], "psf_psm22": psf_psm[e],
        "psf_T_pix2": _gauss_T(psf_v)[e], "psf_r2_arcsec2": psf_r2, "p1": p1, "p2": p2,
        "b_sm": np.ones(n), "chi_corr1": chi1 - psm11 * p1, "chi_corr2": chi2 - psm22 * p2,
        "noise_sigma": noise[e], "pixel_scale": PIXEL_SCALE,
        "sigma_w_arcsec": SIGMA_W_PIX * PIXEL_SCALE, "zero_point": ZERO_POINT,
        "flux_w": flux_w, "mag_w": mag_w, "snr_w": snr, "mcal_step": 0.01,
        "true_g1": g[0], "true_g2": g[1], "setup": "synthetic",
    })
    if truth_noise is not None:
        cat["chi_round1"] = chi0[0] + rng.normal(0, truth_noise, n)
        cat["chi_round2"] = chi0[1] + rng.normal(0, truth_noise, n)
    return validate_catalogue(cat, "synthetic"), b_true


def with_sheared_copies(cat: pd.DataFrame, step: float = 0.01) -> pd.DataFrame:
    """``cat`` (noshear rows) plus its 1p, 1m, 2p, 2m MetaCalibration copies: the same
    galaxies with chi and chi_corr shifted by the step (response R = 1, as in the generator;
    no selection response), so calibrate's response and additive bias apply."""
    out = [cat]
    for mcal_type, d1, d2 in (("1p", step, 0), ("1m", -step, 0), ("2p", 0, step),
                              ("2m", 0, -step)):
        c = cat.copy()
        c["mcal_type"] = mcal_type
        for col, d in (("chi1", d1), ("chi_corr1", d1), ("chi2", d2), ("chi_corr2", d2)):
            c[col] = c[col] + d
        out.append(c)
    full = pd.concat(out, ignore_index=True)
    full["mcal_step"] = step
    return full


def test_b_true_nulls_the_psf_part():
    """The generator's contract: the mean residual along the PSF direction after correcting
    with b_true is zero within its error, the removed signal is large, and what is left is
    shear plus 0.26 shape noise."""
    from bsm_ml.surrogate.features import psf_frame
    cat, b = make_catalogue(np.random.default_rng(1), 50_000, shear_sigma=0.03)
    par, _, s = psf_frame(cat["chi1"], cat["chi2"], cat["psm11"], cat["psm22"], cat["p1"],
                          cat["p2"])
    r = par - b * s
    assert abs(r.mean()) < 4 * r.std() / np.sqrt(len(r))
    # The correction removes a signal that is many sigma on the whole sample.
    assert (b * s).mean() > 20 * r.std() / np.sqrt(len(r))
    g_par, _, _ = psf_frame(cat["true_g1"], cat["true_g2"], 0, 0, cat["p1"], cat["p2"])
    # residual minus shear is pure shape noise: rms 0.26
    assert abs(np.std(r - g_par) - SIGMA_E) < 0.005
