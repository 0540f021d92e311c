# bsm-ml demo: a small Euclid-like run with an anisotropic PSF (eps_PSF = 0.1).
# 8 fields x 8 matched variants (+/-g, 90-degree rotation, +/-eps_PSF); a few minutes on 2 cores.
name: demo
description: "bsm-ml demo: Euclid-like Airy PSF, eps_PSF = 0.1, grid layout"
sim:
  setup: euclid
  layout: grid
  image_size: 600
  psf_e1: 0.1
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 8
  seed: 2026
bins:
  mag_w: 4
n_boot: 200
