name: round_airy_grid
description: "Euclid-like round Airy PSF (eps_PSF = 0), grid layout, +/-g and rotated variants"
sim:
  setup: euclid
  layout: grid
  image_size: 600            # 60" x 60": 6 x 6 galaxies 9" apart (plus faint ones in between)
  psf_e1: 0.0
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation]
  n_fields: 10800            # sigma_m ~ 1e-3 with the ramped cuts (docs/results.md 17); a field's seed is independent of n_fields
  seed: 11
quick:
  n_fields: 4
selection:                   # linear ramps across the cuts (0.2 mag, 0.2 in ln S/N), fixed before
  mag_ramp: 0.2              # the run; they halve sigma_m (docs/results.md 3). The sharp cuts:
  snr_ramp: 0.2              # bsm-ml bias RUN_DIR/all
n_boot: 300
