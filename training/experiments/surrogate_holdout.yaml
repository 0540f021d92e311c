name: surrogate_holdout
description: "Held-out fields for the learned b_sm(x): the distributions of surrogate_train, new seeds, with +-g, rotation and +-eps_PSF variants (m and c with the model against the scalar b_sm)"
sim:
  setup: euclid
  layout: random
  image_size: 600
  psf_e1: {uniform: [-0.1, 0.1]}
  psf_e2: {uniform: [-0.06, 0.06]}
  psf_size_scale: {uniform: [0.9, 1.1]}
  noise_factor: {uniform: [0.8, 1.5]}
  density_factor: {uniform: [0.5, 1.5]}
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  lens_positions: true
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 128
  seed: 72
quick:
  n_fields: 2
n_boot: 100
