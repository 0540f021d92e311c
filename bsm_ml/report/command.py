"""``bsm-ml experiment NAME [--quick]``: run one experiment and write its table and figure."""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import yaml

from bsm_ml.parallel import add_parallel_arguments
from bsm_ml.report.experiment import (
    EXPERIMENT_DIR,
    analyse,
    load_experiment,
    recorded_cpu_seconds,
    run_experiment,
    write_results,
)

__all__ = ["add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("name", help="experiment name (training/experiments/NAME.yaml) or a YAML path")
    p.add_argument("--quick", action="store_true",
                   help="the small size (minutes on 2 cores) instead of the full one")
    add_parallel_arguments(p)
    p.add_argument("--run-dir", type=Path, default=None,
                   help="where the per-field catalogues go (default runs/NAME[_quick])")
    p.add_argument("--out", type=Path, default=Path("docs") / "figures",
                   help="where tables and figures go (default docs/figures)")


def _command_line(args) -> str:
    return "bsm-ml " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == [
        "experiment"] else f"bsm-ml experiment {args.name}"


def run(args) -> int:
    # A YAML with `kind: single_galaxy` is the single-galaxy experiment (no sims of fields).
    path = Path(args.name) if Path(args.name).suffix else EXPERIMENT_DIR / f"{args.name}.yaml"
    if path.exists() and (yaml.safe_load(path.read_text()) or {}).get("kind") == "single_galaxy":
        from bsm_ml.report.single_galaxy import run_command
        return run_command(args, path, _command_line(args))
    exp = load_experiment(args.name)
    t0 = time.time()
    dirs = run_experiment(exp, quick=args.quick, run_dir=args.run_dir, jobs=args.jobs,
                          backend=args.backend, scheduler=args.scheduler)
    cpu_now = dirs.pop("_cpu_s")
    cpu = recorded_cpu_seconds(dirs)  # every finished field, this call or an earlier one
    table, binned, slopes = analyse(exp, dirs)
    command = _command_line(args)
    files = write_results(exp, table, binned, args.out, quick=args.quick, cpu_s=cpu,
                          command=command, slopes=slopes)
    cols = [c for c in ("label", "b_sm", "b_sm_err", "b0_m", "b0_m_err", "b1_m", "b1_m_err",
                        "bsm_m", "bsm_m_err", "b0_c1", "b1_c1", "bsm_c1", "bsm_c1_err", "n")
            if c in table]
    print(table[cols].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"CPU time of the fields: {cpu:.0f} s recorded, {cpu_now:.0f} s in this call; "
          f"wall {time.time() - t0:.0f} s")
    for f in files:
        print(f"wrote {f}")
    return 0
