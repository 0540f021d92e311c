"""``bsm-ml status DIR``: what a simulate, metadetect or experiment run has finished
(``bsm_ml.status``)."""

from __future__ import annotations

import sys
from pathlib import Path

from bsm_ml.status import status

__all__ = ["add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("directory", type=Path,
                   help="a simulate output, metadetect catalogue or experiment run directory")
    p.add_argument("--inputs", nargs="+", type=Path, default=None,
                   help="metadetect: the exposure files/directories or the --manifest of the "
                        "run, to count the exposures remaining")
    p.add_argument("--check-inputs", action="store_true",
                   help="metadetect, with --inputs: hash the finished exposures' input files "
                        "and list those that changed since their part was written")
    p.add_argument("--experiment", default=None,
                   help="experiment: YAML of the run (default: the experiment.yaml in the "
                        "directory)")
    p.add_argument("--quick", action="store_true", help="experiment: the --quick size")
    p.add_argument("--fields-dir", type=Path, default=None,
                   help="experiment: the reduced tables' directory of the run, if not the "
                        "default RUN_DIR/reduced/NAME")


def run(args) -> int:
    prog = status(args.directory, inputs=args.inputs, experiment=args.experiment,
                  quick=args.quick, fields_dir=args.fields_dir,
                  check_inputs=args.check_inputs)
    print("\n".join(prog.lines()), file=sys.stdout)
    return 0
