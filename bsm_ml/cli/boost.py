"""``bsm-ml boost CAT``: the scalar b_sm, b_sm in bins, c before and after (docs/method.md 7).

Prints b_sm and the additive bias at b = 0, 1, b_sm; ``--json OUT`` writes the result (with
the bins); ``--bins COLUMN:N`` (repeatable) adds N quantile bins of COLUMN, written as one CSV
(``--bins-csv``, default OUT with suffix ``_bins.csv``). CAT may also be reduced tables (see
``bsm-ml bias``; identical numbers, no ``--bins``). Undefined values print as "undefined
(reason)" (null in the JSON, reason under ``reasons``); an undetermined b_sm and c at b_sm
that is zero by construction are marked, with a warning; bins with a response below
``bsm_ml.calibrate.boost_factor.RESPONSE_FLOOR`` or an undetermined b_sm have ``reliable`` False and
the reason in ``unreliable_reason`` (CSV and JSON).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from bsm_ml.atomic import atomic_path
from bsm_ml.calibrate.boost_factor import boost, boost_in_bins
from bsm_ml.catalog import require_columns
from bsm_ml.cli.bias import (
    add_common_arguments,
    check_common_arguments,
    read_input,
    resampling_arguments,
    warnings_to_stderr,
    write_json,
)

__all__ = ["add_arguments", "run", "parse_bins"]


def parse_bins(text: str) -> tuple[str, int]:
    """``"COLUMN:N"`` -> (column, N)."""
    column, sep, n = text.rpartition(":")
    if not sep or not column or not n.isdigit() or int(n) < 1:
        raise argparse.ArgumentTypeError(f"--bins expects COLUMN:N with N >= 1, got {text!r}")
    return column, int(n)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--bins", type=parse_bins, action="append", default=[],
                   metavar="COLUMN:N", help="N quantile bins of COLUMN, e.g. mag_w:8 "
                   "r_half_arcsec:8 (repeatable)")
    p.add_argument("--bins-csv", type=Path, default=None,
                   help="CSV of the bins (default: the --json path with suffix _bins.csv)")


def run(args) -> int:
    check_common_arguments(args)
    cat, selection = read_input(args)
    source = str(args.catalogue)
    if args.bins and not isinstance(cat, pd.DataFrame):
        raise ValueError(f"{source}: --bins needs the catalogue (quantile bins of its rows); "
                         "reduced tables hold sums only")
    if args.bins:
        require_columns(cat, [column for column, _ in args.bins], source)
    rng = np.random.default_rng(args.seed)
    with warnings_to_stderr():
        result = boost(cat, selection=selection, n_boot=args.n_boot, rng=rng, source=source,
                       **resampling_arguments(args))
        print(result.table())
        tables = [boost_in_bins(cat, column, n, selection=selection, n_boot=args.n_boot, rng=rng,
                                source=source, **resampling_arguments(args))
                  for column, n in args.bins]
    # With PSF-sign variants b_sm moves only the PSF-induced part c_psf: show that one.
    c = "c_psf" if result.method == "psf_difference" else "c"
    for t in tables:
        print(f"\nb_sm in bins of {t['column'].iloc[0]}:")
        print(t[["bin", "lo", "hi", "n", "b_sm", "b_sm_err", f"{c}1_b1", f"{c}1_bsm",
                 f"{c}2_b1", f"{c}2_bsm", "R11_b1", "R22_b1", "reliable"]].to_string(
                     index=False, float_format=lambda v: f"{v:.4g}"))
        for row in t[~t["reliable"]].itertuples():
            print(f"  bin {row.bin} unreliable: {row.unreliable_reason}")
    bins = pd.concat(tables, ignore_index=True) if tables else None
    csv = args.bins_csv or (args.json.with_name(args.json.stem + "_bins.csv")
                            if args.json and bins is not None else None)
    if bins is not None and csv is not None:
        with atomic_path(csv) as tmp:
            bins.to_csv(tmp, index=False)
    if args.json:
        out = {"catalogue": source, "selection": selection.to_dict(), "seed": args.seed,
               **result.to_dict()}
        if bins is not None:
            out["bins"] = bins.to_dict(orient="records")
            out["bins_csv"] = str(csv)
        write_json(args.json, out)
    return 0
