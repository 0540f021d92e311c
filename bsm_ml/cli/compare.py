"""The ``bsm-ml compare`` verb: the observed catalogue's b_sm(x) against a simulation-trained
model (docs/method.md 8; bsm_ml/validate/comparison.py).

    bsm-ml compare MODEL_DATA MODEL_SIM CAT [-o REPORT_DIR] [--sim-train CAT_SIM | TABLE]
                   [--delta-b D] [--n-bins K] [--alpha A] [--n-boot N]

In every quantile bin of every feature of CAT's selected noshear rows, the data's boost (the
null condition solved on CAT) against MODEL_SIM's (its mean over the same rows, plus its
residual on CAT_SIM in the bin); prints Delta b per bin with its significance, the overall
p-value, the features driving a difference, the minimum detectable Delta b, the additive bias
each model leaves on CAT (CAT needs the five mcal types for it) and the implied difference in
c; ``-o`` writes the Markdown report with its figures. MODEL_DATA (trained on CAT's data)
gives the reference column b_data_model and its additive bias. Errors are clustered by field
of CAT and, with ``--sim-train``, of CAT_SIM: the simulation model's training catalogue, or
its training table (``bsm-ml train --training-table``, shipped beside a model; refused if it
belongs to another model); without it the simulation model's own error is left out and the
report says so. ``--delta-b``: the difference you need to see; the report
warns when CAT cannot.
"""

from __future__ import annotations

from bsm_ml.cli.options import add_selection_arguments, selection_from_args


def add_arguments(parser):
    parser.add_argument("model_data", help="model trained on the observed data (bsm-ml train)")
    parser.add_argument("model_sim", help="model trained on simulations (bsm-ml train)")
    parser.add_argument("catalogue", help="observed catalogue (Parquet) to compare on")
    parser.add_argument("-o", "--output", metavar="REPORT_DIR",
                        help="write compare_report.md, compare_table.csv and the figures here")
    parser.add_argument("--sim-train", metavar="CAT_SIM",
                        help="the simulation model's training catalogue or training table "
                             "(bsm-ml train --training-table): its residual per bin and its "
                             "errors")
    parser.add_argument("--delta-b", type=float, default=None, metavar="D",
                        help="the difference in b you need to detect: warn if CAT cannot")
    parser.add_argument("--n-bins", type=int, default=5,
                        help="quantile bins per feature (default 5)")
    parser.add_argument("--alpha", type=float, default=0.01,
                        help="family-wise level of the verdict and features_driving "
                             "(default 0.01)")
    parser.add_argument("--n-boot", type=int, default=200,
                        help="field resamples for the additive-bias errors (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    add_selection_arguments(parser)


def run(args) -> int:
    from bsm_ml.catalog import read_catalogue
    from bsm_ml.report.validate import write_compare_report
    from bsm_ml.surrogate import load
    from bsm_ml.surrogate.training_table import is_training_table, read_training_table
    from bsm_ml.validate.comparison import compare_models

    selection = selection_from_args(args)
    model_d, model_s = load(args.model_data), load(args.model_sim)
    cat = read_catalogue(args.catalogue)
    if args.sim_train is None:
        sim = None
    elif is_training_table(args.sim_train):
        sim = read_training_table(args.sim_train)
    else:
        sim = read_catalogue(args.sim_train)
    report = compare_models(model_d, model_s, cat, sim_catalogue=sim, seed=args.seed,
                            n_bins=args.n_bins, selection=selection, alpha=args.alpha,
                            delta_b=args.delta_b, n_boot=args.n_boot)
    print(report.summary())
    cols = ["feature", "bin", "mean", "n", "b_data", "b_data_err", "b_sim", "b_sim_err",
            "delta", "delta_err", "significance", "p_adj", "mde"]
    # The "all" row has no bin edges or feature mean: printed as undefined, never NaN.
    print(report.table[cols].to_string(index=False, na_rep="undefined",
                                       float_format=lambda v: f"{v:.4g}"))
    if args.output:
        print(f"report -> {write_compare_report(report, args.output)}")
    return 0
