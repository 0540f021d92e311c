name: aniso_airy_grid_sharp
description: 'Euclid-like Airy PSF with eps_PSF = 0.1, grid layout: c and m for b
  = 0, 1, b_sm (the paper''s sharp cuts)'
sim:
  setup: euclid
  layout: grid
  image_size: 600
  psf_e1: 0.1
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg:
  - 0.0
  - 45.0
  variants:
  - shear_sign
  - rotation
  n_fields: 40
  seed: 12
quick:
  n_fields: 4
n_boot: 300
