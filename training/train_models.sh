#!/usr/bin/env bash
# The shipped b_sm(x) models (models/), their training tables and their held-out evaluation
# (docs/results.md 13).
#
#   bsm-ml experiment training/experiments/surrogate_train.yaml --jobs 2 # Euclid-like training fields
#   bsm-ml experiment training/experiments/surrogate_train_ground.yaml --jobs 2 # ground-based training fields
#   bsm-ml experiment training/experiments/surrogate_holdout.yaml --jobs 2 # Euclid-like held-out fields (the evaluation uses the first 64)
#   bsm-ml experiment training/experiments/ground.yaml --jobs 2 # ground-based matched fields (held out)
#   RUNS=runs SETUPS="euclid ground" training/train_models.sh
#
# RUNS: the directory holding the runs (each as RUNS/<experiment name>/all); SETUPS: the set-ups
# to train and evaluate (default both). Simulation mode with the per-galaxy truth of the
# PSF-sign variants (--truth psf-sign), all nine features, the estimators' defaults (since
# 2026-12-17; models/README.md, "Defaults"; the former models had min_samples_leaf=200 for the
# trees and max_epochs=2000, patience=200 for the Euclid-like network). Each model is written
# with its card and its training table (models/<name>.train.parquet, docs/formats.md 3.1:
# what `bsm-ml compare --sim-train` needs for the model's own errors).
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-runs}
SETUPS=${SETUPS:-"euclid ground"}
mkdir -p models docs/figures/surrogate_holdout docs/figures/surrogate_ground
for setup in $SETUPS; do
  if [ "$setup" = euclid ]; then train=$RUNS/surrogate_train/all; else train=$RUNS/surrogate_train_ground/all; fi
  bsm-ml train "$train" --model gbt --mode simulation --truth psf-sign \
      -o models/${setup}_gbt.json --training-table models/${setup}_gbt.train.parquet --card
  bsm-ml train "$train" --model nn --mode simulation --truth psf-sign \
      -o models/${setup}_nn.safetensors --training-table models/${setup}_nn.train.parquet --card
  if [ "$setup" = euclid ]; then
    bsm-ml evaluate "$RUNS/surrogate_holdout/all" models/euclid_gbt.json models/euclid_nn.safetensors \
        --truth -o docs/figures/surrogate_holdout
  else
    bsm-ml evaluate "$RUNS/ground/all" models/ground_gbt.json models/ground_nn.safetensors \
        --bins mag_w:5,T_pix2:5 --truth -o docs/figures/surrogate_ground
  fi
done
