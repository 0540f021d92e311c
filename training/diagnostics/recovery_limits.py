"""What limits the recovery of a smooth b(x) by the default models: variance or bias?

    nice -n 10 python -m training.diagnostics.recovery_limits [--rows 100000] [--models gbt,nn]
        [--json OUT]

On ``bsm_ml.testing.boost_catalogue`` (known smooth b(x), shape noise 0.26): two independent
training catalogues A and B of ``--rows`` rows and one test catalogue (at least 2e5 rows). All
errors are rms of b - b_true over the test's training rows, weighted by s^2 (as in
models/README.md, "Defaults"):

- ``floor_const``: the noise of one constant b fitted as a leaf is, b = sum t / sum s,
  ``0.26 sqrt(N) / sum s`` on A; a fit with k effective parameters has an s^2-weighted rms of
  about ``floor_const sqrt(k)`` (variance only).
- oracle fits by weighted least squares of y = t / s with weight s (the models' loss):
  ``oracle_param``, the 5 parameters of the true functional form (``b_true_of``: 1 and the
  four terms; no bias, the variance of 5 parameters); ``oracle_additive``, piecewise-linear
  functions (``--knots`` knots at quantiles) of the four features b depends on (little bias,
  the variance of a flexible additive fit in the right features); ``additive_all``, the same of
  all eight safe features (what a user without the truth could fit).
- the default ``GBTBoost()`` / ``NNBoost()`` fitted on A and on B: ``rms_A``, ``rms_B``;
  ``rms_diff`` = rms(b_A - b_B); the fit variance per model ``var = rms_diff^2 / 2`` and the
  squared bias of the mean fit ``bias2 = rms((b_A + b_B) / 2 - b_true)^2 - rms_diff^2 / 4``
  (E|mean - b_true|^2 = bias^2 + var / 2). Variance dominates when ``rms_diff / sqrt(2)`` is
  close to ``rms_A``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np

from bsm_ml.surrogate import GBTBoost, NNBoost
from bsm_ml.surrogate.features import SAFE_FEATURES, feature_table, null_target, training_rows
from bsm_ml.testing import SIGMA_E, boost_catalogue

TRUE_FEATURES = ("mag_w", "r_half_arcsec", "psf_r2_arcsec2", "abs_chi_perp")


def sample(cat, b_true):
    """(F, y, s, b_true, good) of the training rows with finite features and s > 0 (``good``,
    a mask over the training rows), F a dict by name."""
    rows = training_rows(cat)
    sub = cat[rows]
    t, s, _ = null_target(sub)
    F = feature_table(sub, SAFE_FEATURES)
    good = np.all(np.isfinite(F), axis=1) & np.isfinite(t) & (s > 0)
    return ({f: F[good, j] for j, f in enumerate(SAFE_FEATURES)}, t[good] / s[good], s[good],
            np.asarray(b_true)[rows][good], good)


def rms_s2(b, b_true, s):
    return float(np.sqrt(np.sum(s * s * (b - b_true) ** 2) / np.sum(s * s)))


def param_basis(F, _knots=None):
    return np.column_stack([np.ones(len(F["mag_w"])), np.tanh((F["mag_w"] - 22.5) / 1.2),
                            np.tanh(np.log10(F["r_half_arcsec"] / 0.22) / 0.15),
                            F["psf_r2_arcsec2"], F["abs_chi_perp"]])


def hat_basis(F, knots):
    """1 and piecewise-linear hat functions on the knots of each feature (clamped outside)."""
    cols = [np.ones(len(next(iter(F.values()))))]
    for f, kn in knots.items():
        x = np.clip(F[f], kn[0], kn[-1])
        for i in range(1, len(kn)):      # hats 1..K-1 (hat 0 is 1 - the rest: collinear)
            lo = kn[i - 1]
            hi = kn[i + 1] if i + 1 < len(kn) else None
            up = (x - lo) / (kn[i] - lo)
            down = np.ones_like(x) if hi is None else (hi - x) / (hi - kn[i])
            cols.append(np.clip(np.minimum(up, down), 0.0, 1.0))
    return np.column_stack(cols)


def wls(basis, y, s):
    """Coefficients of weighted least squares of y on basis with weight s."""
    sw = np.sqrt(s)
    return np.linalg.lstsq(basis * sw[:, None], y * sw, rcond=None)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--models", default="gbt,nn")
    ap.add_argument("--knots", type=int, default=8)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    t_all = time.process_time()
    n = args.rows
    (cA, bA), (cB, bB) = (boost_catalogue(np.random.default_rng([9, n, k]), n) for k in (0, 1))
    cT, bT = boost_catalogue(np.random.default_rng([9, n, 2]), max(n, 200_000))
    FA, yA, sA, _, _ = sample(cA, bA)
    FB, yB, sB, _, _ = sample(cB, bB)
    FT, _, sT, btT, keep = sample(cT, bT)
    out = {"rows": n, "n_train": len(yA),
           "floor_const": float(SIGMA_E * np.sqrt(len(sA)) / np.sum(sA)),
           "b_true_rms_about_const": rms_s2(np.sum(btT * sT**2) / np.sum(sT**2), btT, sT)}
    print(json.dumps(out), flush=True)
    for name, basis, feats in (("oracle_param", param_basis, None),
                               ("oracle_additive", hat_basis, TRUE_FEATURES),
                               ("additive_all", hat_basis, SAFE_FEATURES)):
        knots = None if feats is None else {
            f: np.unique(np.quantile(FA[f], np.linspace(0, 1, args.knots))) for f in feats}
        pred = [basis(FT, knots) @ wls(basis(F, knots), y, s)
                for F, y, s in ((FA, yA, sA), (FB, yB, sB))]
        n_par = basis(FT, knots).shape[1]
        out[name] = {"n_params": n_par, "rms_A": rms_s2(pred[0], btT, sT),
                     "rms_B": rms_s2(pred[1], btT, sT),
                     "rms_diff": rms_s2(pred[0], pred[1], sT)}
        print(json.dumps({name: out[name]}), flush=True)
    for kind in filter(None, args.models.split(",")):
        preds, fits = [], []
        for cat in (cA, cB):
            model = GBTBoost() if kind == "gbt" else NNBoost()
            t0 = time.process_time()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model.fit_catalogue(cat)
                preds.append(model.predict(cT[training_rows(cT)]))
            stop = model.metrics_["early_stopping"]
            fits.append({"cpu_s": time.process_time() - t0, "stopped_at": stop["stopped_at"],
                         "run": stop["run"]})
        pA, pB = preds[0][keep], preds[1][keep]
        diff = rms_s2(pA, pB, sT)
        mean = rms_s2((pA + pB) / 2, btT, sT)
        out[kind] = {"rms_A": rms_s2(pA, btT, sT), "rms_B": rms_s2(pB, btT, sT),
                     "rms_diff": diff, "var_per_fit": diff**2 / 2,
                     "bias2": mean**2 - diff**2 / 4, "rms_mean_of_two": mean, "fits": fits}
        print(json.dumps({kind: out[kind]}), flush=True)
    out["cpu_s"] = time.process_time() - t_all
    print(f"CPU {out['cpu_s']:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python -m training.diagnostics.recovery_limits "
                       + " ".join(sys.argv[1:] if argv is None else argv), **out}, fh, indent=1)


if __name__ == "__main__":
    main()
