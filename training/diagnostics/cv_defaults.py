"""Defaults of the b_sm(x) models by cross-validation by fields over catalogue sizes.

    nice -n 10 python -m training.diagnostics.cv_defaults [--sizes 1000,3000,...]
        [--fracs 0.01,0.02,...] [--folds 5] [--json OUT]

On ``bsm_ml.testing.boost_catalogue`` (known smooth b(x), shape noise 0.26) of each size, a
GBTBoost with ``min_samples_leaf = gbt.auto_min_samples_leaf(t, s, delta_b)`` for each
``delta_b`` (``--delta-b``; the leaf size whose b has that noise) is scored
by ``cross_val_score`` with ``GroupKFold`` over the exposures (the fields of this generator):
the held-out score is the weighted null residual relative to the held-out fold's own scalar
(``BoostModel.score``), and the scalar b_sm of the training folds is scored the same way. A
default must never score below the scalar (criterion (a)); among those that do not, the one
with the best mean score over the sizes is chosen. The relative correction error ``rel`` on
an independent catalogue (``bsm_ml.testing.recovery``) is printed for scale. The plan and the
criterion were written before the run; the table goes to models/README.md ("Defaults"). A
fold whose model gives b outside the sane range scores NaN (cross_val_score's error_score) and
counts as a failure.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
import sklearn
from sklearn.base import clone
from sklearn.model_selection import GroupKFold, cross_val_score

from bsm_ml.surrogate import GBTBoost, training_sample
from bsm_ml.surrogate.gbt import auto_min_samples_leaf
from bsm_ml.testing import boost_catalogue, recovery


def _scalar_scores(X, y, w, g, cv):
    out = []
    for tr, te in cv.split(X, y, g):
        b0 = np.sum(w[tr] * y[tr]) / np.sum(w[tr])
        out.append(1.0 - np.sum(w[te] * (y[te] - b0) ** 2)
                   / np.sum(w[te] * (y[te] - np.sum(w[te] * y[te]) / np.sum(w[te])) ** 2))
    return np.array(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1000,3000,10000,30000,100000")
    ap.add_argument("--delta-b", default="0.05,0.1,0.2,0.4")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sizes = [int(v) for v in args.sizes.split(",")]
    deltas = [float(v) for v in args.delta_b.split(",")]
    rows = []
    t0 = time.process_time()
    sklearn.set_config(enable_metadata_routing=True)
    for k, n in enumerate(sizes):
        cat, _ = boost_catalogue(np.random.default_rng([7, k]), n)
        test, b_test = boost_catalogue(np.random.default_rng([8, k]), max(n, 20_000))
        X, y, w, g = training_sample(cat)
        cv = GroupKFold(n_splits=args.folds)
        s_scalar = _scalar_scores(X, y, w, g, cv)
        rows.append({"n": n, "n_train": len(X), "rule": "scalar", "score": float(s_scalar.mean()),
                     "score_err": float(s_scalar.std() / np.sqrt(len(s_scalar)))})
        for delta_b in deltas:
            msl = auto_min_samples_leaf(y * w, w, delta_b)
            proto = GBTBoost(min_samples_leaf=msl).set_fit_request(sample_weight=True, groups=True) \
                .set_score_request(sample_weight=True)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                s = cross_val_score(proto, X, y, cv=cv, params={"sample_weight": w, "groups": g})
                full = clone(proto).fit(X, y, sample_weight=w)
                try:
                    rel = recovery(full.predict, test, b_test)[0]
                except ValueError:          # b outside the sane range (ModelOutputError)
                    rel = float("nan")
            d = s - s_scalar
            rows.append({"n": n, "n_train": len(X), "rule": f"delta_b={delta_b}", "msl": msl,
                         "score": float(s.mean()), "score_err": float(s.std() / np.sqrt(len(s))),
                         "minus_scalar": float(d.mean()),
                         "minus_scalar_err": float(d.std(ddof=1) / np.sqrt(len(d))),
                         "n_trees_full": int(full.n_trees_), "rel_heldout": float(rel)})
            print(json.dumps(rows[-1]), flush=True)
    print(f"CPU {time.process_time() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python -m training.diagnostics.cv_defaults "
                       + " ".join(argv or []), "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
