"""Where a b_sm(x) model's Delta m comes from, galaxy by galaxy (a diagnostic, not an estimator).

    python -m training.diagnostics.delta_m_sources CAT MODEL --scalar-b B [--component 1]
        [--image-size 600] [--n-boot 200] [--seed 0] [--json OUT]

``bsm_ml.validate.evaluate.correction_response`` splits a model's Delta m into T_a, the
response of its change to the correction, D = (b - b_scalar) P^sm_aa p_a, to the true shear of
the +-g variants, and M_aa, MetaCalibration's response of the same D (Delta m_a ~ Mbar - T_a).
This script matches detections (which the estimators never do) to say which part of D makes T
and M differ, for the fields sheared along component a:

- true pairs: the noshear detections of the +g and the -g exposure of one field, rotation and
  PSF sign, matched after un-lensing their positions (x -> S(g)^-1 (x - c) + c about the image
  centre c, as ``bsm_ml.sim.scene`` lenses them) to within ``--match-pix`` pixels, mutual
  nearest neighbours; MetaCalibration pairs: the 1p and the 1m detections of one exposure
  (positions within a cell differ by < 1 pixel).
- each response, sum(D+) - sum(D-) over the selected rows / (N 2 g R), splits into galaxies
  selected in both members of a pair (``matched``) and the rest (``selection``: galaxies that
  cross a cut, or are not matched); the matched part into ``d_b`` = (b+ - b-) s_mean and
  ``d_s`` = (b - b_scalar)_mean (s+ - s-), s = P^sm_aa p_a; and ``d_b`` into the features: the
  change of b+ when feature f takes the value of the - member, one feature at a time
  (interactions are the remainder).

Errors: bootstrap over fields (the same resampling for the true and the MetaCalibration terms,
so their difference is paired).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pandas as pd

from bsm_ml.calibrate import Selection, select
from bsm_ml.catalog import read_catalogue
from bsm_ml.surrogate import load
from bsm_ml.surrogate.features import feature_table
from training.diagnostics.matching import pairs, unlens


def _terms(plus, minus, i, j, F, delta_b, s, model, features):
    """Per-pair-set sums: total, matched, selection, d_b, d_s and per-feature parts of d_b."""
    sel_p, sel_m = plus["sel"], minus["sel"]
    both = sel_p[i] & sel_m[j]
    i, j = i[both], j[both]
    out = {"total": np.sum((delta_b * s)[plus["rows"][sel_p]])
           - np.sum((delta_b * s)[minus["rows"][sel_m]])}
    rp, rm = plus["rows"][i], minus["rows"][j]
    out["matched"] = np.sum(delta_b[rp] * s[rp] - delta_b[rm] * s[rm])
    out["selection"] = out["total"] - out["matched"]
    s_mean = 0.5 * (s[rp] + s[rm])
    out["d_b"] = np.sum((delta_b[rp] - delta_b[rm]) * s_mean)
    out["d_s"] = np.sum(0.5 * (delta_b[rp] + delta_b[rm]) * (s[rp] - s[rm]))
    b_plus = model.predict(F[rp])
    for k, name in enumerate(features):
        swapped = F[rp].copy()
        swapped[:, k] = F[rm, k]
        out[f"f:{name}"] = np.sum((b_plus - model.predict(swapped)) * s_mean)
    out["n"] = 0.5 * (sel_p.sum() + sel_m.sum())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("catalogue")
    ap.add_argument("model")
    ap.add_argument("--scalar-b", type=float, required=True)
    ap.add_argument("--component", type=int, default=1, choices=(1, 2))
    ap.add_argument("--match-pix", type=float, default=1.0)
    ap.add_argument("--image-size", type=int, default=600, help="square image side, pixels")
    ap.add_argument("--n-boot", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    a = args.component - 1

    cat = read_catalogue(args.catalogue).reset_index(drop=True)   # labels = positions
    model = load(args.model)
    sel = select(cat, Selection())
    F = feature_table(cat, model.features_)
    b = model.predict(F)
    delta_b = np.where(sel, b - args.scalar_b, 0.0)
    s = (cat[f"psm{a + 1}{a + 1}"] * cat[f"p{a + 1}"]).to_numpy()
    s = np.where(sel, s, 0.0)
    g_a = cat[f"true_g{a + 1}"].to_numpy()
    g_other = cat[f"true_g{2 - a}"].to_numpy()
    along = (np.abs(g_a) > 1e-6) & (np.abs(g_other) < 1e-6)
    sub = cat[along]
    centre = np.full(2, (args.image_size - 1) / 2.0)
    rows_of = {k: sub.index.to_numpy()[v]
               for k, v in sub.groupby(["exposure_id", "mcal_type"]).indices.items()}
    x, y = cat["x"].to_numpy(), cat["y"].to_numpy()
    step = float(cat["mcal_step"].iloc[0])

    per_field = {"true": {}, "mcal": {}}
    exposures = sub.drop_duplicates("exposure_id")[["exposure_id", "field_id", "true_g1",
                                                    "true_g2", "rotated", "psf_sign"]]
    for (field, _rot, _psf), grp in exposures.groupby(["field_id", "rotated", "psf_sign"]):
        gp = grp[grp[f"true_g{a + 1}"] > 0]
        gm = grp[grp[f"true_g{a + 1}"] < 0]
        if len(gp) != 1 or len(gm) != 1:
            continue
        ep, em = gp.iloc[0], gm.iloc[0]
        sets = []
        rp, rm = rows_of.get((ep.exposure_id, "noshear")), rows_of.get((em.exposure_id,
                                                                       "noshear"))
        if rp is not None and rm is not None:
            xp, yp = unlens(x[rp], y[rp], ep.true_g1, ep.true_g2, centre)
            xm, ym = unlens(x[rm], y[rm], em.true_g1, em.true_g2, centre)
            i, j = pairs(xp, yp, xm, ym, args.match_pix)
            sets.append(("true", {"rows": rp, "sel": sel[rp]}, {"rows": rm, "sel": sel[rm]},
                         i, j))
        for e in (ep, em):
            tp, tm = ("1p", "1m") if a == 0 else ("2p", "2m")
            r1, r2 = rows_of.get((e.exposure_id, tp)), rows_of.get((e.exposure_id, tm))
            if r1 is None or r2 is None:
                continue
            i, j = pairs(x[r1], y[r1], x[r2], y[r2], args.match_pix)
            sets.append(("mcal", {"rows": r1, "sel": sel[r1]}, {"rows": r2, "sel": sel[r2]},
                         i, j))
        for kind, plus, minus, i, j in sets:
            t = _terms(plus, minus, i, j, F, delta_b, s, model, model.features_)
            acc = per_field[kind].setdefault(field, {})
            for k, v in t.items():
                acc[k] = acc.get(k, 0.0) + v

    fields = sorted(set(per_field["true"]) & set(per_field["mcal"]))
    keys = [k for k in per_field["true"][fields[0]] if k != "n"]
    tables = {kind: pd.DataFrame([per_field[kind][f] for f in fields], index=fields)
              for kind in per_field}
    # Normalisation: true pairs differ by 2 g, MetaCalibration pairs by 2 step; both are
    # divided by the response R of the scalar-corrected catalogue (taken from the catalogue).
    from bsm_ml.calibrate import shear_response
    R = shear_response(cat[along], b=args.scalar_b, n_boot=0, rng=np.random.default_rng(0)).R
    rng = np.random.default_rng(args.seed)
    w = np.vstack([np.ones(len(fields)), rng.multinomial(len(fields),
                                                          np.full(len(fields), 1 / len(fields)),
                                                          size=args.n_boot)])
    g = abs(float(np.median(np.abs(g_a[along]))))
    rows = []
    for k in keys:
        true = (w @ tables["true"][k].to_numpy()) / (w @ tables["true"]["n"].to_numpy()) / (2 * g) / R
        # Two MetaCalibration pair sets (the +g and the -g exposure) per true pair set.
        mcal = (w @ tables["mcal"][k].to_numpy()) / (w @ tables["mcal"]["n"].to_numpy()) / (
            2 * step) / R
        rows.append({"term": k, "true": true[0], "true_err": true[1:].std(ddof=1),
                     "mcal": mcal[0], "mcal_err": mcal[1:].std(ddof=1),
                     "true-mcal": true[0] - mcal[0],
                     "true-mcal_err": (true - mcal)[1:].std(ddof=1)})
    table = pd.DataFrame(rows)
    with pd.option_context("display.width", 160, "display.float_format", "{:.3g}".format):
        print(f"component {args.component}, {len(fields)} fields, R = {R:.4f}; responses of D "
              f"(/ R), true shear vs MetaCalibration:")
        print(table.to_string(index=False))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python -m training.diagnostics.delta_m_sources "
                       + " ".join(argv if argv is not None else __import__("sys").argv[1:]),
                       "R": R, "n_fields": len(fields), "terms": table.to_dict("records")},
                      fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
