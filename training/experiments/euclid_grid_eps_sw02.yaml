name: euclid_grid_eps_sw02
description: "Euclid-like grid, sigma_w = 0.2\": m, c and b_sm versus eps_PSF (psf_sign variants give -eps)"
sim:
  setup: euclid
  layout: grid
  image_size: 600
  sigma_w_arcsec: 0.2
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 32               # 32 x 4 points x 8 variants, ~1000 CPU-s (code of 2026-12-16)
  seed: 21
scan:
  key: psf_e1
  values: [0.025, 0.05, 0.075, 0.1]
quick:
  n_fields: 2
selection:                   # linear ramps across the cuts (0.2 mag, 0.2 in ln S/N), as for
  mag_ramp: 0.2              # round_airy_grid (docs/results.md 3); the sharp cuts:
  snr_ramp: 0.2              # bsm-ml boost on the run's catalogues
n_boot: 300
