"""Benchmark of the b_sm(x) models: training time, prediction rate, memory peak, accuracy.

    python benchmarks/bench_surrogate.py [--rows 1000000] [--out FILE]

Each model is trained in its own subprocess on the synthetic catalogue
``bsm_ml.testing.boost_catalogue`` (``--rows`` noshear rows, seed 100) so that the reported memory
peak (``ru_maxrss``, which includes the two synthetic catalogues) is that model's alone;
``tracemalloc`` gives the peak of the Python/numpy allocations made during ``fit`` (torch's and
scikit-learn's C allocations are not traced: see the ru_maxrss growth for those). Prediction
rate is measured on a catalogue of the same size (features included) and on a prebuilt feature
array (the model alone). Accuracy: the relative correction error ``rel``
(``bsm_ml.testing.recovery``) and the largest binned chi^2 on an independent catalogue.
Side-by-side ratios in the same run: the numpy tree evaluator against scikit-learn's compiled
one (``HistGradientBoostingRegressor.predict``, same settings and number of trees, same
array), and one NN training step with 1 and with 2 torch threads.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import tracemalloc


def _phase(kind, rows):
    import numpy as np

    from bsm_ml.surrogate import GBTBoost, NNBoost
    from bsm_ml.surrogate.features import feature_table
    from bsm_ml.testing import boost_catalogue, recovery

    train, _ = boost_catalogue(np.random.default_rng(100), rows)
    test, b_test = boost_catalogue(np.random.default_rng(200), rows)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    model = GBTBoost() if kind == "gbt" else NNBoost()
    tracemalloc.start()
    t0 = time.perf_counter()
    model.fit_catalogue(train)
    t_fit = time.perf_counter() - t0
    traced_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    rss_fit = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    model.predict(test)
    t_cat = time.perf_counter() - t0
    F = feature_table(test, model.features_)
    t0 = time.perf_counter()
    model.predict(F)
    t_arr = time.perf_counter() - t0
    rel, bins = recovery(model.predict, test, b_test)
    worst = max(bins.items(), key=lambda kv: kv[1]["chi2"])
    side = _sklearn_side_by_side(model, train, test) if kind == "gbt" else {}
    return {**side, "model": kind, "rows": rows, "fit_s": t_fit,
            "iterations": getattr(model, "n_trees_", getattr(model, "n_epochs_", None)),
            "predict_catalogue_rows_per_s": rows / t_cat, "predict_array_rows_per_s": rows / t_arr,
            "tracemalloc_peak_fit_MB": traced_peak / 2 ** 20,
            "maxrss_before_fit_MB": rss0 / 1024, "maxrss_after_fit_MB": rss_fit / 1024,
            "rel_test": rel, "worst_bin_chi2_test": [worst[0], worst[1]["chi2"], worst[1]["ndof"]]}


def _sklearn_side_by_side(model, train, test):
    """Prediction rate of the numpy trees against scikit-learn's compiled evaluator on the same
    array, for a HistGradientBoostingRegressor with the same settings and number of trees
    (fitted through the public API: not the same trees, the same work), and of the 500-tree
    shipped Euclid-like model."""
    from pathlib import Path

    from sklearn.ensemble import HistGradientBoostingRegressor

    from bsm_ml.surrogate import feature_table, load, training_sample
    X, y, w, _ = training_sample(train, features=model.features_)
    est = HistGradientBoostingRegressor(
        learning_rate=model.learning_rate, max_iter=max(model.n_trees_, 1),
        max_leaf_nodes=model.max_leaf_nodes, min_samples_leaf=model.min_samples_leaf_,
        early_stopping=False, random_state=0).fit(X.to_numpy(), y, sample_weight=w)
    F = feature_table(test, model.features_)
    F = F[(F == F).all(axis=1)]
    out = {"sklearn_trees": int(est.n_iter_), "numpy_trees": int(model.n_trees_),
           "side_by_side_rows": len(F)}
    for name, fn in (("numpy", lambda: model.ensemble_.predict(F)),
                     ("sklearn", lambda: est.predict(F))):
        t0 = time.perf_counter()
        fn()
        out[f"predict_array_rows_per_s_{name}"] = len(F) / (time.perf_counter() - t0)
    out["numpy_over_sklearn_rate"] = (out["predict_array_rows_per_s_numpy"]
                                      / out["predict_array_rows_per_s_sklearn"])
    shipped = load(Path(__file__).resolve().parent.parent / "models" / "euclid_gbt.json")
    Fs = feature_table(test, shipped.features_)
    Fs = Fs[(Fs == Fs).all(axis=1)]
    t0 = time.perf_counter()
    shipped.ensemble_.predict(Fs)
    out["predict_rows_per_s_shipped_500_trees"] = len(Fs) / (time.perf_counter() - t0)
    return out


def _thread_ratio():
    import torch

    from bsm_ml.surrogate.loss import group_null_loss_torch
    from bsm_ml.surrogate.nn import BoostNet, random_groups
    out = {}
    for nt in (1, 2):
        torch.set_num_threads(nt)
        net = BoostNet(8, (32, 32))
        opt = torch.optim.AdamW(net.parameters(), 1e-3)
        g = torch.Generator().manual_seed(0)
        x = torch.randn(32768, 8, generator=g)
        t, s = 0.26 * torch.randn(32768, generator=g), 0.05 * torch.rand(32768, generator=g)
        t0 = time.perf_counter()
        for _ in range(30):
            r = t - net(x) * s
            loss = group_null_loss_torch(r, random_groups(net.standardise(x), 2, 6, g), t * t,
                                         49)
            opt.zero_grad()
            loss.backward()
            opt.step()
        out[nt] = (time.perf_counter() - t0) / 30
    return {"nn_step_s_1_thread": out[1], "nn_step_s_2_threads": out[2],
            "ratio_2_over_1": out[2] / out[1]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--phase", choices=("gbt", "nn", "threads"))
    ap.add_argument("--out", default=None, help="write the results as JSON")
    args = ap.parse_args()
    if args.phase:
        res = _thread_ratio() if args.phase == "threads" else _phase(args.phase, args.rows)
        print(json.dumps(res))
        return
    results = {"load_average_start": os.getloadavg(), "cpus": os.cpu_count()}
    for phase in ("threads", "gbt", "nn"):
        proc = subprocess.run([sys.executable, __file__, "--phase", phase, "--rows",
                               str(args.rows)], capture_output=True, text=True, check=True)
        results[phase] = json.loads(proc.stdout.strip().splitlines()[-1])
        print(phase, json.dumps(results[phase], indent=1), flush=True)
    results["load_average_end"] = os.getloadavg()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
