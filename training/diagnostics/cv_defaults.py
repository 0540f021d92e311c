"""Defaults of the b_sm(x) models by cross-validation by fields over catalogue sizes.

    nice -n 10 python -m training.diagnostics.cv_defaults --model gbt|nn
        [--sizes 1000,3000,...] [--settings NAME:KEY=VALUE,...;NAME:...] [--folds 5]
        [--folds-large 3] [--large 300000] [--json OUT]

On ``bsm_ml.testing.boost_catalogue`` (known smooth b(x), shape noise 0.26) of each size,
each setting (``--settings``: a name and estimator parameters; for the trees
``min_samples_leaf=auto:DELTA`` means ``gbt.auto_min_samples_leaf(t, s, DELTA)``, the leaf
size whose b has noise DELTA) is scored by ``cross_val_score`` with ``GroupKFold`` over the
exposures (the fields of this generator; ``--folds``, or ``--folds-large`` from ``--large``
rows on, to save CPU): the held-out score is the weighted null residual relative to the
held-out fold's own scalar (``BoostModel.score``), and the scalar b_sm of the training folds
is scored the same way (``minus_scalar``), and so is the paired difference to the first
setting on the same folds (``minus_first``). A default must never score below the scalar (criterion (a)); among
those that do not, the one with the best mean score over the sizes is chosen. A model fitted
on the whole catalogue is then judged on an independent catalogue of the same size (at least
20,000 rows): ``rms_s2``, the rms of b - b_true weighted by s^2 (the additive bias a wrong b
leaves is (b - b_true) s, so this is its rms in units of the typical s; criterion (b): < 0.04
at 5e5 rows), and the relative correction error ``rel`` (``bsm_ml.testing.recovery``). The
plan and the criteria were written before the run; the table goes to models/README.md
("Defaults"). A fold whose model gives b outside the sane range scores NaN
(cross_val_score's error_score) and counts as a failure.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np
import sklearn
from sklearn.base import clone
from sklearn.model_selection import GroupKFold, cross_val_score

from bsm_ml.surrogate import GBTBoost, NNBoost, training_sample
from bsm_ml.surrogate.features import null_target, training_rows
from bsm_ml.surrogate.gbt import auto_min_samples_leaf
from bsm_ml.testing import boost_catalogue, recovery

DEFAULT_SETTINGS = {
    "gbt": "delta_b=0.05:min_samples_leaf=auto:0.05;delta_b=0.1:min_samples_leaf=auto:0.1",
    "nn": "defaults:",
}


def _scalar_scores(y, w, splits):
    out = []
    for tr, te in splits:
        b0 = np.sum(w[tr] * y[tr]) / np.sum(w[tr])
        out.append(1.0 - np.sum(w[te] * (y[te] - b0) ** 2)
                   / np.sum(w[te] * (y[te] - np.sum(w[te] * y[te]) / np.sum(w[te])) ** 2))
    return np.array(out)


def _parse_settings(text):
    """{name: {param: value}} from "NAME:K=V,K=V;NAME:..." (values: int, float, a tuple of
    ints written "16x16", or string)."""
    out = {}
    for item in filter(None, text.split(";")):
        name, _, rest = item.partition(":")
        params = {}
        for kv in filter(None, rest.split(",")):
            k, _, v = kv.partition("=")
            for conv in (int, float, lambda u: tuple(int(h) for h in u.split("x"))):
                try:
                    v = conv(v)
                    break
                except ValueError:
                    continue
            params[k] = v
        out[name] = params
    return out


def _estimator(kind, params, y, w):
    params = dict(params)
    msl = params.get("min_samples_leaf")
    if isinstance(msl, str) and msl.startswith("auto:"):
        params["min_samples_leaf"] = auto_min_samples_leaf(y * w, w, float(msl[5:]))
    Model = GBTBoost if kind == "gbt" else NNBoost
    return Model(**params).set_fit_request(sample_weight=True, groups=True) \
        .set_score_request(sample_weight=True)


def rms_s2(model, cat, b_true):
    """rms of b - b_true over the selected rows of ``cat``, weighted by s^2."""
    rows = training_rows(cat)
    sub = cat[rows]
    _, s, _ = null_target(sub)
    err = model.predict(sub) - np.asarray(b_true)[rows]
    return float(np.sqrt(np.sum(s * s * err * err) / np.sum(s * s)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", choices=("gbt", "nn"), default="gbt")
    ap.add_argument("--sizes", default="1000,3000,10000,30000,100000,300000,1000000")
    ap.add_argument("--settings")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--folds-large", type=int, default=3)
    ap.add_argument("--large", type=int, default=300_000)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sizes = [int(float(v)) for v in args.sizes.split(",")]
    settings = _parse_settings(args.settings or DEFAULT_SETTINGS[args.model])
    rows = []
    t_all = time.process_time()
    sklearn.set_config(enable_metadata_routing=True)
    for k, n in enumerate(sizes):
        cat, _ = boost_catalogue(np.random.default_rng([7, k]), n)
        test, b_test = boost_catalogue(np.random.default_rng([8, k]), max(n, 20_000))
        X, y, w, g = training_sample(cat)
        folds = args.folds if n < args.large else args.folds_large
        cv = GroupKFold(n_splits=folds)
        s_scalar = _scalar_scores(y, w, list(cv.split(X, y, g)))
        rows.append({"n": n, "n_train": len(X), "setting": "scalar", "folds": folds,
                     "score": float(s_scalar.mean()),
                     "score_err": float(s_scalar.std() / np.sqrt(len(s_scalar)))})
        print(json.dumps(rows[-1]), flush=True)
        first = None
        for name, params in settings.items():
            t0 = time.process_time()
            proto = _estimator(args.model, params, y, w)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                s = cross_val_score(proto, X, y, cv=cv, params={"sample_weight": w, "groups": g})
                full = clone(proto).fit(X, y, sample_weight=w, groups=g)
                try:
                    rel = recovery(full.predict, test, b_test)[0]
                    rms = rms_s2(full, test, b_test)
                except ValueError:          # b outside the sane range (ModelOutputError)
                    rel = rms = float("nan")
            d = s - s_scalar
            if first is None:
                first = s
            dd = s - first
            stop = full.metrics_["early_stopping"]
            rows.append({"n": n, "n_train": len(X), "setting": name, "folds": folds,
                         "params": {k: getattr(proto, k) for k in params},
                         "score": float(s.mean()), "score_err": float(s.std() / np.sqrt(len(s))),
                         "fold_minus_scalar": d.tolist(),
                         "minus_scalar": float(d.mean()),
                         "minus_scalar_err": float(d.std(ddof=1) / np.sqrt(len(d))),
                         "minus_first": float(dd.mean()),
                         "minus_first_err": float(dd.std(ddof=1) / np.sqrt(len(dd))),
                         "stopped_at": stop["stopped_at"], "run": stop["run"],
                         "rel_heldout": float(rel), "rms_s2_heldout": rms,
                         "cpu_s": time.process_time() - t0})
            print(json.dumps(rows[-1]), flush=True)
    print(f"CPU {time.process_time() - t_all:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python -m training.diagnostics.cv_defaults "
                       + " ".join(sys.argv[1:] if argv is None else argv),
                       "cpu_s": time.process_time() - t_all, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
