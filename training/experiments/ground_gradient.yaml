name: ground_gradient
description: "Ground-based double Moffat with an ellipticity gradient (core 0.8 FWHM, 70% flux; wing 1.4 FWHM, rotated by 90 deg), grid: c for b = 0, 1, m, b_sm"
sim:
  setup: ground_gradient
  layout: grid
  image_size: 400
  psf_e1: 0.05
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 16
  seed: 44
quick:
  n_fields: 2
n_boot: 300
