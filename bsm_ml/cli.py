"""The ``bsm-ml`` command: one verb per stage.

Each verb lives in the module of its stage, which defines ``add_arguments(parser)`` and
``run(args) -> int``; they are imported only when that verb is used, so ``bsm-ml --help`` stays
fast and one stage's heavy imports (torch, dask) never slow another's.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: verb -> (module, one-line help). Order is the order of the data flow.
COMMANDS = {
    "demo": ("bsm_ml.report.demo", "small end-to-end demo: m and c for b = 0, 1 and b_sm"),
    "simulate": ("bsm_ml.sim.command", "simulate exposures (FITS) and their truth from a YAML config"),
    "metadetect": ("bsm_ml.metadetect.command",
                   "MetaDetection + KSB catalogues (five mcal types) from exposure FITS files"),
    "train": ("bsm_ml.surrogate.command", "train a b_sm(x) model (trees or network) on a catalogue"),
    "predict": ("bsm_ml.surrogate.command", "apply a b_sm(x) model: per-row b_sm, corrected chi"),
    "evaluate": ("bsm_ml.surrogate.evaluate_command",
                 "b_sm(x) models vs the scalar b_sm on held-out fields: c_psf in bins, Delta m"),
    "compare": ("bsm_ml.surrogate.compare_command", "data-trained vs simulation-trained b_sm(x): Delta b, p-value, c"),
    "boost": ("bsm_ml.calibrate.boost_command", "scalar b_sm and b_sm in bins, c before/after"),
    "bias": ("bsm_ml.calibrate.bias_command", "m and c with errors, from matched variants"),
    "experiment": ("bsm_ml.report.command", "run an experiment: simulate, metadetect, m, c, b_sm"),
    "status": ("bsm_ml.status", "what a simulate, metadetect or experiment run has finished"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bsm-ml",
        description="Data-driven weak-lensing shear calibration with a learned KSB boost b_sm.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv  # the command line as given, for the records a verb writes
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        # Bad input: a clear one-line message naming the file/column/parameter, no traceback.
        print(f"bsm-ml {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
