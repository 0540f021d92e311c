"""``bsm-ml experiment EXPERIMENT [--quick]``: run one experiment and write its table and figure.

EXPERIMENT is a YAML path, or a name with ``--experiments-dir DIR`` (DIR/NAME.yaml). Nothing is
read from or written to fixed places: catalogue parts go to ``--run-dir`` (default
``runs/NAME[_quick]``), reduced per-field tables to ``--fields-dir`` (default
RUN_DIR/reduced/NAME),
tables and figures to ``--out`` (default RUN_DIR/report). ``--resume`` continues from the
reduced tables already in the fields directory (e.g. committed by an earlier run on another
machine), after checking the code version and settings they were made with; ``--allow-mixed``
accepts tables of other versions (docs/formats.md 6).
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import yaml

from bsm_ml.cli.options import add_parallel_arguments
from bsm_ml.report.experiment import analyse, load_experiment, run_experiment, write_results

__all__ = ["add_arguments", "run", "run_single_galaxy_command"]


def add_arguments(p) -> None:
    p.add_argument("name", metavar="EXPERIMENT",
                   help="experiment YAML file, or NAME with --experiments-dir (DIR/NAME.yaml)")
    p.add_argument("--experiments-dir", type=Path, default=None, metavar="DIR",
                   help="where NAME.yaml is looked up (the repository's: training/experiments)")
    p.add_argument("--quick", action="store_true",
                   help="the small size (minutes on 2 cores) instead of the full one")
    add_parallel_arguments(p)
    p.add_argument("--run-dir", type=Path, default=None,
                   help="where the per-field catalogues go (default runs/NAME[_quick])")
    p.add_argument("--fields-dir", type=Path, default=None,
                   help="where the reduced per-field tables go (default RUN_DIR/reduced/NAME)")
    p.add_argument("--out", type=Path, default=None,
                   help="where tables and figures go (default RUN_DIR/report)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the reduced tables in the fields directory, skipping "
                        "their fields (refused if made by another code version or settings)")
    p.add_argument("--allow-mixed", action="store_true",
                   help="with --resume: use reduced tables of another code version or other "
                        "settings anyway (noted in the output)")
    p.add_argument("--no-catalogues", dest="catalogues", action="store_false",
                   help="keep only the reduced tables, not the catalogue parts (no bins then)")


def _command_line(args) -> str:
    return "bsm-ml " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == [
        "experiment"] else f"bsm-ml experiment {args.name}"


def _experiment_path(args) -> Path | None:
    path = Path(args.name)
    if not path.suffix and args.experiments_dir is not None:
        path = args.experiments_dir / f"{args.name}.yaml"
    return path if path.suffix and path.exists() else None


def run(args) -> int:
    if args.allow_mixed and not args.resume:
        raise ValueError("--allow-mixed only applies with --resume")
    # A YAML with `kind: single_galaxy` is the single-galaxy experiment (no sims of fields).
    path = _experiment_path(args)
    if path is not None and (yaml.safe_load(path.read_text()) or {}).get(
            "kind") == "single_galaxy":
        if args.out is None:
            args.out = (args.run_dir or Path("runs") / path.stem) / "report"
        return run_single_galaxy_command(args, path, _command_line(args))
    exp = load_experiment(args.name, args.experiments_dir)
    run_dir = args.run_dir or Path("runs") / (exp.name + ("_quick" if args.quick else ""))
    t0 = time.time()
    result = run_experiment(exp, quick=args.quick, run_dir=run_dir, fields_dir=args.fields_dir,
                            resume=args.resume, allow_mixed=args.allow_mixed,
                            catalogues=args.catalogues, jobs=args.jobs, backend=args.backend,
                            scheduler=args.scheduler)
    cpu = result.recorded_cpu_seconds()  # every field, this call or earlier ones
    table, binned, slopes = analyse(exp, result)
    command = _command_line(args)
    files = write_results(exp, table, binned, args.out or run_dir / "report", quick=args.quick,
                          cpu_s=cpu, command=command, slopes=slopes, notes=result.notes)
    cols = [c for c in ("label", "b_sm", "b_sm_err", "b0_m", "b0_m_err", "b1_m", "b1_m_err",
                        "bsm_m", "bsm_m_err", "b0_c1", "b1_c1", "bsm_c1", "bsm_c1_err", "n")
            if c in table]
    print(table[cols].to_string(index=False, float_format=lambda v: f"{v:.3g}",
                                na_rep="undefined"))
    if table[cols].isna().to_numpy().any():
        print("undefined: too few fields for the estimate or its error (the reasons are in the "
              "warnings above and under 'reasons' in the JSON report)")
    for note in result.notes:
        print(f"note: {note}")
    print(f"CPU time of the fields: {cpu:.0f} s recorded, {result.cpu_s:.0f} s in this call "
          f"({result.resumed} field(s) resumed from reduced tables); wall "
          f"{time.time() - t0:.0f} s")
    for f in files:
        print(f"wrote {f}")
    return 0


def run_single_galaxy_command(args, path, command: str) -> int:
    """``bsm-ml experiment`` for a ``kind: single_galaxy`` YAML at ``path``."""
    from bsm_ml.report.single_galaxy import (
        SingleGalaxyConfig,
        run_single_galaxy,
        summary_table,
        write_single_galaxy,
    )

    cfg = SingleGalaxyConfig.from_dict(yaml.safe_load(Path(path).read_text()) or {}, str(path))
    t0 = time.process_time()
    df = run_single_galaxy(cfg.resolved(args.quick))
    cpu = time.process_time() - t0
    files = write_single_galaxy(cfg, df, args.out, quick=args.quick, cpu_s=cpu, command=command)
    table = summary_table(df, cfg.eps_psf)
    print(table.to_string(index=False, float_format=lambda v: f"{v:.4f}"))
    print(f"CPU time: {cpu:.0f} s")
    for f in files:
        print(f"wrote {f}")
    return 0
