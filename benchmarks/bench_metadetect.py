"""Time per exposure of MetaDetection + KSB, split by step, on one core.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_metadetect.py [--size 1000]
        [--repeat N]

``--repeat N`` also times N plain runs (no profiler; the minimum is printed), which is what to
compare between code versions: run this script with PYTHONPATH pointing at each checkout in
turn, on the same seeded exposure (``--time-only`` skips the profiled runs, for a checkout
whose stage functions have other names).

A Euclid-like exposure (Airy PSF, eps = 0.1, random layout with the full population) is run
through ``bsm_ml.metadetect.run()`` under cProfile; the step times are the cumulative times of the
stage functions (metacal, detection, stamps + moments, PSF), measured in the same run, plus a
second run without the correlated-noise fix, whose difference is the cost of the fix.
"""

import argparse
import cProfile
import pstats
import time

import numpy as np

from bsm_ml.metadetect.pipeline import run
from bsm_ml.sim import SimConfig, simulate_field

STEPS = {
    "metacal (5 types, incl. noise fix)": "metacalibrate",
    "sep detection + photometry": "detect_arrays",
    "stamps": "cut_stamps",
    "KSB moments": "measure_stamp_arrays",
}


def euclid_exposure(size: int = 1000):
    """The benchmark exposure: Euclid-like (Airy, eps = 0.1), random layout, full population to
    m = 29, seeded (5527 galaxies at 1000 x 1000)."""
    cfg = SimConfig.from_dict({"setup": "euclid", "layout": "random", "image_size": size,
                               "psf_e1": 0.1, "variants": [], "n_fields": 1, "seed": 5})
    field_id, seed, fcfg = cfg.field_configs()[0]
    return simulate_field(fcfg, np.random.default_rng(seed), field_id, seed=seed)[0]


def profile_run(exposure, config):
    prof = cProfile.Profile(time.process_time)  # CPU time, like the total
    t0 = time.process_time()
    prof.enable()
    cat = run(exposure, config=config, rng=np.random.default_rng(1))
    prof.disable()
    total = time.process_time() - t0
    stats = pstats.Stats(prof).stats
    steps = {}
    for label, func in STEPS.items():
        steps[label] = sum(v[3] for k, v in stats.items() if k[2] == func)
    return cat, total, steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--cell-size", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=0, help="plain timed runs (default 0)")
    ap.add_argument("--time-only", action="store_true", help="no profiled runs")
    args = ap.parse_args()
    exposure = euclid_exposure(args.size)
    md = {"cell_size": args.cell_size}
    cat = run(exposure, config=md, rng=np.random.default_rng(0))  # warm-up: kernels, imports
    n_gal = int(exposure.meta.get("n_galaxies", len(exposure.truth)))
    if args.repeat:
        times = []
        for _ in range(args.repeat):
            t0 = time.process_time()
            run(exposure, config=md, rng=np.random.default_rng(1))
            times.append(time.process_time() - t0)
        print(f"exposure {args.size}x{args.size}, {n_gal} galaxies, {len(cat)} detections: "
              f"plain run min {min(times):.2f} CPU-s of {args.repeat} "
              f"({', '.join(f'{t:.2f}' for t in times)})")
    if args.time_only:
        return
    cat, total, steps = profile_run(exposure, md)
    _, total_nofix, steps_nofix = profile_run(exposure, {**md, "fixnoise": False})
    n_det = len(cat)
    print(f"exposure {args.size}x{args.size}, {n_gal} simulated galaxies, "
          f"{n_det} detections over the 5 catalogues, cells {args.cell_size}")
    print(f"total (under cProfile)          {total:7.2f} CPU-s")
    for label, t in steps.items():
        print(f"  {label:32s} {t:7.2f} CPU-s")
    fix = steps["metacal (5 types, incl. noise fix)"] - steps_nofix[
        "metacal (5 types, incl. noise fix)"]
    print(f"  of which the noise fix          {fix:7.2f} CPU-s")
    print(f"  other (catalogue assembly, PSF) {total - sum(steps.values()):7.2f} CPU-s")
    print(f"detections per CPU-second: {n_det / total:.0f} "
          f"({1e3 * total / n_det:.1f} ms per detection)")


if __name__ == "__main__":
    main()
