name: noise_factor
description: "Euclid-like grid, eps_PSF = 0.05: m, b_sm and c with the baseline b_sm versus the noise factor"
sim:
  setup: euclid
  layout: grid
  image_size: 600
  psf_e1: 0.05
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 16
  seed: 41
scan:
  key: noise_factor
  values: [0.8, 1.0, 1.25, 1.5]
reference: 1.0                # the same galaxies at every point: paired changes against f_noise = 1
baseline_b: 1.137            # b_sm of euclid_grid_eps_sw02 at eps_PSF = 0.05 (docs/results.md)
quick:
  n_fields: 2
n_boot: 300
