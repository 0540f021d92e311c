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
  n_fields: 4000             # sigma_m <= 2e-3 needs ~56x the 69 fields of the first run (each field seed is independent of n_fields)
  seed: 11
quick:
  n_fields: 4
n_boot: 300
