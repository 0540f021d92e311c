name: aniso_airy_grid_psf_sign
description: "Euclid-like grid, Airy PSF with eps_PSF = 0.1 and sigma_w = 0.2\", +-g, rotated and +-eps_PSF variants: m at b = 1 and b = b_sm to 1e-3, accumulated across runs"
sim:
  setup: euclid
  layout: grid
  image_size: 600
  sigma_w_arcsec: 0.2
  psf_e1: 0.1
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 5500             # sigma_m ~ 1e-3 with the ramped cuts (docs/results.md 17, 18); a field's seed is independent of n_fields
  seed: 31                   # not 21: new fields, independent of those of euclid_grid_eps_sw02
quick:
  n_fields: 2
selection:                   # linear ramps across the cuts (0.2 mag, 0.2 in ln S/N), as for
  mag_ramp: 0.2              # round_airy_grid (docs/results.md 3)
  snr_ramp: 0.2
n_boot: 300
