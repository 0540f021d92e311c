name: surrogate_train_ground
description: "Training set of the learned b_sm(x), ground-based: Moffat beta = 2 (FWHM 0.7\", 0.2\" pixels, sigma_w 0.6\"), grid layout, a spread of PSF ellipticity, PSF size and noise per field; PSF-sign variants give the per-galaxy truth"
sim:
  setup: ground
  layout: grid
  image_size: 400
  psf_e1: {uniform: [-0.1, 0.1]}
  psf_e2: {uniform: [-0.06, 0.06]}
  psf_size_scale: {uniform: [0.9, 1.1]}
  noise_factor: {uniform: [0.8, 1.5]}
  shear: 0.0
  variants: [psf_sign]
  n_fields: 200
  seed: 73
quick:
  n_fields: 2
n_boot: 100
