name: psf_model_r2
description: "Euclid-like grid, eps_PSF = 0.05: change of m and c with a PSF-model size error Delta R^2/R^2 (correction uses the wrong PSF)"
sim:
  setup: euclid
  layout: grid
  image_size: 600
  psf_e1: 0.05
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 16
  seed: 43
scan:
  key: psf_model_delta_r2
  values: [-0.02, -0.01, 0.0, 0.01, 0.02]
baseline_b: 1.137
reference: 0.0                # changes of m and c against the exact PSF model (paired errors)
tolerances: {c_psf1: 7.6e-5, m: 3.0e-4}  # docs/method.md 9
quick:
  n_fields: 2
n_boot: 300
