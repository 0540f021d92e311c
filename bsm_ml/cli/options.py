"""Options shared by several verbs: the science selection and the parallel back-end."""

from __future__ import annotations

import dataclasses

from bsm_ml.calibrate.selection import STAR_CUTS, Selection
from bsm_ml.parallel import BACKENDS

__all__ = ["add_selection_arguments", "selection_from_args", "SELECTION_OPTIONS",
           "add_parallel_arguments", "parallel_options"]


#: The Selection fields that ``add_selection_arguments`` sets from options (argparse names).
SELECTION_OPTIONS = ("mag_min", "mag_max", "snr_min", "flags", "mag_column", "snr_column",
                     "mag_ramp", "snr_ramp", "reject_stars", "star_cut", "star_t_ratio_max",
                     "star_n_sigma", "star_size_floor")


def add_selection_arguments(parser) -> None:
    """Add the selection options to an argparse parser (shared by the calibrate verbs)."""
    d = Selection()
    g = parser.add_argument_group("selection (docs/method.md section 5)")
    g.add_argument("--selection", metavar="YAML",
                   help="YAML file with selection parameters (overridden by the options below)")
    g.add_argument("--mag-min", type=float, help=f"lower magnitude cut (default {d.mag_min})")
    g.add_argument("--mag-max", type=float, help=f"upper magnitude cut (default {d.mag_max})")
    g.add_argument("--snr-min", type=float, help=f"S/N cut (default {d.snr_min})")
    g.add_argument("--flags", type=int, help="tolerated flag bits (default 0: no flags)")
    g.add_argument("--mag-column", help=f"magnitude column of the cut (default {d.mag_column})")
    g.add_argument("--snr-column", help=f"S/N column of the cut (default {d.snr_column})")
    g.add_argument("--mag-ramp", type=float,
                   help="full width (mag) of linear ramps replacing the magnitude cuts "
                        "(default 0: sharp)")
    g.add_argument("--snr-ramp", type=float,
                   help="full width in ln(S/N) of a linear ramp replacing the S/N cut "
                        "(default 0: sharp)")
    g.add_argument("--reject-stars", action="store_true", default=None,
                   help="reject point sources (stars) by --star-cut (default off)")
    g.add_argument("--star-cut", choices=STAR_CUTS,
                   help="t_ratio: T_ratio = T_pix2 / psf_T_pix2 < --star-t-ratio-max; "
                        "size_sigma: T_ratio < 1 + --star-size-floor + --star-n-sigma "
                        "sigma(T_ratio), the size in units of its noise error (docs/method.md 5.8; "
                        f"default {d.star_cut})")
    g.add_argument("--star-t-ratio-max", type=float,
                   help=f"size cut of --star-cut t_ratio (default {d.star_t_ratio_max})")
    g.add_argument("--star-n-sigma", type=float,
                   help=f"threshold in sigma of --star-cut size_sigma (default {d.star_n_sigma})")
    g.add_argument("--star-size-floor", type=float,
                   help=f"floor of --star-cut size_sigma (default {d.star_size_floor})")


def selection_from_args(args) -> Selection:
    """The Selection given by the options of ``add_selection_arguments``."""
    sel = Selection.from_yaml(args.selection) if args.selection else Selection()
    overrides = {k: getattr(args, k) for k in SELECTION_OPTIONS if getattr(args, k) is not None}
    return dataclasses.replace(sel, **overrides)


def add_parallel_arguments(parser) -> None:
    """Add ``--jobs``, ``--backend`` and ``--scheduler`` (the arguments of ``map_units``) to an
    argparse parser, in their own group; ``parallel_options(args)`` reads them back."""
    g = parser.add_argument_group("parallel execution")
    g.add_argument("--jobs", type=int, default=1,
                   help="worker processes: the local pool, or the LocalCluster of --scheduler "
                        "local-dask (default 1: run in this process)")
    g.add_argument("--backend", choices=BACKENDS, default="local",
                   help="local processes (default) or Dask distributed")
    g.add_argument("--scheduler", default=None,
                   help="Dask scheduler address tcp://host:port (its workers do the work; "
                        "--jobs is ignored), or local-dask; implies --backend dask")


def parallel_options(args) -> dict:
    """The ``map_units`` keyword arguments from options added by ``add_parallel_arguments``."""
    return {"jobs": args.jobs, "backend": args.backend, "scheduler": args.scheduler}
