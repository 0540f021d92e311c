"""The PSF ellipticity a fixed-weight measurement sees, versus the weight width (docs/method.md 3, 6).

A PSF with an ellipticity gradient (the double Moffat of ``bsm_ml.sim.psf``: core and wing
sheared in opposite directions) has no single ellipticity: the KSB correction of a galaxy uses
the PSF polarisation chi* measured with the galaxy's weight, so the ellipticity that matters
is the one at the weight width of the measurement. This module measures chi* of a set-up's
effective PSF (pixel included) with round Gaussian weights of several widths and converts it
to the shear-like ellipticity |eps*| = |chi*| / (1 + sqrt(1 - |chi*|^2)) (docs/method.md 2).

    python -m bsm_ml.cli.psf_weight ground_gradient --e1 0.05 --sigma-w 0.3 0.45 0.6 0.9 1.5
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bsm_ml.measure import ellipticity_from_chi, measure_psf
from bsm_ml.sim.psf import effective_psf_image
from bsm_ml.sim.scene import SETUPS

__all__ = ["psf_ellipticity_vs_weight"]


def psf_ellipticity_vs_weight(setup: str, sigmas_arcsec, *, e1: float = 0.05, e2: float = 0.0,
                              psf_stamp_size: int | None = None) -> list[dict]:
    """chi* and eps* of ``setup``'s PSF with ellipticity (e1, e2), per weight width (arcsec).

    The PSF stamp (image pixels) is the set-up's, widened to 12 widths of the widest weight
    (the moments need the weight to fall to ~1e-8 at the edge), unless given.
    """
    s = SETUPS[setup]
    spec = dataclasses.replace(s.psf, e1=e1, e2=e2)
    oversampling = s.oversampling
    stamp = psf_stamp_size or max(s.psf_stamp_size,
                                  int(np.ceil(12 * max(sigmas_arcsec) / s.pixel_scale)))
    img = effective_psf_image(spec.galsim(), s.pixel_scale, oversampling, stamp)
    rows = []
    for sigma in sigmas_arcsec:
        m = measure_psf(img, psf_pixel_scale=s.pixel_scale / oversampling,
                        image_pixel_scale=s.pixel_scale, sigma_w_arcsec=float(sigma))
        eps1, eps2 = ellipticity_from_chi(m["psf_chi1"], m["psf_chi2"])
        rows.append({"setup": setup, "sigma_w_arcsec": float(sigma), "psf_chi1": m["psf_chi1"],
                     "psf_chi2": m["psf_chi2"], "eps1": float(eps1), "eps2": float(eps2)})
    return rows
