"""Residual additive bias with a fixed baseline b_sm against the shape-measurement allocation.

    python -m bsm_ml.cli.allocation docs/figures/noise_factor/noise_factor.json ... > table.md

The command-line glue of ``bsm_ml.report.allocation``.
"""

from __future__ import annotations

import argparse
import json

from bsm_ml.report.allocation import allocation_rows, markdown

__all__ = ["main"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("json", nargs="+", help="experiment result JSON files")
    args = ap.parse_args(argv)
    rows = []
    for path in args.json:
        with open(path) as fh:
            rows += allocation_rows(json.load(fh))
    print(markdown(rows))


if __name__ == "__main__":
    main()
