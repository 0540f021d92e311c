"""The ``bsm-ml train`` verb (docs/method.md 8); ``bsm-ml predict`` is in ``bsm_ml.cli.predict``.

    bsm-ml train CAT [CAT ...] --model gbt|nn [--mode data|simulation] [--truth psf-sign]
                 -o MODEL
    bsm-ml predict MODEL CAT -o CAT2

``train`` fits b_sm(x) on the noshear rows of the catalogues passing the science selection
(``--truth psf-sign``: simulations only, with the per-galaxy PSF truth of each catalogue's
PSF-sign variants, bsm_ml.surrogate.truth), saves the model and prints the training metrics: scalar b_sm and the residual additive bias in quantile
bins of each feature (chi^2 of the scalar and of the model). ``predict`` applies a model to
every row of CAT (all five mcal types) and writes CAT2 with ``b_sm_pred``, ``b_sm`` set to it,
and ``chi_corr1``, ``chi_corr2`` recomputed as ``chi_a - b_sm psm_aa p_a`` (section 3).
"""

from __future__ import annotations

import time
from pathlib import Path

from bsm_ml.atomic import write_text_atomic
from bsm_ml.cli.options import add_selection_arguments, selection_from_args


def add_arguments(parser):
    parser.add_argument("catalogue", nargs="+",
                        help="catalogue(s) (Parquet file or directory of parts) to train on")
    parser.add_argument("--model", choices=("gbt", "nn"), required=True,
                        help="gradient-boosted trees or neural network")
    parser.add_argument("--mode", choices=("data", "simulation"), default="data",
                        help="data: no truth, chi_par features refused (default); simulation: "
                             "may use chi_par and the truth columns chi_round1, chi_round2")
    parser.add_argument("--truth", choices=("none", "psf-sign"), default="none",
                        help="psf-sign: per-galaxy truth chi_round from the PSF-sign variants "
                             "of each catalogue (simulations; needs --mode simulation)")
    parser.add_argument("--features", default=None,
                        help="comma-separated feature names (default: the mode's default)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="an estimator parameter (GBTBoost / NNBoost), e.g. "
                             "min_samples_leaf=200 for a small catalogue; repeatable")
    parser.add_argument("-o", "--output", required=True, help="model file to write")
    parser.add_argument("--training-table", metavar="FILE",
                        help="also write the rows the fit used (features, target, weight, "
                             "field; Parquet, docs/formats.md 3.1): what `bsm-ml compare "
                             "--sim-train FILE` needs for this model's own errors")
    parser.add_argument("--card", action="store_true",
                        help="also write the model card OUTPUT.md (command, training data, "
                             "features, parameters, metrics; add the limits by hand)")
    add_selection_arguments(parser)


def model_card(model, args, cat, cpu_s: float, table=None) -> str:
    """The Markdown model card of a freshly trained model (what `--card` writes); ``table``:
    (path, rows, bytes) of its training table, if written."""
    from bsm_ml.surrogate.features import FEATURE_SCHEMA
    fields = cat["field_id"].nunique() if "field_id" in cat else "?"
    setups = sorted(map(str, cat["setup"].unique())) if "setup" in cat else ["?"]
    params = {k: v for k, v in model.get_params().items() if k not in ("mode", "features")}
    lines = [f"# Model card: {Path(args.output).name}", "",
             f"- kind: {model.kind}; mode: {model.mode}; simulation truth: "
             f"{bool(model.metrics_.get('simulation_truth'))} (`--truth {args.truth}`)",
             f"- command: `bsm-ml {' '.join(args.argv)}`",
             f"- training CPU time: {cpu_s:.0f} s",
             f"- training catalogue(s): {', '.join(map(str, args.catalogue))}: {fields} fields, "
             f"set-up(s) {', '.join(setups)}, {model.metrics_['n_train']} noshear rows used "
             f"({model.metrics_['n_dropped']} dropped)",
             f"- feature schema: {FEATURE_SCHEMA['name']} v{FEATURE_SCHEMA['version']}; "
             f"features: {', '.join(model.features_)}",
             f"- parameters: {params}",
             f"- data hash (sha256 of the training arrays): `{model.data_hash_}`",
             f"- content hash of the model file: `{model.content_sha256_}`",
             *([f"- training table: `{Path(table[0]).name}` ({table[1]} rows, {table[2]:,} "
                f"bytes; `bsm-ml compare --sim-train {Path(table[0]).name}`)"] if table else []),
             "", "## Training metrics", "", "```", format_metrics(model.metrics_), "```", ""]
    if model.mode == "simulation":
        lines.append("Simulation mode: the model may use chi_par and was trained against the "
                     "per-galaxy truth; apply it only to data like its training simulations.")
    else:
        lines.append("Data mode: no truth, no chi_par feature (docs/method.md 8).")
    lines.append("")
    return "\n".join(lines)


def parse_params(items, model_class) -> dict:
    """['min_samples_leaf=200', ...] -> {'min_samples_leaf': 200}; values parsed as YAML
    scalars (numbers, booleans, lists). Unknown names raise ValueError naming them."""
    import yaml

    known = set(model_class().get_params()) - {"mode", "features", "random_state"}
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in known:
            raise ValueError(f"--param {item!r}: expected NAME=VALUE with NAME one of "
                             f"{sorted(known)}")
        out[name] = yaml.safe_load(value)
    return out


def format_metrics(metrics) -> str:
    """The training metrics as a small text table."""
    lines = [f"rows used {metrics['n_train']} (dropped {metrics['n_dropped']}: s <= 0 or "
             "non-finite)" + (f" of {metrics['n_selected']} the selection kept"
                              if "n_selected" in metrics else "")]
    stop = metrics.get("early_stopping")
    if stop:
        lines.append(f"early stopping: {stop.get('run', '?')} of {stop['budget']} {stop['unit']} "
                     f"run, the best {stop['stopped_at']} kept (held-out split: "
                     f"{metrics['n_validation']} rows, by {metrics['validation_split']})"
                     + ("; nothing beat the scalar b_sm: the model IS the scalar"
                        if metrics.get("scalar_fallback") else ""))
    lines += [f"scalar b_sm = {metrics['b_sm_scalar']:.4f}; model b: mean "
              f"{metrics['b_mean']:.4f}, rms {metrics['b_std']:.4f}",
              "residual additive bias in quantile bins (training rows):",
              f"  {'feature':16s} {'bins':>4s} {'chi2 scalar':>12s} {'chi2 model':>11s} "
              f"{'max|c| scalar':>14s} {'max|c| model':>13s}"]
    for name, m in metrics["bins"].items():
        lines.append(f"  {name:16s} {m['ndof']:4d} {m['chi2_scalar']:12.1f} "
                     f"{m['chi2_model']:11.1f} {m['max_abs_c_scalar']:14.2e} "
                     f"{m['max_abs_c_model']:13.2e}")
    return "\n".join(lines)


def run(args) -> int:
    import pandas as pd

    from bsm_ml.catalog import read_catalogue
    from bsm_ml.surrogate import save

    if args.truth == "psf-sign" and args.mode != "simulation":
        raise ValueError("--truth psf-sign is simulation truth: use it with --mode simulation")
    cats = [read_catalogue(path) for path in args.catalogue]
    if args.truth == "psf-sign":
        from bsm_ml.surrogate.truth import psf_sign_truth
        cats = [psf_sign_truth(c) for c in cats]
    cat = pd.concat(cats, ignore_index=True) if len(cats) > 1 else cats[0]
    features = None if args.features is None else \
        [f.strip() for f in args.features.split(",") if f.strip()]
    if args.model == "gbt":
        from bsm_ml.surrogate.gbt import GBTBoost as Model
    else:
        from bsm_ml.surrogate.nn import NNBoost as Model
    from bsm_ml.calibrate import select

    selection = selection_from_args(args)
    noshear = (cat["mcal_type"] == "noshear").to_numpy()
    if not (select(cat, selection) & noshear).any():
        # Said here, naming the input: the estimator's own message names neither.
        raise ValueError(f"{', '.join(map(str, args.catalogue))}: the selection "
                         f"{selection.to_dict()} keeps no 'noshear' row (of "
                         f"{int(noshear.sum())}): nothing to train on")
    t0 = time.process_time()
    model = Model(mode=args.mode, features=features, random_state=args.seed,
                  **parse_params(args.param, Model)).fit_catalogue(cat, selection=selection)
    cpu_s = time.process_time() - t0
    save(model, args.output)
    print(f"{args.model} model ({args.mode} mode, features {list(model.features_)}) "
          f"-> {args.output} ({cpu_s:.0f} CPU-s)")
    print(format_metrics(model.metrics_))
    table = None
    if args.training_table:
        from bsm_ml.surrogate.training_table import write_training_table
        n = write_training_table(args.training_table, model, cat, selection_from_args(args))
        table = (args.training_table, n, Path(args.training_table).stat().st_size)
        print(f"training table -> {table[0]} ({n} rows, {table[2]} bytes)")
    if args.card:
        card = Path(str(args.output) + ".md")
        write_text_atomic(card, model_card(model, args, cat, cpu_s, table))
        print(f"model card -> {card}")
    return 0
