"""``bsm-ml bias CAT``: m and c with errors over fields or spatial patches (docs/method.md 5, 6).

CAT is a catalogue Parquet file or a partitioned Parquet directory (``bsm-ml metadetect``
output), or a reduced table or a directory of them (``bsm_ml.calibrate.reduced``, e.g. an
experiment's ``fields/`` directory): both give identical numbers. The table goes to stdout,
the full result optionally to a JSON file. Estimates and errors that are undefined print as
"undefined (reason)" and are null in the JSON, with the reason under ``reasons``.
Errors: a bootstrap over fields; for a catalogue of one field (observed data) a delete-one
jackknife over about ``--n-patches`` spatial patches, whose size is printed; ``--patch-arcsec``
sets the patch size (catalogues only) and ``--errors`` the estimator (docs/method.md 6.9).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from bsm_ml.atomic import write_text_atomic
from bsm_ml.calibrate.patches import DEFAULT_N_PATCHES, MIN_PATCH_ARCSEC
from bsm_ml.calibrate.reduced import is_reduced, read_reduced
from bsm_ml.calibrate.response import ERROR_METHODS
from bsm_ml.calibrate.shear_bias import bias
from bsm_ml.catalog import read_catalogue
from bsm_ml.cli.options import (
    SELECTION_OPTIONS,
    add_selection_arguments,
    selection_from_args,
)

__all__ = ["add_arguments", "run", "add_common_arguments", "check_common_arguments",
           "write_json", "read_input", "warnings_to_stderr", "resampling_arguments"]


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """CAT, --json, --n-boot, --seed, the error options and the selection options (shared
    with ``boost``)."""
    p.add_argument("catalogue", type=Path, metavar="CAT",
                   help="catalogue (Parquet file or partitioned Parquet directory), or reduced "
                        "table(s) of an experiment (a file or a directory; the selection is "
                        "then the one they were made with)")
    p.add_argument("--json", type=Path, metavar="OUT", help="write the result as JSON to OUT")
    p.add_argument("--n-boot", type=int, default=500,
                   help="bootstrap resamples (default 500; unused by the jackknife)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    p.add_argument("--patch-arcsec", type=float, default=None, metavar="P",
                   help="errors over square patches of P arcsec instead of fields (observed "
                        "data without matched variants; P much larger than a galaxy, "
                        "docs/method.md 12). Default: fields, or for a catalogue of one field "
                        f"about --n-patches patches (at least {MIN_PATCH_ARCSEC:g} arcsec)")
    p.add_argument("--n-patches", type=int, default=DEFAULT_N_PATCHES, metavar="N",
                   help="patches the automatic patch size aims at for one field (default "
                        f"{DEFAULT_N_PATCHES})")
    p.add_argument("--errors", choices=("auto",) + ERROR_METHODS, default="auto",
                   help="error estimator: delete-one jackknife or bootstrap over the units "
                        "(default auto: the jackknife over patches, the bootstrap over fields)")
    add_selection_arguments(p)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--boost", type=float, default=None, metavar="B",
                   help="recompute chi_corr = chi - B P^sm p in all five catalogues (default: "
                        "the stored chi_corr columns, i.e. the b_sm used in MetaDetection)")


def _finite_or_none(obj):
    """NaN/inf -> None (JSON null), recursively, so the output is strict JSON."""
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write_json(path: Path, obj: dict) -> None:
    """Write ``obj`` as strict JSON, atomically (temporary file, then rename)."""
    path = Path(path)
    write_text_atomic(path, json.dumps(_finite_or_none(obj), indent=2, allow_nan=False) + "\n")


def read_input(args):
    """(catalogue DataFrame or CatalogueSums, Selection) of the CAT argument and the selection
    options. For reduced tables the selection options, if any are given, must match the one
    the tables were made with."""
    selection = selection_from_args(args)
    if not is_reduced(args.catalogue):
        return read_catalogue(args.catalogue), selection
    sums = read_reduced(args.catalogue)
    given = args.selection or any(getattr(args, k, None) is not None
                                  for k in SELECTION_OPTIONS)
    if given and selection != sums.selection:
        raise ValueError(f"{args.catalogue}: reduced with the selection "
                         f"{sums.selection.to_dict()}, not {selection.to_dict()}; give no "
                         "selection options or reduce the catalogues again")
    return sums, sums.selection


@contextlib.contextmanager
def warnings_to_stderr():
    """Warnings raised inside (undefined errors, an undetermined b_sm, ...) as one
    "warning: ..." line each on stderr, without Python's source-line decoration."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            for w in caught:
                print(f"warning: {w.message}", file=sys.stderr)


def check_common_arguments(args) -> None:
    """One-line errors for bad values of the options of :func:`add_common_arguments`."""
    if args.n_boot < 2:
        raise ValueError(f"--n-boot must be >= 2, got {args.n_boot}")
    if args.patch_arcsec is not None and not (math.isfinite(args.patch_arcsec)
                                              and args.patch_arcsec > 0):
        raise ValueError(f"--patch-arcsec must be a positive number, got {args.patch_arcsec}")
    if args.n_patches < 2:
        raise ValueError(f"--n-patches must be >= 2, got {args.n_patches}")


def resampling_arguments(args) -> dict:
    """The keyword arguments of ``bias``/``boost`` for the error options (``--patch-arcsec``
    absent: "auto")."""
    return {"patch_arcsec": "auto" if args.patch_arcsec is None else args.patch_arcsec,
            "error_method": args.errors, "n_patches": args.n_patches}


def run(args) -> int:
    check_common_arguments(args)
    data, selection = read_input(args)
    with warnings_to_stderr():
        result = bias(data, b=args.boost, selection=selection, n_boot=args.n_boot,
                      rng=np.random.default_rng(args.seed), source=str(args.catalogue),
                      **resampling_arguments(args))
    print(result.table())
    if args.json:
        write_json(args.json, {"catalogue": str(args.catalogue), "selection":
                               selection.to_dict(), "seed": args.seed, **result.to_dict()})
    return 0
