"""The ``bsm-ml`` command: one verb per stage, all command-line glue in this package.

Each verb is one module here (``bsm_ml.cli.<verb>``) that defines ``add_arguments(parser)`` and
``run(args) -> int`` and calls the stages' public library functions; the stages themselves
parse no arguments and never import this package. A verb's module is imported only when that
verb is used, so ``bsm-ml --help`` stays fast and one stage's heavy imports (torch, dask) never
slow another's.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
import warnings

#: verb -> (module, one-line help). Order is the order of the data flow.
COMMANDS = {
    "demo": ("bsm_ml.cli.demo", "small end-to-end demo: m and c for b = 0, 1 and b_sm"),
    "simulate": ("bsm_ml.cli.simulate", "simulate exposures (FITS) and their truth from a YAML config"),
    "metadetect": ("bsm_ml.cli.metadetect",
                   "MetaDetection + KSB catalogues (five mcal types) from exposure FITS files"),
    "train": ("bsm_ml.cli.train", "train a b_sm(x) model (trees or network) on a catalogue"),
    "predict": ("bsm_ml.cli.predict", "apply a b_sm(x) model: per-row b_sm, corrected chi"),
    "evaluate": ("bsm_ml.cli.evaluate",
                 "b_sm(x) models vs the scalar b_sm on held-out fields: c_psf in bins, Delta m"),
    "compare": ("bsm_ml.cli.compare", "data-trained vs simulation-trained b_sm(x): Delta b, p-value, c"),
    "boost": ("bsm_ml.cli.boost", "scalar b_sm and b_sm in bins, c before/after"),
    "bias": ("bsm_ml.cli.bias", "m and c with errors, from matched variants"),
    "experiment": ("bsm_ml.cli.experiment", "run an experiment: simulate, metadetect, m, c, b_sm"),
    "status": ("bsm_ml.cli.status", "what a simulate, metadetect or experiment run has finished"),
}


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The ``bsm-ml`` parser. Only ``verb``'s module is imported to add its arguments (all of them
    if ``verb`` is None), so ``bsm-ml --help`` and one verb's start-up never import the heavy
    modules of the others."""
    parser = argparse.ArgumentParser(
        prog="bsm-ml",
        description="Data-driven weak-lensing shear calibration with a learned KSB boost b_sm.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if verb is None or verb == name:
            importlib.import_module(module).add_arguments(p)
    return parser


def _verb(argv) -> str:
    """The verb of a command line: its first word that is not an option ("" if none)."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_verb(argv))
    args = parser.parse_args(argv)
    args.argv = argv  # the command line as given, for the records a verb writes
    module = importlib.import_module(args._module)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminated) if in_main_thread else None
    try:
        with warnings.catch_warnings():   # restores the library's showwarning on return
            warnings.showwarning = _show_warning
            return int(module.run(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        # Bad input: a clear one-line message naming the file/column/parameter, no traceback.
        print(f"bsm-ml {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        # Disk full, read-only or unwritable output: the file in question is in the message;
        # the temporary file of the failed write has been removed (bsm_ml.atomic).
        print(f"bsm-ml {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        again = "the same command with --resume" if args.command == "experiment" else \
            "the same command again"
        print(f"\nbsm-ml {args.command}: interrupted; finished units are kept, and {again} "
              f"resumes", file=sys.stderr)
        return 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    # A warning as one "warning: ..." line on stderr: the library file and source line that
    # Python prints with it look like a traceback and mean nothing to a user of the command.
    print(f"warning: {' '.join(str(message).split())}", file=sys.stderr if file is None else file)


def _terminated(signum, frame):
    # SIGTERM (a batch system's kill, ``kill PID``) unwinds like Ctrl-C, so worker processes
    # are stopped and unfinished temporary files removed on the way out.
    raise KeyboardInterrupt

