"""``bsm-ml demo``: the README's main command, a small end-to-end run on built-in defaults.

Simulates a Euclid-like field with an anisotropic Airy PSF in matched variants, runs
MetaDetection with the KSB measurement, and prints m and c for b = 0 (no correction), b = 1
(standard KSB) and the empirical b_sm, with bootstrap errors; writes the table and a figure of
b_sm and the residual c in magnitude bins.
"""

from __future__ import annotations

import time
from importlib import resources
from pathlib import Path

import yaml

from bsm_ml.report.experiment import Experiment, analyse, run_experiment, write_results

__all__ = ["add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("-o", "--output", type=Path, default=Path("bsm-ml-demo"),
                   help="output directory (default ./bsm-ml-demo); a re-run resumes")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")


def run(args) -> int:
    text = (resources.files("bsm_ml") / "configs" / "demo.yaml").read_text()
    exp = Experiment.from_dict(yaml.safe_load(text), "demo.yaml")
    t0 = time.time()
    done = run_experiment(exp, run_dir=args.output / "catalogues", resume=True,
                          jobs=args.jobs)
    cpu = done.recorded_cpu_seconds()
    table, binned, _ = analyse(exp, done)
    files = write_results(exp, table, binned, args.output, quick=False, cpu_s=cpu,
                          command="bsm-ml demo")
    r = table.iloc[0]
    print(f"\n{exp.description}: {int(r['n'])} galaxies (noshear, selected), "
          f"{exp.sim['n_fields']} fields x 8 matched variants\n")
    print("With +eps/-eps PSF variants the PSF-induced additive bias is c_psf, half the "
          "difference between them;\nc is what is left in their sum.\n")
    print(f"{'correction':>14} {'m':>19} {'c_psf1':>22} {'c1':>22}")
    for name, label in (("b0", "b = 0"), ("b1", "b = 1 (KSB)"),
                        ("bsm", f"b_sm = {r['b_sm']:.3f}")):
        print(f"{label:>14} {r[f'{name}_m']:>+9.4f} +- {r[f'{name}_m_err']:.4f} "
              f"{r[f'{name}_c_psf1']:>+11.2e} +- {r[f'{name}_c_psf1_err']:.1e} "
              f"{r[f'{name}_c1']:>+11.2e} +- {r[f'{name}_c1_err']:.1e}")
    print(f"\nb_sm = {r['b_sm']:.4f} +- {r['b_sm_err']:.4f} (from the e1 component: the PSF "
          f"is sheared along e1)")
    print(f"CPU time {cpu:.0f} s, wall {time.time() - t0:.0f} s")
    for f in files:
        print(f"wrote {f}")
    return 0
