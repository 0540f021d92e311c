name: aniso_airy_grid
description: "Euclid-like Airy PSF with eps_PSF = 0.1, grid layout: c and m for b = 0, 1, b_sm"
sim:
  setup: euclid
  layout: grid
  image_size: 600
  psf_e1: 0.1
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation]
  n_fields: 40
  seed: 12
quick:
  n_fields: 4
selection:                   # linear ramps across the cuts (0.2 mag, 0.2 in ln S/N), as for
  mag_ramp: 0.2              # round_airy_grid (docs/results.md 3); the sharp cuts:
  snr_ramp: 0.2              # bsm-ml boost on the run's catalogues
n_boot: 300
