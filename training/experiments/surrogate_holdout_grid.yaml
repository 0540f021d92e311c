name: surrogate_holdout_grid
description: "Held-out grid fields for the learned b_sm(x): the PSF, noise and size spreads of surrogate_train on a 9-arcsec grid without position lensing, so the +g / -g pairs share the noise at every galaxy and the true-shear response of a model's correction is measured as precisely as MetaCalibration's (Delta m of the model, without blending)"
sim:
  setup: euclid
  layout: grid
  image_size: 600
  psf_e1: {uniform: [-0.1, 0.1]}
  psf_e2: {uniform: [-0.06, 0.06]}
  psf_size_scale: {uniform: [0.9, 1.1]}
  noise_factor: {uniform: [0.8, 1.5]}
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 256
  seed: 74
quick:
  n_fields: 2
n_boot: 100
