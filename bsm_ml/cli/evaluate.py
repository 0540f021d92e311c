"""The ``bsm-ml evaluate`` verb: b_sm(x) models against the scalar b_sm on held-out simulated
fields (bsm_ml/validate/evaluate.py).

    bsm-ml evaluate CAT MODEL [MODEL ...] [--scalar-b B] [--bins mag_w:5,T_pix2:5,...] [--truth]
                    [-o OUT_DIR] [--n-boot N]

CAT needs the five mcal types and matched shear-sign and PSF-sign variants (e.g. the
``surrogate_holdout`` experiment's catalogue). Each model predicts b for every row; the scalar
(default: the first model's training b_sm_scalar) is the reference of the changes. Prints m, c
and c_psf per boost, c_par along the PSF, with the paired changes against the scalar, and chi^2
of c_par over the bins of each column, and where each model's Delta m comes from
(evaluate.correction_response); ``--truth`` adds the per-galaxy residual with the PSF-sign
truth (evaluate.truth_residuals). ``-o`` writes evaluate_overall.csv, evaluate_bins.csv,
evaluate_response.csv, evaluate.json and evaluate.png (with --truth also
evaluate_truth_bins.csv, evaluate_truth.png).
"""

from __future__ import annotations

import json
from pathlib import Path

from bsm_ml.atomic import write_csv_atomic, write_text_atomic
from bsm_ml.cli.options import add_selection_arguments, selection_from_args

DEFAULT_BINS = "mag_w:5,T_pix2:5,noise_sigma:4,psf_chi_abs:4"


def add_arguments(parser):
    parser.add_argument("catalogue", help="held-out catalogue (Parquet file or directory)")
    parser.add_argument("models", nargs="+", help="model files written by `bsm-ml train`")
    parser.add_argument("--scalar-b", type=float, default=None,
                        help="the scalar b_sm to compare with (default: the first model's "
                             "training b_sm_scalar)")
    parser.add_argument("--bins", default=DEFAULT_BINS,
                        help=f"column:n_bins,... quantile bins (default {DEFAULT_BINS})")
    parser.add_argument("--n-boot", type=int, default=200,
                        help="bootstrap resamples of fields (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--truth", action="store_true",
                        help="also the per-galaxy residual with the PSF-sign truth (simulations)")
    parser.add_argument("-o", "--output", metavar="OUT_DIR", help="write tables and figure here")
    add_selection_arguments(parser)


def parse_bins(text: str) -> dict:
    """'mag_w:5,snr_w:4' -> {'mag_w': 5, 'snr_w': 4}."""
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        column, _, n = item.partition(":")
        try:
            out[column] = int(n)
        except ValueError:
            raise ValueError(f"--bins: {item!r} is not COLUMN:N_BINS") from None
    return out


def undefined_note(table, reasons: dict) -> str | None:
    """'undefined: m, m_err, ... (why); ...' for the columns of ``table`` holding NaN, which
    print as "undefined": the reason of an estimate (``reasons``, e.g. no shear-sign variants
    for m) also explains its error, its change (d_) and, for a component a, the response
    columns of a (T1, M1, dm1_pred, ...); None if nothing is undefined."""
    import re

    by_reason = {}
    for column in table.columns:
        if not table[column].isna().any():
            continue
        base = column.removeprefix("d_").removesuffix("_err")
        digit = re.search(r"[12]", base)
        why = reasons.get(base) or (reasons.get(f"m{digit.group()}") if digit else None)
        by_reason.setdefault(why or "not finite", []).append(column)
    if not by_reason:
        return None
    return "undefined: " + "; ".join(f"{', '.join(cols)} ({why})"
                                     for why, cols in by_reason.items())


def run(args) -> int:
    import numpy as np
    import pandas as pd

    from bsm_ml.catalog import read_catalogue
    from bsm_ml.report.validate import plot_evaluation, plot_truth
    from bsm_ml.surrogate import load
    from bsm_ml.validate.evaluate import correction_response, evaluate_boosts, truth_residuals

    models = {Path(p).stem: load(p) for p in args.models}
    scalar = (args.scalar_b if args.scalar_b is not None
              else float(next(iter(models.values())).metrics_["b_sm_scalar"]))
    cat = read_catalogue(args.catalogue)
    b_rows = {f"scalar {scalar:.4f}": scalar}
    b_rows.update({name: m.predict(cat) for name, m in models.items()})
    overall, binned = evaluate_boosts(cat, b_rows, bins=parse_bins(args.bins),
                                      selection=selection_from_args(args), n_boot=args.n_boot,
                                      seed=args.seed, source=args.catalogue)
    # Where Delta m comes from (needs +-g variants; the first boost is the reference).
    response = correction_response(cat, b_rows, selection=selection_from_args(args),
                                   n_boot=args.n_boot, seed=args.seed, source=args.catalogue)
    truth = None
    if args.truth:
        R = float(overall["R"].iloc[0])  # the response barely depends on b
        boosts = {f"scalar {scalar:.4f}": scalar, **models}
        truth = truth_residuals(cat, boosts, bins=parse_bins(args.bins), response=R,
                                selection=selection_from_args(args), source=args.catalogue,
                                rng=np.random.default_rng(args.seed))
    reasons = overall.attrs.get("reasons", {})

    def show(table, **kwargs):
        # An undefined statistic prints as "undefined", with its reason below, never as NaN.
        print(table.to_string(na_rep="undefined", **kwargs))
        note = undefined_note(table, reasons)
        if note:
            print(note)

    with pd.option_context("display.width", 160, "display.float_format", "{:.3g}".format):
        show(overall[["b", "m", "m_err", "d_m", "d_m_err", "c_psf1", "c_psf1_err", "c_psf2",
                      "c_psf2_err", "c_par", "c_par_err", "d_c_par", "d_c_par_err",
                      "c_perp", "c_perp_err"]], index=False)
        print("\nshear response of each model's change D to the correction (/ R), true (T) and "
              "MetaCalibration's (M, Mbar = mean of the components); dm_pred = Mbar - T:")
        show(response, index=False)
        chi = binned.groupby(["column", "b"], sort=False)[["chi2", "dof", "p_chi2"]].first()
        print("\nc_par over the bins of each column (chi2 = sum (c_par / err)^2):")
        show(chi)
        if truth is not None:
            print("\nper-galaxy residual with the PSF-sign truth, c_truth = <t - b s> / R:")
            print(truth[0].to_string(index=False))
            print("chi2 = sum (c_truth / err)^2 over the bins; p from the chi^2 distribution, "
                  "p_flip from sign flips of whole fields (calibrated for few fields per bin):")
            print(truth[1].groupby(["column", "b"], sort=False)[["chi2", "ndof", "p", "p_flip"]]
                  .first().to_string())
    if args.output:
        out = Path(args.output)
        out.mkdir(parents=True, exist_ok=True)
        write_csv_atomic(out / "evaluate_overall.csv", overall, index=False)
        write_csv_atomic(out / "evaluate_bins.csv", binned, index=False)
        write_csv_atomic(out / "evaluate_response.csv", response, index=False)
        meta = {"catalogue": str(args.catalogue), "models": list(map(str, args.models)),
                "scalar_b": scalar, "n_boot": args.n_boot,
                "command": "bsm-ml " + " ".join(args.argv),
                "overall": json.loads(overall.to_json(orient="records")),
                "bins": json.loads(binned.to_json(orient="records")),
                "correction_response": json.loads(response.to_json(orient="records"))}
        if truth is not None:
            write_csv_atomic(out / "evaluate_truth_bins.csv", truth[1], index=False)
            plot_truth(truth[1], out / "evaluate_truth.png")
            meta["truth_overall"] = json.loads(truth[0].to_json(orient="records"))
            meta["truth_bins"] = json.loads(truth[1].to_json(orient="records"))
        write_text_atomic(out / "evaluate.json", json.dumps(meta, indent=1))
        plot_evaluation(binned, overall, out / "evaluate.png")
        print(f"wrote {out}/evaluate_overall.csv, evaluate_bins.csv, evaluate.json, evaluate.png")
    return 0
