"""PSF quantities and the boosted KSB anisotropy correction (docs/method.md section 3).

The PSF is measured with the same weight width s (in arcsec) as the galaxies. Its quantities are
returned in units of the IMAGE pixels, so that a galaxy's P^sm (pixel^-2) times p (pixel^2) is
dimensionless, whatever the sampling of the PSF image.
"""

from __future__ import annotations

import numpy as np

from bsm_ml.measure.moments import measure_stamps

__all__ = ["measure_psf", "correct", "p_gamma", "ellipticity_from_chi",
           "ellipticity_modulus"]


def measure_psf(psf_image, *, psf_pixel_scale: float, image_pixel_scale: float,
                sigma_w_arcsec: float) -> dict:
    """chi*, P^sm*, P^sh*, T* and the anisotropy p of a PSF image (docs/method.md section 3).

    The PSF image (the effective PSF, pixel included; odd size, centred) may be oversampled
    (``psf_pixel_scale < image_pixel_scale``). It is measured at its own sampling with the weight
    width s = sigma_w_arcsec / psf_pixel_scale, and moments are converted to image pixels
    (lengths scale by f = psf_pixel_scale / image_pixel_scale): T scales by f^2, P^sm by f^-2,
    p by f^2; chi and P^sh are dimensionless. The result is that of the same effective PSF
    sampled at the image's pixel centres, up to the sampling error of replacing integrals by
    pixel sums (which the finer sampling reduces). That error is ~1e-6 in p for the ground Moffat
    (0.2"/px) but 5e-3 for the undersampled Euclid-like Airy at 0.1"/px with sigma_w = 0.2"
    (tests/test_measure_ksb.py): give the oversampled PSF image where one exists.

    The centroid is iterated from the array centre exactly as for galaxies, so that galaxy and
    PSF polarisations refer to the same definition of the centre (for a centred symmetric PSF
    this is the array centre).

    Returns
    -------
    dict of floats: ``psf_chi1``, ``psf_chi2``, ``psf_psm11``, ``psf_psm22``, ``psf_psm12``,
    ``psf_psm21`` (image pixel^-2), ``psf_psh11``, ``psf_psh22``, ``psf_psh12``, ``psf_psh21``,
    ``psf_T_pix2`` (image pixel^2), ``p1``, ``p2`` (p_a = chi*_a / P^sm*_aa, image pixel^2),
    ``psf_r2_arcsec2`` (unweighted R^2 = P11 + P22 about the weighted centroid over the whole
    PSF image, arcsec^2; for wide-winged PSFs such as an Airy it depends on the stamp size),
    ``psf_x``, ``psf_y`` (centroid, PSF pixels).

    Raises
    ------
    ValueError if the PSF image is not a finite 2-d array of positive sum or if its measurement
    is flagged (a bad PSF must never silently enter every galaxy's correction).
    """
    psf = np.asarray(psf_image, dtype=float)
    if psf.ndim != 2:
        raise ValueError(f"psf_image: expected a 2-d image, got shape {psf.shape}")
    if not np.all(np.isfinite(psf)):
        raise ValueError("psf_image: contains non-finite pixels")
    if not psf.sum() > 0:
        raise ValueError("psf_image: sum is not positive")
    for name, value in (("psf_pixel_scale", psf_pixel_scale),
                        ("image_pixel_scale", image_pixel_scale)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number of arcsec, got {value}")
    row = measure_stamps(psf[None], pixel_scale=psf_pixel_scale,
                         sigma_w_arcsec=sigma_w_arcsec).iloc[0]
    if row["flags"] != 0:
        raise ValueError(f"psf_image: PSF measurement flagged (flags={int(row['flags'])}); "
                         f"is the PSF image at least {2 * 4 * sigma_w_arcsec / psf_pixel_scale:.0f}"
                         f" pixels wide and centred?")
    f2 = (psf_pixel_scale / image_pixel_scale) ** 2
    out = {"psf_chi1": row["chi1"], "psf_chi2": row["chi2"], "psf_T_pix2": row["T_pix2"] * f2}
    for ab in ("11", "22", "12", "21"):
        out[f"psf_psm{ab}"] = row[f"psm{ab}"] / f2
        out[f"psf_psh{ab}"] = row[f"psh{ab}"]
    out["p1"] = out["psf_chi1"] / out["psf_psm11"]
    out["p2"] = out["psf_chi2"] / out["psf_psm22"]
    ny, nx = psf.shape
    dx2 = (np.arange(nx)[None, :] - row["x"]) ** 2
    dy2 = (np.arange(ny)[:, None] - row["y"]) ** 2
    out["psf_r2_arcsec2"] = (psf * (dx2 + dy2)).sum() / psf.sum() * psf_pixel_scale**2
    out["psf_x"], out["psf_y"] = row["x"], row["y"]
    return {k: float(v) for k, v in out.items()}


def correct(chi1, chi2, psm11, psm22, p1, p2, b):
    """The boosted anisotropy correction chi_corr_a = chi_a - b P^sm_aa p_a (docs/method.md 3, 7).

    ``b`` = 1 is standard KSB (diagonal form), 0 no correction; scalar or one per galaxy.
    Arguments broadcast with numpy rules; NaN inputs (flagged rows) stay NaN.

    Returns
    -------
    (chi_corr1, chi_corr2)
    """
    b = np.asarray(b, dtype=float)
    chi_corr1 = np.asarray(chi1, dtype=float) - b * np.asarray(psm11) * np.asarray(p1)
    chi_corr2 = np.asarray(chi2, dtype=float) - b * np.asarray(psm22) * np.asarray(p2)
    return chi_corr1, chi_corr2


def p_gamma(psh, psm, psf_psh, psf_psm):
    """KSB isotropic shear responsivity P^gamma = P^sh - P^sm (P^sm*)^-1 P^sh* (Luppino & Kaiser).

    All arguments are (..., 2, 2) tensors ([a, b] = P_ab) in consistent pixel units (PSF ones
    from :func:`measure_psf`). The shear estimate of one galaxy is (P^gamma)^-1 chi_corr; in
    bsm-ml shear comes from MetaCalibration responses instead, so this serves the cross-check
    against GalSim's KSB (tests) and users who want plain KSB shears. The factor order
    P^sm (P^sm*)^-1 P^sh* is the one GalSim uses; the order P^sh* (P^sm*)^-1 P^sm differs only at
    second order in the PSF anisotropy (< 4e-4 relative in the shears for PSF e = 0.06).
    """
    return np.asarray(psh) - np.asarray(psm) @ np.linalg.solve(psf_psm, psf_psh)


def ellipticity_modulus(chi):
    """|e| = |chi| / (1 + sqrt(1 - |chi|^2)) of a polarisation modulus |chi| (docs/method.md 2), the
    inverse of |chi| = 2 |e| / (1 + |e|^2)."""
    return chi / (1.0 + np.sqrt(1.0 - chi * chi))


def ellipticity_from_chi(chi1, chi2):
    """Shear-like ellipticity (e1, e2) of a polarisation (chi1, chi2) (docs/method.md 2)."""
    chi = np.hypot(chi1, chi2)
    with np.errstate(invalid="ignore", divide="ignore"):
        factor = np.where(chi > 0, ellipticity_modulus(chi) / chi, 0.5)
    return chi1 * factor, chi2 * factor
