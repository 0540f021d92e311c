"""What the noise of m is made of, galaxy by galaxy (a diagnostic, not an estimator;
docs/method.md 11.1).

    python -m training.diagnostics.m_noise_budget CAT [--lensed-positions] [--image-size 600]
        [--match-pix 1.0] [--mag-ramp 0] [--snr-ramp 0] [--first-fields N] [--json OUT]

m_a + 1 = (<e>_+ - <e>_-) / (2 g R_a) (``bsm_ml.calibrate.shear_bias``) is linear, to first order, in
per-field sums, so sigma_m^2 = sum over fields of (dm_f - mean)^2 with

    dm_f = T_f / (N_a 2 g R_a) - (M_f,11 + M_f,22) / (2 N_R 2 step R_a),

T_f = sum_+ w e_a - sum_- w e_a over the noshear rows of the field's +g and -g exposures,
M_f,bb = sum_bp w e_b - sum_bm w e_b over the rows of its 1p/1m (2p/2m) catalogues, w the
selection weight (0 or 1 for sharp cuts), e = chi_corr, a the component the field is sheared
along, N_a the selected noshear rows of the + exposures of those fields and N_R the selected
rows per sheared type. The detections of each pair of catalogues (+g/-g, after un-lensing the
positions if the simulation lensed them: ``--lensed-positions``; 1p/1m, 2p/2m of one exposure)
are matched, and each sum splits into

- ``shape``: matched pairs, mean weight times the difference of e (pixel noise, the shear
  itself, the noise-fix difference between 1p and 1m);
- ``cut``: matched pairs whose weights differ without a flag (a galaxy crosses a cut or moves
  along a ramp), (w+ - w-) times the mean e;
- ``flag``: the same where a flag is set in one member only;
- ``unmatched``: selected detections without a partner (blends that split or merge, detections
  that appear in one copy only, or positions that moved beyond ``--match-pix``).

The table gives, for each part (the true and the MetaCalibration terms summed, since the two
shape differences are both 2 g R e plus noise and largely cancel), its own sigma_m, its share
of sigma_m^2 (its variance plus its covariances with the other parts, so the shares sum to 1)
and the sigma_m of its true and of its MetaCalibration term alone.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import pandas as pd

from bsm_ml.calibrate import Selection, bias, selection_weight
from bsm_ml.catalog import read_catalogue
from training.diagnostics.matching import pairs, unlens

PARTS = ("shape", "cut", "flag", "unmatched")


def pair_parts(e_a, w_a, bad_a, e_b, w_b, bad_b, i, j) -> dict:
    """sum(w_a e_a) - sum(w_b e_b) split into PARTS for matched rows (i, j) of a and b."""
    out = dict.fromkeys(PARTS, 0.0)
    dw = w_a[i] - w_b[j]
    out["shape"] = np.sum(0.5 * (w_a[i] + w_b[j]) * (e_a[i] - e_b[j]))
    selection = dw * 0.5 * (e_a[i] + e_b[j])
    flagged = bad_a[i] != bad_b[j]
    out["flag"] = np.sum(selection[flagged])
    out["cut"] = np.sum(selection[~flagged])
    total = np.sum(w_a * e_a) - np.sum(w_b * e_b)
    out["unmatched"] = total - out["shape"] - out["flag"] - out["cut"]
    return out


def budget(cat: pd.DataFrame, selection: Selection, image_size: int, match_pix: float,
           lensed_positions: bool):
    """Per-field dm_f parts (DataFrame, fields x PARTS x {true, mcal}) and the normalisation."""
    cat = cat.reset_index(drop=True)
    w = selection_weight(cat, selection)
    bad = (cat["flags"].to_numpy(np.int64) & ~np.int64(selection.flags)) != 0
    x, y = cat["x"].to_numpy(), cat["y"].to_numpy()
    e = {b: np.nan_to_num(cat[f"chi_corr{b}"].to_numpy(float)) for b in (1, 2)}
    centre = np.full(2, (image_size - 1) / 2.0)
    step = float(cat["mcal_step"].iloc[0])
    rows_of = cat.groupby(["exposure_id", "mcal_type"]).indices
    exposures = cat.drop_duplicates("exposure_id")[["exposure_id", "field_id", "true_g1",
                                                    "true_g2", "rotated", "psf_sign"]]
    per_field, counts = {}, {"N": {1: 0.0, 2: 0.0}, "NR": {1: 0.0, 2: 0.0}}
    g_abs = float(np.nanmax(np.hypot(exposures.true_g1, exposures.true_g2)))
    for (field, _, _), grp in exposures.groupby(["field_id", "rotated", "psf_sign"]):
        a = 1 if abs(grp.true_g1.iloc[0]) > 1e-9 * g_abs else 2
        gp, gm = grp[grp[f"true_g{a}"] > 0], grp[grp[f"true_g{a}"] < 0]
        if len(gp) != 1 or len(gm) != 1:
            continue
        acc = per_field.setdefault(field, {"a": a, **{(k, p): 0.0 for k in ("true", "mcal")
                                                        for p in PARTS}})
        ep, em = gp.iloc[0], gm.iloc[0]
        rp = rows_of.get((ep.exposure_id, "noshear"), np.zeros(0, int))
        rm = rows_of.get((em.exposure_id, "noshear"), np.zeros(0, int))
        (xp, yp), (xm, ym) = (x[rp], y[rp]), (x[rm], y[rm])
        if lensed_positions:
            xp, yp = unlens(xp, yp, ep.true_g1, ep.true_g2, centre)
            xm, ym = unlens(xm, ym, em.true_g1, em.true_g2, centre)
        i, j = pairs(xp, yp, xm, ym, match_pix)
        for p, v in pair_parts(e[a][rp], w[rp], bad[rp], e[a][rm], w[rm], bad[rm], i, j).items():
            acc[("true", p)] += v
        counts["N"][a] += w[rp].sum()
        for exp_row in (ep, em):
            for b in (1, 2):
                r1 = rows_of.get((exp_row.exposure_id, f"{b}p"), np.zeros(0, int))
                r2 = rows_of.get((exp_row.exposure_id, f"{b}m"), np.zeros(0, int))
                i, j = pairs(x[r1], y[r1], x[r2], y[r2], match_pix)
                for p, v in pair_parts(e[b][r1], w[r1], bad[r1], e[b][r2], w[r2], bad[r2],
                                       i, j).items():
                    acc[("mcal", p)] += 0.5 * v      # R = (R11 + R22) / 2
                counts["NR"][a] += 0.5 * 0.5 * (w[r1].sum() + w[r2].sum())
    table = pd.DataFrame.from_dict(per_field, orient="index")
    return table, counts, g_abs, step


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("catalogue")
    ap.add_argument("--lensed-positions", action="store_true",
                    help="the simulation lensed the positions (lens_positions: true)")
    ap.add_argument("--image-size", type=int, default=600, help="square image side, pixels")
    ap.add_argument("--match-pix", type=float, default=1.0)
    ap.add_argument("--mag-ramp", type=float, default=0.0)
    ap.add_argument("--snr-ramp", type=float, default=0.0)
    ap.add_argument("--first-fields", type=int,
                    help="only the first N field ids (sorted), e.g. to compare two runs of the "
                         "same fields while one is still going")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    selection = Selection(mag_ramp=args.mag_ramp, snr_ramp=args.snr_ramp)
    cat = read_catalogue(args.catalogue)
    if args.first_fields:
        keep = np.sort(cat["field_id"].unique())[:args.first_fields]
        cat = cat[cat["field_id"].isin(keep)]
    table, counts, g, step = budget(cat, selection, args.image_size, args.match_pix,
                                       args.lensed_positions)
    ref = bias(cat, selection=selection, n_boot=200, rng=np.random.default_rng(0))
    dm = {}
    for kind in ("true", "mcal"):
        for p in PARTS:
            v = table[(kind, p)].to_numpy(float)
            scale = np.array([1 / (counts["N"][a] * 2 * g * ref.R) if kind == "true"
                              else -1 / (counts["NR"][a] * 2 * step * ref.R)
                              for a in table["a"]])
            # m = (m1 + m2) / 2: each field enters the m of its own component.
            dm[f"{kind}:{p}"] = 0.5 * scale * v
    parts = pd.DataFrame(dm, index=table.index)
    # The true and the MetaCalibration shape differences mostly cancel (both are 2 g R e plus
    # noise), so each part is reported for the sum of its true and MetaCalibration terms.
    combined = pd.DataFrame({p: parts[f"true:{p}"] + parts[f"mcal:{p}"] for p in PARTS})
    dev = combined - combined.mean()
    cov = dev.T @ dev               # sum over fields: the variance of the summed estimate
    total = float(cov.to_numpy().sum())
    alone = ((parts - parts.mean()) ** 2).sum()
    rows = [{"part": p, "sigma_m": float(np.sqrt(cov.loc[p, p])),
             "share": float(cov.loc[p].sum() / total),
             "sigma_m_true": float(np.sqrt(alone[f"true:{p}"])),
             "sigma_m_mcal": float(np.sqrt(alone[f"mcal:{p}"]))} for p in PARTS]
    out = pd.DataFrame(rows)
    print(f"{len(combined)} fields; bootstrap sigma_m = {ref.m_err:.3g} (m = {ref.m:.3g}); "
          f"linearised sigma_m = {np.sqrt(total):.3g}; selection {selection.to_dict()}")
    with pd.option_context("display.width", 120, "display.float_format", "{:.3g}".format):
        print(out.to_string(index=False))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": "python -m training.diagnostics.m_noise_budget "
                       + " ".join(argv if argv is not None else sys.argv[1:]),
                       "n_fields": len(combined), "m": ref.m, "m_err_bootstrap": ref.m_err,
                       "sigma_m_linearised": float(np.sqrt(total)),
                       "parts": out.to_dict("records")}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
