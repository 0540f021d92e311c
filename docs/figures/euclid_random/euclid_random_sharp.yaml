name: euclid_random_sharp
description: 'Euclid-like random layout (blending), eps_PSF = 0.05: m, c, b_sm; in
  bins of magnitude and size (the paper''s sharp cuts)'
sim:
  setup: euclid
  layout: random
  density_factor: 1.0
  lens_positions: true
  image_size: 600
  psf_e1: 0.05
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg:
  - 0.0
  - 45.0
  variants:
  - shear_sign
  - rotation
  - psf_sign
  n_fields: 24
  seed: 31
quick:
  n_fields: 2
bins:
  mag_w: 5
  r_half_arcsec: 5
  T_pix2: 5
n_boot: 300
