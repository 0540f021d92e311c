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
  n_fields: 69               # the fields run in this session (each field seed is independent of n_fields)
  seed: 11
quick:
  n_fields: 4
n_boot: 300
# These catalogues were made before sep's aperture-truncation flag was restricted to the
# exposure edge (object cells made it fire at cell edges); tolerating IMAGE_EDGE is the same cut
# for these grid galaxies, which sit >= 3" from the exposure edge (STAMP_EDGE still applies).
selection:
  flags: 1024
