name: density_factor
description: "Euclid-like random layout, eps_PSF = 0.05: m, b_sm and c with the baseline b_sm versus density n_fac"
sim:
  setup: euclid
  layout: random
  lens_positions: true
  image_size: 600
  psf_e1: 0.05
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 8                 # 8 x 4 points x 8 variants, ~2000 CPU-s
  seed: 42
scan:
  key: density_factor
  values: [0.5, 1.0, 1.5, 2.0]
baseline_b: 1.137
bins: {nn_dist_arcsec: 5}     # blending: distance to the nearest detection
quick:
  n_fields: 2
n_boot: 300
