"""Benchmark of the tree evaluator (``bsm_ml.surrogate.trees``): rows per CPU-second, one thread.

    OMP_NUM_THREADS=1 python benchmarks/bench_trees.py [--rows 1000000] [--old 2e7bb3a]
        [--fit-rows 200000] [--out FILE]

Side by side in one process, on the same feature arrays (``--rows`` rows of the synthetic
catalogue ``bsm_ml.testing.boost_catalogue``, seed 200, rows with a non-finite feature dropped):

- the compiled evaluator of this checkout (``TreeEnsemble.predict``);
- the numpy lookup-table evaluator it replaced (``bsm_ml/surrogate/trees.py`` at ``--old``,
  read from git history), on the same trees: the outputs must be bit-identical;
- scikit-learn's compiled ``HistGradientBoostingRegressor.predict`` for the default-size model
  (the same settings and number of trees, fitted through its public API on the same training
  sample: the same work, not the same trees).

Models: the two shipped GBT models (``models/*_gbt.json``) and a default ``GBTBoost()`` fitted on
``--fit-rows`` rows (seed 100), a typical default-size model. Rates are the best of
``--repeat`` timings in CPU seconds (``time.process_time``; one thread, so CPU time is the time
on one core whatever else the machine runs). The first prediction in a fresh process (numba's
import and the load of the cached machine code) is timed separately, in a subprocess.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _old_module(commit):
    import importlib.util
    source = subprocess.run(["git", "-C", str(REPO), "show",
                             f"{commit}:bsm_ml/surrogate/trees.py"], capture_output=True,
                            text=True, check=True).stdout
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader("old_trees", None))
    exec(compile(source, f"{commit}:trees.py", "exec"), module.__dict__)
    return module


def _cpu_rate(predict, F, repeat):
    """(rows per CPU-second, CPU seconds): the best of ``repeat`` calls ``predict(F)``."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        predict(F)
        best = min(best, time.process_time() - t0)
    return len(F) / best, best


def _first_prediction():
    """CPU seconds of a fresh process's first prediction (a 10-row array; numba's import and
    the load of the cached kernel), and of importing bsm_ml.surrogate before it."""
    code = ("import time, numpy as np; t0 = time.process_time(); "
            "from bsm_ml.surrogate import load; t1 = time.process_time(); "
            f"m = load({str(REPO / 'models' / 'euclid_gbt.json')!r}); "
            "F = np.zeros((10, len(m.features_))); t2 = time.process_time(); "
            "m.ensemble_.predict(F); t3 = time.process_time(); "
            "print(t1 - t0, t3 - t2)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    return {"import_bsm_ml_surrogate_cpu_s": float(out[0]),
            "first_predict_cpu_s": float(out[1])}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--fit-rows", type=int, default=200_000)
    ap.add_argument("--old", default="2e7bb3a", help="commit of the earlier evaluator")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None, help="write the results as JSON")
    args = ap.parse_args()

    import numpy as np
    from sklearn.ensemble import HistGradientBoostingRegressor
    from threadpoolctl import threadpool_limits

    from bsm_ml.surrogate import GBTBoost, feature_table, load, training_sample
    from bsm_ml.testing import boost_catalogue

    results = {"load_average_start": os.getloadavg(), "rows": args.rows,
               "first": _first_prediction()}
    old = _old_module(args.old)
    with threadpool_limits(limits=1):
        test, _ = boost_catalogue(np.random.default_rng(200), args.rows)
        train, _ = boost_catalogue(np.random.default_rng(100), args.fit_rows)
        t0 = time.process_time()
        fitted = GBTBoost().fit_catalogue(train)
        results["default_fit_cpu_s"] = time.process_time() - t0
        models = {"default GBTBoost()": fitted}
        models.update({p.name: load(p) for p in sorted((REPO / "models").glob("*_gbt.json"))})
        for name, model in models.items():
            ens = model.ensemble_
            F = feature_table(test, model.features_)
            F = np.ascontiguousarray(F[np.isfinite(F).all(axis=1)])
            old_ens = old.TreeEnsemble(ens.baseline, [old.Tree(**{f.name: getattr(t, f.name) for f in
                                                                  dataclasses.fields(old.Tree)})
                                                      for t in ens.trees], ens.n_features)
            b_new, b_old = ens.predict(F), old_ens.predict(F)
            row = {"trees": len(ens.trees),
                   "leaves_max": max((int(np.sum(t.feature < 0)) for t in ens.trees), default=1),
                   "rows": len(F), "identical_to_old": bool(np.array_equal(b_new, b_old))}
            row["new_rows_per_s"], row["new_cpu_s"] = _cpu_rate(ens.predict, F, args.repeat)
            row["old_rows_per_s"], row["old_cpu_s"] = _cpu_rate(old_ens.predict, F, 1)
            if model is fitted:
                X, y, w, _ = training_sample(train, features=model.features_)
                est = HistGradientBoostingRegressor(
                    learning_rate=model.learning_rate, max_iter=max(model.n_trees_, 1),
                    max_leaf_nodes=model.max_leaf_nodes, min_samples_leaf=model.min_samples_leaf_,
                    early_stopping=False, random_state=0).fit(X.to_numpy(), y, sample_weight=w)
                row["sklearn_trees"] = int(est.n_iter_)
                row["sklearn_rows_per_s"], row["sklearn_cpu_s"] = _cpu_rate(
                    est.predict, F, args.repeat)
            results[name] = row
            print(name, json.dumps(row), flush=True)
    results["load_average_end"] = os.getloadavg()
    print(json.dumps(results["first"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
