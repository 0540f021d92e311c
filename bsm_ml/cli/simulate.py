"""``bsm-ml simulate CONFIG.yaml -o DIR``: the command-line glue of ``bsm_ml.sim.runner``
(what DIR holds is described there).

    bsm-ml simulate CONFIG.yaml -o DIR [--jobs N] [--backend local|dask] [--scheduler ADDR]
    bsm-ml simulate --default -o DIR          (bsm_ml/configs/default.yaml)
"""

from __future__ import annotations

from pathlib import Path

from bsm_ml.cli.options import add_parallel_arguments, parallel_options
from bsm_ml.sim.runner import default_config_path, run_simulation

__all__ = ["add_arguments", "run"]


def add_arguments(parser) -> None:
    parser.add_argument("config", nargs="?", help="YAML config (see bsm_ml/sim/config.py)")
    parser.add_argument("--default", action="store_true",
                        help="use the built-in default config (a small Euclid-like run)")
    parser.add_argument("-o", "--output", required=True, help="output directory")
    add_parallel_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--survey-products", action="store_true",
                        help="also write survey-style SCI/WHT/MASK/PSF files into DIR/survey/")


def run(args) -> int:
    from bsm_ml.sim.config import SimConfig

    if bool(args.config) == bool(args.default):
        raise ValueError("give either a CONFIG.yaml or --default (not both)")
    path = default_config_path() if args.default else Path(args.config)
    cfg = SimConfig.from_yaml(path)
    done = run_simulation(cfg, args.output, progress=not args.no_progress,
                          survey_products=args.survey_products, **parallel_options(args))
    print(f"{done} exposures in {args.output}")
    return 0
