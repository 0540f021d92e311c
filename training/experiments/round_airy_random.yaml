name: round_airy_random
description: "Euclid-like round Airy PSF (eps_PSF = 0), random layout (blending), +/-g and rotated variants, with and without lensed positions"
sim:
  setup: euclid
  layout: random
  fft_wrap_tolerance: 2.5e-5   # FFT boxes from the wrapped light, not GalSim's 128 minimum
                              # (benchmarks/sim.md: images within 1.6e-4 sigma)
  density_factor: 1.0
  image_size: 600
  psf_e1: 0.0
  psf_e2: 0.0
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation]
  n_fields: 100              # per point: about half a CPU-hour each (both points within one CPU-hour)
  seed: 13
scan:
  key: lens_positions        # true: blends respond to shear as on the sky; false: the +/-g pairs
  values: [true, false]      # keep their pixel noise at the galaxy (docs/method.md 11)
quick:
  n_fields: 1
n_boot: 300
