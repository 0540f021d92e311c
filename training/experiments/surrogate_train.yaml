name: surrogate_train
description: "Training set of the learned b_sm(x): Euclid-like random layout with a spread of PSF ellipticity, PSF size, noise and density per field; PSF-sign variants give the per-galaxy truth"
sim:
  setup: euclid
  layout: random
  image_size: 600
  psf_e1: {uniform: [-0.1, 0.1]}
  psf_e2: {uniform: [-0.06, 0.06]}
  psf_size_scale: {uniform: [0.9, 1.1]}
  noise_factor: {uniform: [0.8, 1.5]}
  density_factor: {uniform: [0.5, 1.5]}
  shear: 0.0                 # b_sm(x) is trained on noshear rows; no shear variants needed
  variants: [psf_sign]
  n_fields: 600              # the first 300 are the training fields of 2026-12-15 (fields do not depend on n_fields)
  seed: 71
quick:
  n_fields: 2
n_boot: 100
