# bsm-ml built-in default: a small Euclid-like run (bsm-ml simulate --default -o DIR).
# Every key is documented in bsm_ml/sim/config.py; per-field values may be lists (cycled) or
# distributions ({uniform: [a, b]}, {normal: [mu, sigma]}, {choice: [...]}).
setup: euclid              # Airy PSF (800 nm, 1.2 m, obscuration 0.3), 0.1" pixels, mu = 27.7
image_size: 500            # pixels (50 arcsec)
layout: grid               # isolated galaxies, 9" apart
grid_spacing_arcsec: 9.0
noise_factor: 1.0
psf_e1: 0.05
psf_e2: 0.0
psf_size_scale: 1.0
shear: 0.01                # equal to the MetaCalibration step (docs/method.md section 11)
shear_angle_deg: [0.0, 45.0]   # fields alternately sheared along g1 and g2
lens_positions: false
variants: [shear_sign, rotation, psf_sign]   # 8 matched exposures per field
n_fields: 4
seed: 1
