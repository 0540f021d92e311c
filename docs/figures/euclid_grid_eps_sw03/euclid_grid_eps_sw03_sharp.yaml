name: euclid_grid_eps_sw03_sharp
description: 'Euclid-like grid, sigma_w = 0.3": m, c and b_sm versus eps_PSF (psf_sign
  variants give -eps) (the paper''s sharp cuts)'
sim:
  setup: euclid
  layout: grid
  image_size: 600
  sigma_w_arcsec: 0.3
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg:
  - 0.0
  - 45.0
  variants:
  - shear_sign
  - rotation
  - psf_sign
  n_fields: 32
  seed: 21
scan:
  key: psf_e1
  values:
  - 0.025
  - 0.05
  - 0.075
  - 0.1
quick:
  n_fields: 2
n_boot: 300
