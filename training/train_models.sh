#!/usr/bin/env bash
# The shipped b_sm(x) models (models/) and their held-out evaluation (docs/results.md 13).
#
#   bsm-ml experiment training/experiments/surrogate_train.yaml --jobs 2 # Euclid-like training fields
#   bsm-ml experiment training/experiments/surrogate_train_ground.yaml --jobs 2 # ground-based training fields
#   bsm-ml experiment training/experiments/surrogate_holdout.yaml --jobs 2 # Euclid-like held-out fields (the evaluation used the first 64)
#   bsm-ml experiment training/experiments/ground.yaml --jobs 2 # ground-based matched fields (held out)
#   training/train_models.sh
#
# Simulation mode with the per-galaxy truth of the PSF-sign variants (--truth psf-sign).
# min_samples_leaf = 200: about 1% of the 15,000 rows of the first training sets, as the shipped
# trees were made (with scikit-learn's boosting then; the trees are now fitted by bsm-ml's own
# histogram boosting, so a re-run gives other trees). The default is now "auto", the leaf size
# from the target's noise (models/README.md, "Defaults"); the shipped models have not been
# retrained with it. The Euclid-like network: max_epochs = 2000, patience = 200, chosen over the
# defaults and batch_size = 4096 by 5-fold cross-validation on the training fields
# (docs/results.md 12f): with ~30,000 rows a batch is the whole training split, one step per
# epoch, and the defaults stopped after ~50 steps.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-runs}
mkdir -p models docs/figures/surrogate_holdout docs/figures/surrogate_ground
for setup in euclid ground; do
  if [ $setup = euclid ]; then train=$RUNS/surrogate_train/all; else train=$RUNS/surrogate_train_ground/all; fi
  bsm-ml train "$train" --model gbt --mode simulation --truth psf-sign \
      --param min_samples_leaf=200 -o models/${setup}_gbt.json --card
  if [ $setup = euclid ]; then nn_params="--param max_epochs=2000 --param patience=200"; else nn_params=""; fi
  bsm-ml train "$train" --model nn --mode simulation --truth psf-sign $nn_params \
      -o models/${setup}_nn.safetensors --card
done
bsm-ml evaluate $RUNS/surrogate_holdout/all models/euclid_gbt.json models/euclid_nn.safetensors \
    --truth -o docs/figures/surrogate_holdout
bsm-ml evaluate $RUNS/ground/all models/ground_gbt.json models/ground_nn.safetensors \
    --bins mag_w:5,T_pix2:5 --truth -o docs/figures/surrogate_ground
