"""The ``bsm-ml compare`` verb: a data-trained against a simulation-trained b_sm(x) model on
the observed catalogue (docs/method.md 8; bsm_ml/validate/compare.py).

    bsm-ml compare MODEL_DATA MODEL_SIM CAT [-o REPORT_DIR]
                   [--data-train CAT_DATA --sim-train CAT_SIM] [--n-boot N] [--n-bins K]

Both saved models are evaluated on CAT's selected noshear rows; prints Delta b(x) per
quantile bin of every feature with its significance, the overall p-value, the features
driving a difference, the additive bias each model leaves on CAT (CAT needs the five mcal
types for it) and the implied difference in c; ``-o`` writes the Markdown report with its
figures. Errors: with the training catalogues (``--data-train`` and ``--sim-train``) each
model is refitted on bootstrap resamples of its own; without them only the evaluation rows
are resampled (the catalogue's own sampling noise: the report says the errors are lower
bounds).
"""

from __future__ import annotations

from ..calibrate.selection import add_selection_arguments, selection_from_args


def add_arguments(parser):
    parser.add_argument("model_data", help="model trained on observed data (bsm-ml train)")
    parser.add_argument("model_sim", help="model trained on simulations (bsm-ml train)")
    parser.add_argument("catalogue", help="observed catalogue (Parquet) to compare on")
    parser.add_argument("-o", "--output", metavar="REPORT_DIR",
                        help="write compare_report.md, compare_table.csv and the figures here")
    parser.add_argument("--data-train", metavar="CAT_DATA",
                        help="the data model's training catalogue (refit bootstrap errors)")
    parser.add_argument("--sim-train", metavar="CAT_SIM",
                        help="the simulation model's training catalogue (refit bootstrap "
                             "errors)")
    parser.add_argument("--n-boot", type=int, default=20,
                        help="bootstrap replicates (refits of each model; default 20)")
    parser.add_argument("--n-bins", type=int, default=5,
                        help="quantile bins per feature (default 5)")
    parser.add_argument("--alpha", type=float, default=0.01,
                        help="family-wise level of the verdict and features_driving "
                             "(default 0.01)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    add_selection_arguments(parser)


def run(args) -> int:
    from ..catalog import read_catalogue
    from ..report.validate import write_compare_report
    from ..surrogate import load
    from .compare import TrainingSet, compare_models

    if (args.data_train is None) != (args.sim_train is None):
        raise ValueError("compare: give both --data-train and --sim-train (refit errors) or "
                         "neither (evaluation-row errors)")
    selection = selection_from_args(args)
    model_d, model_s = load(args.model_data), load(args.model_sim)
    cat = read_catalogue(args.catalogue)
    train = None
    if args.data_train is not None:
        # the data side ignores truth columns; the simulation side uses them as `train` did
        train = (TrainingSet.from_catalogue(read_catalogue(args.data_train), model_d.features_,
                                            selection=selection, as_data=True,
                                            source=args.data_train),
                 TrainingSet.from_catalogue(read_catalogue(args.sim_train), model_s.features_,
                                            selection=selection, as_data=False,
                                            source=args.sim_train))
    report = compare_models(model_d, model_s, cat, train=train, n_boot=args.n_boot,
                            seed=args.seed, n_bins=args.n_bins, selection=selection,
                            alpha=args.alpha)
    print(report.summary())
    cols = ["feature", "bin", "mean", "n", "b_data", "b_data_err", "b_sim", "b_sim_err",
            "delta", "delta_err", "significance", "p_adj"]
    print(report.table[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    if args.output:
        print(f"report -> {write_compare_report(report, args.output)}")
    return 0
