"""End-to-end example of ``bsm_ml.validate.compare``: data-trained vs simulation-trained b(x)
(docs/method.md 8, "Uses"), on synthetic catalogues.

    python training/compare_example.py [--n 100000] [--quick]

Three "observed" catalogues are compared with the same nominal simulations:

1. null: the simulations' generator with another seed: no difference expected;
2. population: galaxies 20% larger whose b_true has a size dependence the simulations lack
   (+0.3 tanh(log10(0.22" / r_half) / 0.15): larger boost for small galaxies, smaller for
   large ones);
3. detector: an extra additive bias c = 5e-3 along the PSF direction in the observed
   polarisations (a detector-like effect; a constant in the PSF frame, which the data-trained
   b absorbs as c / s and the simulation-trained b cannot know).

The observed catalogues are treated strictly as data: truth columns are dropped before
training. The catalogues come from the synthetic generator ``bsm_ml.testing`` (Gaussian-galaxy
KSB quantities, a PSF varying between 100 exposures; the same scenarios as
tests/test_validate_compare.py) instead of the full image pipeline,
which is too slow for this machine's CPU budget (about 21 CPU-s per Euclid-like field,
docs/method.md 11, and ~1e5 galaxies per case are needed).

Writes one report per case (compare_report.md, compare_table.csv, figures) under --out, the
figures of the docs to docs/figures/compare/compare_<case>_{b,significance}.png and the measured
numbers to docs/figures/compare/compare_summary.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bsm_ml.report.validate import write_compare_report
from bsm_ml.surrogate import GBTBoost
from bsm_ml.testing import boost_catalogue, observed_catalogue, size_term
from bsm_ml.validate import compare

ROOT = Path(__file__).resolve().parents[1]
CASES = ("null", "population", "detector")


def case_catalogue(case: str, seed: int, n: int, c_detector: float):
    """The observed catalogue of a case (module docstring)."""
    rng = np.random.default_rng(seed)
    if case == "population":
        return observed_catalogue(rng, n, size_scale=1.2, extra_b=size_term)
    return observed_catalogue(rng, n, c_detector=c_detector if case == "detector" else 0.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=100_000, help="galaxies per catalogue")
    parser.add_argument("--c-detector", type=float, default=5e-3,
                        help="additive bias along the PSF in the 'detector' case")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "compare",
                        help="report directory (one sub-directory per case)")
    parser.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures" / "compare",
                        help="where the docs figures and summary go")
    parser.add_argument("--quick", action="store_true",
                        help="3e4 galaxies (a smoke run; weak power)")
    args = parser.parse_args(argv)
    if args.quick:
        args.n = 30_000

    # the default safe features and trees
    model = GBTBoost(mode="data")
    sim = boost_catalogue(np.random.default_rng(7), args.n)[0]
    args.figures.mkdir(parents=True, exist_ok=True)
    summary = {"n": args.n, "c_detector": args.c_detector,
               "model": {k: v for k, v in model.get_params().items() if v is not None},
               "cases": {}}
    for i, case in enumerate(CASES):
        t0 = time.process_time()
        data = case_catalogue(case, 100 + i, args.n, args.c_detector)
        rep = compare(data, sim, model=model, seed=i)
        out = write_compare_report(rep, args.out / case)
        for kind in ("b", "significance"):
            shutil.copy(out.parent / f"compare_{kind}.png",
                        args.figures / f"compare_{case}_{kind}.png")
        c = rep.additive_bias.set_index("b")
        sig = rep.table[rep.table["significant"]]
        summary["cases"][case] = {
            "p_value": rep.p_value, "p_global": rep.p_global, "p_bins": rep.p_bins,
            "p_smooth": rep.p_smooth, "p_min_model": rep.min_p_model,
            "statistic": rep.statistic,
            "min_detectable": rep.min_detectable,
            "features_driving": rep.features_driving,
            "global": rep.global_delta,
            "significant_bins": [f"{r.feature}[{r.bin}] {r.significance:+.1f}sigma"
                                 for r in sig.itertuples()],
            "c_par": {k: [float(c.loc[k, "c_par"]), float(c.loc[k, "c_par_err"])]
                      for k in c.index},
            "cpu_s": round(time.process_time() - t0, 1)}
        print(f"== {case} ({summary['cases'][case]['cpu_s']} CPU-s) -> {out}")
        print(rep.summary())
    (args.figures / "compare_summary.json").write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    # one BLAS/OpenMP thread: on a shared machine idle OpenMP threads cost more CPU than work
    with threadpool_limits(limits=1):
        sys.exit(main())
