"""Synthetic catalogues in the catalogue schema with known calibration and a known b_sm(x), for
testing code that reads catalogues (no images are drawn).

    from bsm_ml.testing import synthetic_catalogue, boost_catalogue, observed_catalogue
    cat = synthetic_catalogue(np.random.default_rng(1), 20, 200, m_true=0.01, b_true=1.2)
    cat, b_true = boost_catalogue(np.random.default_rng(2), 100_000)      # noshear rows
    data = observed_catalogue(np.random.default_rng(3), 100_000, extra_b=lambda r: 0.6 * (r - 0.3))

Both generators return catalogues that pass ``bsm_ml.catalog.validate_catalogue``.

``synthetic_catalogue``: a calibration catalogue
--------------------------------------------------
All five mcal_types, matched shear-sign / rotation / PSF-sign variants, truth columns filled,
drawn from a simple linear model of the measured polarisation, so calibration code can be
tested against exactly known m, c, response and boost.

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

``boost_catalogue``: a catalogue with a smooth known b_true(x)
----------------------------------------------------------------
Noshear rows (``with_sheared_copies`` adds the four sheared ones) with Gaussian-galaxy KSB
quantities (docs/method.md 3: P^sm = s_w^2 / (2 v (v + s_w^2)) for per-axis variance v,
weighted size T = 2 v s_w^2 / (v + s_w^2)), a PSF that varies between exposures (size, |eps|,
direction), and observed polarisations built so that the diagonal correction with b_true
removes the PSF part exactly:

    chi = chi_int + g + b_true(x) * (psm11 p1, psm22 p2)

chi_int is Gaussian with sigma_e = 0.26 per component (the realistic shape noise), g a shear
drawn per galaxy (zero mean, independent of every feature, so the null condition holds on the
whole sample) with R = 1. Each exposure is its own field.

Power (why the defaults): a strongly anisotropic PSF, |eps| 0.10-0.18 (chi* ~ 0.2-0.35),
and small galaxies (r_half ~ 0.22" at 0.1"/pixel, s_w = 0.2") give s = P^sm |p| ~ 0.03. The
default b_true (``b_true_of``) varies with rms ~0.3, so the scalar b_sm leaves residuals
~0.3 * 0.03 ~ 1e-2 in bins of a feature, against a bin error of 0.26 / sqrt(1e4) ~ 2.6e-3 for
20 bins of 2e5 rows: ~4 sigma per bin, chi^2 in the hundreds.

``observed_catalogue``: the "data" side of a data-vs-simulation comparison
---------------------------------------------------------------------------
``boost_catalogue`` rows with their sheared copies and the truth columns dropped, optionally
with an extra b(r_half) term the simulations lack (a population mismatch) and an additive bias
along the PSF direction (a detector-like effect, a constant in the PSF frame, which a
data-trained b absorbs as c / s). ``boost_catalogue`` with the defaults is the matching
"simulation".
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd

from .catalog import FLAGS, MCAL_TYPES, validate_catalogue
from .catalog import TRUTH_COLUMNS as CATALOGUE_TRUTH

__all__ = ["synthetic_catalogue", "expected_response", "boost_catalogue", "b_true_of",
           "with_sheared_copies", "observed_catalogue", "size_term", "recovery",
           "VARIANTS", "SIGMA_E", "PIXEL_SCALE", "ZERO_POINT"]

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


# -- a catalogue with a known smooth b_true(x) --------------------------------------------------
SIGMA_W_PIX = 2.0      # sigma_w = 0.2 arcsec at PIXEL_SCALE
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


def boost_catalogue(rng: np.random.Generator, n: int, *, n_exposures: int = 100,
                    shear_sigma: float = 0.0, truth_noise: float | None = None,
                    flagged_fraction: float = 0.01, size_scale: float = 1.0,
                    r_half_range=None, psf_eps_range=(0.10, 0.18), b_true=b_true_of):
    """(catalogue, b_true): ``n`` noshear rows with a known b_true per row (module docstring).

    n_exposures: exposures (= fields) the rows are spread over; each has its own PSF size
    (sigma 0.09-0.14"), |eps| (uniform in ``psf_eps_range``), direction and noise level.

    shear_sigma: rms per component of the per-galaxy shear g (true_g1, true_g2 columns).
    truth_noise: if not None, add the simulation-truth columns chi_round1/2 = chi_int + g +
    N(0, truth_noise) (the same galaxy measured with a round PSF).
    flagged_fraction: rows with a non-positive P^sm_11 and the NONPOSITIVE_PSM flag.
    size_scale: factor on every galaxy's half-light radius (another population).
    r_half_range: None (r_half ~ 0.22" 10^(-0.05 (mag_w - 22) + N(0, 0.12)), correlated with
    magnitude) or (lo, hi) arcsec: r_half uniform in that range, independent of magnitude.
    b_true: callable(mag_w, r_half_arcsec, psf_r2_arcsec2, chi_perp) -> the boost that nulls
    the PSF part (default ``b_true_of``).
    """
    # Exposures: PSF size, ellipticity and direction, noise.
    psf_sig = rng.uniform(0.9, 1.4, n_exposures)                      # pixels
    psf_v = psf_sig ** 2
    psf_eps = rng.uniform(*psf_eps_range, n_exposures)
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
    if r_half_range is None:
        r_half = 0.22 * 10 ** (-0.05 * (mag_w - 22.0) + rng.normal(0, 0.12, n))
    else:
        r_half = rng.uniform(*r_half_range, n)
    r_half = size_scale * r_half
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




def size_term(r_half_arcsec, amplitude: float = 0.3):
    """A b(size) dependence the nominal population lacks: ``amplitude`` tanh(log10(0.22" /
    r_half) / 0.15) (larger boost for small galaxies, smaller for large ones)."""
    return amplitude * np.tanh(np.log10(0.22 / np.asarray(r_half_arcsec, float)) / 0.15)


def observed_catalogue(rng: np.random.Generator, n: int, *, extra_b=None,
                       c_detector: float = 0.0, **kwargs) -> pd.DataFrame:
    """An "observed" catalogue for a data-vs-simulation comparison (module docstring).

    ``boost_catalogue(rng, n, **kwargs)`` with b_true = ``b_true_of`` + ``extra_b(r_half)``
    (``extra_b``: callable of r_half_arcsec, or None), all five mcal types
    (``with_sheared_copies``), an additive bias ``c_detector`` along each row's PSF
    anisotropy added to chi and chi_corr, and every truth column dropped (it is data).
    """
    if extra_b is not None:
        def b_true(mag_w, r_half_arcsec, psf_r2_arcsec2, chi_perp):
            return (b_true_of(mag_w, r_half_arcsec, psf_r2_arcsec2, chi_perp)
                    + extra_b(r_half_arcsec))
        kwargs["b_true"] = b_true
    cat = with_sheared_copies(boost_catalogue(rng, n, **kwargs)[0])
    if c_detector:
        norm = np.hypot(cat["p1"], cat["p2"])
        for a in "12":
            cat[f"chi{a}"] += c_detector * cat[f"p{a}"] / norm
            cat[f"chi_corr{a}"] += c_detector * cat[f"p{a}"] / norm
    truth = (*CATALOGUE_TRUTH, "chi_round1", "chi_round2")
    return cat.drop(columns=[c for c in truth if c in cat.columns])


def recovery(b_of, cat: pd.DataFrame, b_true, *, features=None, n_bins: int = 20):
    """How well a boost recovers ``b_true`` on ``cat`` (selected noshear rows, default
    selection): ``(rel, {feature: binned null chi^2})``.

    ``rel = rms((b - b_true) s) / rms((b_true - b0) s)``, b0 the best constant in that norm
    (so rel >= 1 for any scalar): the error of the correction relative to the part of it a
    constant cannot capture, weighted by s because b is unconstrained (and irrelevant) where
    s -> 0. The chi^2 per feature (``features``, default the safe ones) is
    ``bsm_ml.surrogate.loss.binned_null_chi2`` of the residual t - b s in ``n_bins`` quantile
    bins. ``b_of``: callable(catalogue rows) -> b per row (e.g. a model's ``predict``).
    """
    from .surrogate.features import SAFE_FEATURES, feature_table, null_target, training_rows
    from .surrogate.loss import binned_null_chi2

    features = SAFE_FEATURES if features is None else tuple(features)
    rows = training_rows(cat)
    sub, bt = cat[rows], np.asarray(b_true)[rows]
    t, s, _ = null_target(sub)
    b = b_of(sub)
    b0 = np.sum(bt * s * s) / np.sum(s * s)
    rel = np.sqrt(np.mean(((b - bt) * s) ** 2) / np.mean(((bt - b0) * s) ** 2))
    F = feature_table(sub, features)
    return rel, {f: binned_null_chi2(F[:, j], t - b * s, n_bins) for j, f in enumerate(features)}
