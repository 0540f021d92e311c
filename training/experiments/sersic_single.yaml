# The boost b of single noise-free Sersic galaxies versus Sersic n.
# Each galaxy is drawn with the anisotropic PSF (sheared by eps_psf along +e1) and with the same
# PSF made round; b = sum u.(chi_aniso - chi_round) / sum u.(P^sm_diag p) over a 9 x 9 grid of
# intrinsic ellipticities uniform in -0.5..0.5 per component (bsm_ml/report/single_galaxy.py).
# No MetaCalibration: p is that of the observed (anisotropic) PSF, from its 5x oversampled
# effective-PSF image.
kind: single_galaxy
name: sersic_single
description: "Single noise-free Sersic galaxies (r_eff = 0.3\"): b vs n, eps_PSF = 0.05"
setups: [gaussian, euclid]          # Gaussian FWHM 0.2" and Euclid-like Airy, both 0.1" pixels
sersic_n: [0.5, 1.0, 1.5, 2.0, 3.0, 4.0]
r_eff_arcsec: 0.3
sigma_w_arcsec: [0.2, 0.3]
eps_psf: 0.05
psf_angle_deg: 0.0
eps_psf_check: [0.1]                # nominal PSF size only
size_scales: [0.9, 1.1]             # the +-10% PSF-size band
e_max: 0.5
n_e: 9
quick:
  sersic_n: [0.5, 1.0, 4.0]
  n_e: 3
