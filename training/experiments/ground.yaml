name: ground
description: "Ground-based ground set-up (Moffat beta = 2, FWHM 0.7\", 0.2\" pixels, sigma_w = 0.6\"), grid: c for b = 0, 1, m, b_sm"
sim:
  setup: ground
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
