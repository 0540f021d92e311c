name: varying_psf
description: "PSF e1 varying linearly from -0.06 to +0.06 across the field (x), grid: c_psf and b_sm in bins of x and of the local PSF polarisation, MetaCalibration and KSB with the PSF at each cell (psf_evaluation local) or at the image centre only"
sim:
  layout: grid
  image_size: 400
  psf_e1: 0.0
  psf_e2: 0.0
  psf_variation: {e1: {x: 0.12}}
  psf_model_degree: 4
  shear: 0.01
  shear_angle_deg: [0.0, 45.0]
  variants: [shear_sign, rotation, psf_sign]
  n_fields: 6
  seed: 61
scan:
  key: setup
  values: [euclid, ground]
quick:
  n_fields: 1
metadetect: {psf_evaluation: local}
bins: {x: 6}
n_boot: 300
