"""Benchmark of the trees' learner: cross-validated score, recovery of a known b(x), fit CPU.

    nice -n 10 python benchmarks/bench_learner.py [--cv-rows 500000] [--fit-rows 500000,1000000]
        [--folds 3] [--cpu-limit 900] [--out FILE]

Measures ``GBTBoost()`` (``--model nn``: ``NNBoost()``; default parameters) of the bsm_ml on
the path, so two learners are compared by running this script on two checkouts one after the
other (benchmarks/learner.md names the commits). On ``bsm_ml.testing.boost_catalogue`` (known smooth b(x), shape noise 0.26):

- ``--cv-rows``: ``cross_val_score`` with ``GroupKFold(--folds)`` over the exposures of the
  weighted null residual (``BoostModel.score``), minus the same score of the training folds'
  scalar b_sm (mean over folds and its error); then a fit on the whole catalogue and, on an
  independent catalogue of the same size, ``rms(b - b_true)`` over the selected rows, the same
  weighted by s^2 (where the additive bias is), and the relative correction error ``rel``
  (``bsm_ml.testing.recovery``).
- ``--fit-rows``: CPU seconds (``time.process_time``, one BLAS/OpenMP thread) of
  ``fit_catalogue`` at each size, each in its own subprocess limited to ``--cpu-limit`` CPU
  seconds (a fit that exceeds it is reported as such, not waited for).
- ``--recovery-rows``: only the fit on the whole catalogue and its recovery measures (as for
  ``--cv-rows``, without the cross-validation).
- ``--per-tree-rows``: the CPU cost of one boosting iteration at that size, from two fits
  without early stopping (2 and 8 iterations) of the same sample: (cpu_8 - cpu_2) / 6, and the
  fixed cost cpu_2 - 2 x that. With the number of iterations a learner runs, it predicts the
  fit's CPU when the whole fit cannot be waited for.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import warnings


def _model(kind):
    from bsm_ml.surrogate import GBTBoost, NNBoost
    return GBTBoost() if kind == "gbt" else NNBoost()


def _recovery(model, cat, test, b_test):
    """Fit on ``cat`` (CPU s) and the recovery measures on ``test``."""
    import numpy as np

    from bsm_ml.surrogate.features import null_target, training_rows
    from bsm_ml.testing import recovery

    t0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit_catalogue(cat)
    t_fit = time.process_time() - t0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rel, bins = recovery(model.predict, test, b_test)
        sel = training_rows(test)
        sub, bt = test[sel], np.asarray(b_test)[sel]
        _, s_, _ = null_target(sub)
        err = model.predict(sub) - bt
    stop = model.metrics_["early_stopping"]
    return {"fit_cpu_s": t_fit, "stopped_at": stop["stopped_at"], "run": stop["run"],
            "unit": stop["unit"],
            "rms_b_minus_true": float(np.sqrt(np.mean(err ** 2))),
            "rms_b_minus_true_s2": float(np.sqrt(np.sum(s_ ** 2 * err ** 2) / np.sum(s_ ** 2))),
            "rel": float(rel), "worst_chi2_20bins": max(v["chi2"] for v in bins.values())}


def _recovery_only(rows, kind):
    import numpy as np

    from bsm_ml.testing import boost_catalogue
    cat, _ = boost_catalogue(np.random.default_rng(100), rows)
    test, b_test = boost_catalogue(np.random.default_rng(200), rows)
    return {"rows": rows, "model": kind, **_recovery(_model(kind), cat, test, b_test)}


def _cv(rows, folds, kind):
    import numpy as np
    import sklearn
    from sklearn.model_selection import GroupKFold, cross_val_score

    from bsm_ml.surrogate import training_sample
    from bsm_ml.testing import boost_catalogue

    sklearn.set_config(enable_metadata_routing=True)
    cat, _ = boost_catalogue(np.random.default_rng(100), rows)
    test, b_test = boost_catalogue(np.random.default_rng(200), rows)
    X, y, w, g = training_sample(cat)
    cv = GroupKFold(n_splits=folds)
    scalar = []
    for tr, te in cv.split(X, y, g):
        b0 = np.sum(w[tr] * y[tr]) / np.sum(w[tr])
        own = np.sum(w[te] * y[te]) / np.sum(w[te])
        scalar.append(1.0 - np.sum(w[te] * (y[te] - b0) ** 2)
                      / np.sum(w[te] * (y[te] - own) ** 2))
    proto = _model(kind).set_fit_request(sample_weight=True, groups=True) \
        .set_score_request(sample_weight=True)
    t0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = cross_val_score(proto, X, y, cv=cv, params={"sample_weight": w, "groups": g})
    t_cv = time.process_time() - t0
    d = s - np.array(scalar)
    return {"rows": rows, "model": kind, "n_train": len(X), "folds": folds,
            "score_minus_scalar": float(d.mean()),
            "score_minus_scalar_err": float(d.std(ddof=1) / np.sqrt(len(d))),
            "fold_scores": s.tolist(), "scalar_fold_scores": scalar, "cv_cpu_s": t_cv,
            **_recovery(_model(kind), cat, test, b_test)}


def _fit(rows, kind):
    import numpy as np

    from bsm_ml.testing import boost_catalogue

    cat, _ = boost_catalogue(np.random.default_rng(100), rows)
    model = _model(kind)
    t0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit_catalogue(cat)
    stop = model.metrics_["early_stopping"]
    return {"rows": rows, "model": kind, "fit_cpu_s": time.process_time() - t0,
            "stopped_at": stop["stopped_at"], "run": stop["run"], "unit": stop["unit"]}


def _per_tree(rows):
    import numpy as np

    from bsm_ml.surrogate import GBTBoost, training_sample
    from bsm_ml.testing import boost_catalogue

    X, y, w, _ = training_sample(boost_catalogue(np.random.default_rng(100), rows)[0])
    cpu = {}
    for k in (2, 8):
        t0 = time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            GBTBoost(max_iter=k, n_iter_no_change=10_000).fit(X, y, sample_weight=w)
        cpu[k] = time.process_time() - t0
    per = (cpu[8] - cpu[2]) / 6
    return {"rows": rows, "cpu_2_iter_s": cpu[2], "cpu_8_iter_s": cpu[8],
            "cpu_per_iteration_s": per, "cpu_fixed_s": cpu[2] - 2 * per}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cv-rows", type=int, default=500_000)
    ap.add_argument("--fit-rows", default="500000,1000000")
    ap.add_argument("--model", choices=("gbt", "nn"), default="gbt")
    ap.add_argument("--recovery-rows", default="")
    ap.add_argument("--per-tree-rows", default="")
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--cpu-limit", type=int, default=900)
    ap.add_argument("--out")
    ap.add_argument("--phase", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    if args.phase:
        kind, rows = args.phase.split(":")
        out = {"cv": lambda n: _cv(n, args.folds, args.model),
               "recovery": lambda n: _recovery_only(n, args.model),
               "fit": lambda n: _fit(n, args.model), "trees": _per_tree}[kind](int(rows))
        print(json.dumps(out))
        return
    phases = ([f"cv:{args.cv_rows}"] if args.cv_rows else []) + \
        [f"fit:{r}" for r in args.fit_rows.split(",") if r] + \
        [f"recovery:{r}" for r in args.recovery_rows.split(",") if r] + \
        [f"trees:{r}" for r in args.per_tree_rows.split(",") if r]
    results = []
    for phase in phases:
        def limit():
            resource.setrlimit(resource.RLIMIT_CPU, (args.cpu_limit, args.cpu_limit + 5))
        proc = subprocess.run([sys.executable, __file__, "--phase", phase, "--model",
                               args.model, "--folds", str(args.folds)], capture_output=True, text=True,
                              preexec_fn=limit if phase.startswith("fit") else None)
        if proc.returncode == 0:
            res = json.loads(proc.stdout.strip().splitlines()[-1])
        else:
            res = {"phase": phase, "failed": f"exit {proc.returncode} (CPU limit "
                   f"{args.cpu_limit} s for fits)", "stderr": proc.stderr[-500:]}
        res["phase"] = phase
        results.append(res)
        print(json.dumps(res), flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
