"""Which early-stopping split a b_sm(x) model should use, judged on the training set only.

    python -m training.diagnostics.cv_validation_split CAT [--model nn] [--folds 5]
        [--param NAME=VALUE ...] [--splits rows,fields] [--json OUT]

K-fold cross-validation by whole fields (scikit-learn's GroupKFold over field_id, shuffled
with --seed): each fold's fields are held out, a model is trained
(simulation mode, ``--truth psf-sign`` rows) on the others once with each early-stopping split
(``validation_by``: rows, or whole fields), and its per-galaxy truth residual
(``bsm_ml.validate.evaluate.truth_residuals``) is binned on the held-out fold. The chi^2 of the
folds are independent and are summed per column; ``p_flip`` combines the folds' sign-flip
p-values (``evaluate._clustered_bins``; Fisher's method), which stay calibrated when a bin of
a field-level column holds few fields. A feature that takes one value per field
(noise_sigma, the PSF size and ellipticity) lets a model fit each field's own noise; a split by
rows then rewards that, a split by fields does not. The held-out test fields
(``surrogate_holdout``) are not read. The training folds' scalar b_sm is shown for scale.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import pandas as pd
from sklearn.model_selection import GroupKFold

from bsm_ml.calibrate import shear_response
from bsm_ml.catalog import read_catalogue
from bsm_ml.cli.evaluate import DEFAULT_BINS, parse_bins
from bsm_ml.cli.train import parse_params
from bsm_ml.surrogate.gbt import GBTBoost
from bsm_ml.surrogate.nn import NNBoost
from bsm_ml.surrogate.truth import psf_sign_truth
from bsm_ml.validate.evaluate import truth_residuals

SPLITS = {"rows": None, "fields": "field_id"}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("catalogue")
    ap.add_argument("--model", choices=("nn", "gbt"), default="nn")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--bins", default=DEFAULT_BINS)
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--splits", default="rows,fields",
                    help="early-stopping splits to train with (default rows,fields); one of them "
                         "compares settings given with --param")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    Model = NNBoost if args.model == "nn" else GBTBoost
    params = parse_params(args.param, Model)
    if not set(args.splits.split(",")) <= set(SPLITS):
        ap.error(f"--splits: {args.splits!r}; choose from {','.join(SPLITS)}")
    splits = {name: SPLITS[name] for name in args.splits.split(",")}
    bins = parse_bins(args.bins)

    cat = read_catalogue(args.catalogue)
    rows = []
    folds = GroupKFold(n_splits=args.folds, shuffle=True, random_state=args.seed).split(
        cat, groups=cat["field_id"].to_numpy())
    for k, (tr, te) in enumerate(folds):
        train, test = cat.iloc[tr], cat.iloc[te]
        response = shear_response(test, b=1.0, n_boot=0, rng=np.random.default_rng(0)).R
        models = {split: Model(mode="simulation", validation_by=by, random_state=args.seed,
                               **params).fit_catalogue(psf_sign_truth(train))
                  for split, by in splits.items()}
        # The training folds' scalar b_sm, for scale.
        boosts = {"scalar": float(next(iter(models.values())).metrics_["b_sm_scalar"]), **models}
        overall, binned = truth_residuals(test, boosts, bins=bins, response=response,
                                          rng=np.random.default_rng([args.seed, k]))
        chi = binned.groupby(["column", "b"], sort=False)[["chi2", "ndof", "p_flip"]].first()
        for (column, split), v in chi.iterrows():
            rows.append({"fold": k, "column": column, "split": split, "chi2": v["chi2"],
                         "ndof": int(v["ndof"]), "log_p_flip": np.log(v["p_flip"])})
        for _, o in overall.iterrows():
            rows.append({"fold": k, "column": "overall", "split": o["b"],
                         "chi2": (o["c_truth"] / o["c_truth_err"]) ** 2, "ndof": 1})
        print(f"fold {k}: {len(test['field_id'].unique())} held-out fields", flush=True)
    table = pd.DataFrame(rows).groupby(["column", "split"], sort=False)[
        ["chi2", "ndof", "log_p_flip"]].sum(min_count=1)
    from scipy import stats
    table["p"] = stats.chi2.sf(table["chi2"], table["ndof"])
    # Fisher's combination of the folds' sign-flip p-values (independent folds).
    table["p_flip"] = stats.chi2.sf(-2 * table.pop("log_p_flip"), 2 * args.folds)
    with pd.option_context("display.width", 120, "display.float_format", "{:.3g}".format):
        print(f"{args.model}, {args.folds}-fold cross-validation by fields, chi^2 of the "
              f"per-galaxy truth residual summed over the held-out folds:")
        print(table.to_string())
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python -m training.diagnostics.cv_validation_split "
                       + " ".join(argv if argv is not None else sys.argv[1:]),
                       "table": table.reset_index().to_dict("records")}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
