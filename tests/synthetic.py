"""Synthetic catalogues with known response, biases and PSF leakage (test helper, no images).

:func:`synthetic_catalogue` draws a schema-complete catalogue (``bsm_ml.catalog`` columns, all
five mcal_types, truth columns filled) from a simple linear model of the measured polarisation,
so calibration code can be tested against exactly known m, c, response and boost. It is shared
by the calibrate and surrogate tests.

The model (docs/method.md 3, 5 and 6). Galaxy i of field f has an intrinsic polarisation chi_int
(Gaussian, ``shape_sigma`` per component), smear polarisability P^sm_aa (pixel^-2, lognormal
around ``psm_mean``), a fixed-weight magnitude mag_w0 (uniform in ``mag_range``), a half-light
radius and measurement noise n_i (``meas_sigma`` per component). In the exposure of variant v
(true shear g_v, PSF ellipticity e_v) and mcal_type t (MetaCalibration shear delta_t, e.g.
(+step, 0) for 1p) its catalogue row has

    chi_a   = s_v chi_int,a + R_i [(1 + m_a) g_v,a + c_a + delta_t,a] + b_i P^sm_aa p_v,a
              + n_i,a + n_iv,a + n_it,a
    R_i     = response (1 - |chi_int|^2 / 2)                  (per-galaxy response)
    p_v,a   = chi*_a / P^sm*,   chi* = 2 e_v / (1 + |e_v|^2),  P^sm* = ``psf_psm``
    mag_w   = mag_w0 - 2.5 log10(1 + kappa s_v chi_int . ((1 + m) g_v + delta_t))
    snr     = 10 ** (-0.4 (mag_w - 27.5))

with s_v = -1 in rotated variants (a 90-degree rotation flips the polarisation), b_i =
``b_true`` (scalar, or a callable of the galaxy properties), n_iv noise of ``variant_sigma``
drawn per exposure and shared by its five mcal_types (matched variants never see exactly the
same pixels), n_it independent noise of ``mcal_sigma`` per row (the MetaCalibration images
differ a little: the per-galaxy response then scatters by about sqrt(2) mcal_sigma / step), kappa =
``selection_response``. Hence, for any selection that does not depend on chi_int (kappa = 0):

- the response is <R_i> = response (1 - shape_sigma^2) (Gaussian chi_int), R11 = R22;
- gamma_hat = <chi_corr>_noshear / R = (1 + m) g + c + (b_true - b) <P^sm p> / R;
- so m and c are exactly ``m_true`` and ``c_true`` (also with kappa != 0, which only moves
  galaxies across the magnitude cut, consistently in the sheared copies), and the boost that
  nulls the PSF-induced additive bias is b_true.

Matched variants (``matched=True``, docs/method.md 6) share galaxies and noise n_i: ``shear_sign``
gives +g/-g, ``rotation`` the 90-degree rotated field, ``psf_sign`` the PSF ellipticity +e/-e.
With ``matched=False`` every variant draws new galaxies (the same field_id is kept), which is
what the matched design saves. Exposure ids are ``f0007_g+_r0_p-`` (shear sign, rotated, PSF
sign); field ids ``f0007``.

A fraction ``flag_fraction`` of galaxies is flagged NONPOSITIVE_PSM in all their rows (so the
flags do not break the pairing of variants) and carries NaN chi, chi_corr and psm (as a failed
measurement would), so code that forgets the selection fails loudly.
Positions x, y are random and not rotated with the galaxies (nothing here reads them).
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd

from bsm_ml.catalog import FLAGS, MCAL_TYPES, validate_catalogue

VARIANTS = ("shear_sign", "rotation", "psf_sign")
ZERO_POINT = 30.0
PIXEL_SCALE = 0.1


def expected_response(response: float = 1.6, shape_sigma: float = 0.26) -> float:
    """<R_i> = response (1 - shape_sigma^2) of the model, for a chi-independent selection."""
    return response * (1.0 - shape_sigma**2)


def synthetic_catalogue(rng: np.random.Generator, n_fields: int = 20, n_per_field: int = 200,
                        *, m_true=0.0, c_true=0.0, b_true=1.0, psf_e=(0.05, 0.0),
                        shear=(0.01, 0.0), variants=VARIANTS, matched: bool = True,
                        response: float = 1.6, shape_sigma: float = 0.26,
                        meas_sigma: float = 0.05, variant_sigma: float = 0.01,
                        mcal_sigma: float = 3e-4,
                        selection_response: float = 0.0, stored_b: float = 1.0,
                        mcal_step: float = 0.01, flag_fraction: float = 0.01,
                        psm_mean: float = 0.08, psf_psm: float = 0.15,
                        mag_range=(19.5, 25.5), setup: str = "synthetic") -> pd.DataFrame:
    """A schema-complete synthetic catalogue following the model of the module docstring.

    Parameters
    ----------
    rng : numpy Generator (all draws).
    n_fields, n_per_field : fields and galaxies per field (before selection; with the default
        magnitude range about 3/4 pass the default Selection).
    m_true, c_true : float or (2,) multiplicative and additive shear bias per component.
    b_true : float, or callable(props: dict of arrays "mag_w", "r_half_arcsec", "psm11") ->
        per-galaxy boost of the PSF leakage.
    psf_e : (2,) or (n_fields, 2) PSF ellipticity (sign flipped in psf_sign = -1 variants).
    shear : (2,) or (n_fields, 2) applied reduced shear (sign flipped in shear_sign variants).
    variants : subset of ("shear_sign", "rotation", "psf_sign"), each doubles the exposures.
    matched : whether variants share galaxies and noise.
    response, shape_sigma, meas_sigma, variant_sigma, mcal_sigma, selection_response : see
        the model.
    stored_b : boost of the stored chi_corr columns (and of column b_sm).
    mcal_step : MetaCalibration step (column mcal_step).
    psm_mean, psf_psm : galaxy and PSF smear polarisabilities, pixel^-2.
    """
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        raise ValueError(f"synthetic_catalogue: unknown variants {sorted(unknown)}")
    shear = np.broadcast_to(np.asarray(shear, float), (n_fields, 2))
    psf_e = np.broadcast_to(np.asarray(psf_e, float), (n_fields, 2))
    m = np.broadcast_to(np.asarray(m_true, float), (2,))
    c = np.broadcast_to(np.asarray(c_true, float), (2,))

    combos = list(itertools.product([1, -1] if "shear_sign" in variants else [1],
                                    [False, True] if "rotation" in variants else [False],
                                    [1, -1] if "psf_sign" in variants else [1]))
    v_shear = np.array([x[0] for x in combos], float)
    v_rot = np.array([x[1] for x in combos])
    v_psf = np.array([x[2] for x in combos], float)
    n_var, n_types, n_gal = len(combos), len(MCAL_TYPES), n_per_field
    delta = mcal_step * np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], float)

    # Galaxy properties: axis 1 is 1 for matched variants (shared), n_var otherwise.
    src = (n_fields, 1 if matched else n_var, 1, n_gal)
    chi_int = rng.normal(0.0, shape_sigma, src + (2,))
    noise = rng.normal(0.0, meas_sigma, src + (2,))
    psm = psm_mean * np.exp(0.3 * rng.normal(size=src))[..., None] * (
        1 + 0.03 * rng.normal(size=src + (2,)))
    mag_w0 = rng.uniform(*mag_range, size=src)
    r_half = 0.3 * 10 ** (-0.08 * (mag_w0 - 22.0)) * np.exp(0.3 * rng.normal(size=src))
    xy = rng.uniform(0.0, 900.0, src + (2,))
    b_gal = (b_true({"mag_w": mag_w0, "r_half_arcsec": r_half, "psm11": psm[..., 0]})
             if callable(b_true) else np.full(src, float(b_true)))
    R_gal = response * (1.0 - 0.5 * (chi_int**2).sum(-1))

    # Exposure-level quantities (n_fields, n_var, 1, 1, 2).
    g = (v_shear[None, :, None] * shear[:, None, :])[:, :, None, None, :]
    e = (v_psf[None, :, None] * psf_e[:, None, :])[:, :, None, None, :]
    psf_chi = 2 * e / (1 + (e**2).sum(-1, keepdims=True))
    p = psf_chi / psf_psm
    sign = np.where(v_rot, -1.0, 1.0)[None, :, None, None, None]
    d = delta[None, None, :, None, :]

    chi_rot = sign * chi_int
    chi = (chi_rot + R_gal[..., None] * ((1 + m) * g + c + d) + b_gal[..., None] * psm * p
           + noise + rng.normal(0.0, variant_sigma, (n_fields, n_var, 1, n_gal, 2))
           + rng.normal(0.0, mcal_sigma, (n_fields, n_var, n_types, n_gal, 2)))
    flux_factor = 1 + selection_response * (chi_rot * ((1 + m) * g + d)).sum(-1)
    mag_w = mag_w0 - 2.5 * np.log10(flux_factor)
    full = (n_fields, n_var, n_types, n_gal)
    mag = mag_w + 0.05 * rng.normal(size=full)
    snr = 10 ** (-0.4 * (mag_w - 27.5))
    flagged = np.broadcast_to(rng.random(src) < flag_fraction, full)
    chi[flagged] = np.nan
    psm = np.broadcast_to(psm, full + (2,)).copy()
    psm[flagged] = np.nan
    chi_corr = chi - stored_b * psm * p

    def col(a):
        return np.broadcast_to(a, full).reshape(-1)

    field_ids = np.array([f"f{i:04d}" for i in range(n_fields)], dtype=object)
    exp_ids = np.array([[f"{f}_g{'+' if s > 0 else '-'}_r{int(r)}_p{'+' if q > 0 else '-'}"
                         for s, r, q in combos] for f in field_ids], dtype=object)
    flux = 10 ** (-0.4 * (mag - ZERO_POINT))
    flux_w = 10 ** (-0.4 * (mag_w - ZERO_POINT))
    psf_e_rows = np.broadcast_to(e, full + (2,))
    df = pd.DataFrame({
        "exposure_id": col(exp_ids[:, :, None, None]),
        "field_id": col(field_ids[:, None, None, None]),
        "mcal_type": col(np.array(MCAL_TYPES, dtype=object)[None, None, :, None]),
        "x": col(xy[..., 0]), "y": col(xy[..., 1]),
        "flux": col(flux), "flux_err": col(flux / snr), "mag": col(mag), "snr": col(snr), "snr_w": col(snr),
        "r_half_arcsec": col(r_half),
        "flags": col(np.where(flagged, FLAGS["NONPOSITIVE_PSM"], 0)),
        "chi1": col(chi[..., 0]), "chi2": col(chi[..., 1]),
        "T_pix2": col(0.7 * (r_half / PIXEL_SCALE) ** 2),
        "psm11": col(psm[..., 0]), "psm22": col(psm[..., 1]), "psm12": 0.0, "psm21": 0.0,
        "psh11": col(R_gal), "psh22": col(R_gal), "psh12": 0.0, "psh21": 0.0,
        "psf_chi1": col(psf_chi[..., 0]), "psf_chi2": col(psf_chi[..., 1]),
        "psf_psm11": psf_psm, "psf_psm22": psf_psm, "psf_T_pix2": 4.0, "psf_r2_arcsec2": 0.04,
        "p1": col(p[..., 0]), "p2": col(p[..., 1]),
        "b_sm": float(stored_b),
        "chi_corr1": col(chi_corr[..., 0]), "chi_corr2": col(chi_corr[..., 1]),
        "noise_sigma": 1.0, "pixel_scale": PIXEL_SCALE, "sigma_w_arcsec": 0.2,
        "zero_point": ZERO_POINT, "flux_w": col(flux_w), "mag_w": col(mag_w),
        "mcal_step": mcal_step,
        "true_g1": col(g[..., 0]), "true_g2": col(g[..., 1]),
        "rotated": col(v_rot[None, :, None, None]),
        "psf_sign": col(v_psf[None, :, None, None].astype(int)),
        "true_psf_e1": col(psf_e_rows[..., 0]), "true_psf_e2": col(psf_e_rows[..., 1]),
        "setup": setup,
    })
    return validate_catalogue(df, "synthetic catalogue")
