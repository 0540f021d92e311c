"""``bsm-ml bias CAT``: m and c with bootstrap errors over fields (docs/method.md 5, 6).

CAT is a catalogue Parquet file or a partitioned Parquet directory (``bsm-ml metadetect``
output). The table goes to stdout, the full result optionally to a JSON file.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from bsm_ml.atomic import write_text_atomic
from bsm_ml.calibrate.bias import bias
from bsm_ml.calibrate.selection import add_selection_arguments, selection_from_args
from bsm_ml.catalog import read_catalogue

__all__ = ["add_arguments", "run", "add_common_arguments", "write_json"]


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """CAT, --json, --n-boot, --seed and the selection options (shared with ``boost``)."""
    p.add_argument("catalogue", type=Path, metavar="CAT",
                   help="catalogue: Parquet file or partitioned Parquet directory")
    p.add_argument("--json", type=Path, metavar="OUT", help="write the result as JSON to OUT")
    p.add_argument("--n-boot", type=int, default=500,
                   help="bootstrap resamples of fields (default 500)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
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


def run(args) -> int:
    if args.n_boot < 2:
        raise ValueError(f"--n-boot must be >= 2, got {args.n_boot}")
    selection = selection_from_args(args)
    cat = read_catalogue(args.catalogue)
    result = bias(cat, b=args.boost, selection=selection, n_boot=args.n_boot,
                  rng=np.random.default_rng(args.seed), source=str(args.catalogue))
    print(result.table())
    if args.json:
        write_json(args.json, {"catalogue": str(args.catalogue), "selection":
                               selection.to_dict(), "seed": args.seed, **result.to_dict()})
    return 0
