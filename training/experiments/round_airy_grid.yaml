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
  n_fields: 120
  seed: 11
quick:
  n_fields: 4
n_boot: 300
