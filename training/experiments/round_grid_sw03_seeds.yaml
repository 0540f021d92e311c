name: round_grid_sw03_seeds
description: "check of c1 in euclid_grid_eps_sw03: its galaxies (seed 21) and new ones (seed 22) with a round PSF, sigma_w = 0.3\""
sim:
  setup: euclid
  layout: grid
  image_size: 600
  sigma_w_arcsec: 0.3
  psf_e1: 0.0
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation]
  n_fields: 32
  seed: 21
scan:
  key: seed
  values: [21, 22]
quick:
  n_fields: 2
selection:                   # as euclid_grid_eps_sw03
  mag_ramp: 0.2
  snr_ramp: 0.2
n_boot: 300
