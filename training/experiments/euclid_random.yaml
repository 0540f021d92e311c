name: euclid_random
description: "Euclid-like random layout (blending), eps_PSF = 0.05: m, c, b_sm; in bins of magnitude and size"
sim:
  setup: euclid
  layout: random
  fft_wrap_tolerance: 2.5e-5   # FFT boxes from the wrapped light, not GalSim's 128 minimum
                              # (benchmarks/sim.md: images within 1.6e-4 sigma)
  density_factor: 1.0
  lens_positions: true       # blends must respond to shear as on the sky (docs/method.md 10, 11)
  image_size: 600
  psf_e1: 0.05
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 24               # 24 x 8 variants, ~900 CPU-s (code of 2026-12-16)
  seed: 31
quick:
  n_fields: 2
bins:
  mag_w: 5
  r_half_arcsec: 5
  T_pix2: 5                  # continuous fixed-weight size: no migration between copies
selection:                   # linear ramps across the cuts (0.2 mag, 0.2 in ln S/N), as for
  mag_ramp: 0.2              # round_airy_grid (docs/results.md 3); the sharp cuts:
  snr_ramp: 0.2              # bsm-ml boost on the run's catalogues
n_boot: 300
