"""MetaDetection with a constant PSF before and after the per-cell PSF code, and the cost of
the local PSF (docs/method.md 12).

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_psf_local.py \\
        --old OLD_CHECKOUT [--new NEW_CHECKOUT] [--rounds 3] [--repeat 2] [--size 600]
        [--skip-local]

Part 1, constant PSF, side by side: one simulated Euclid-like exposure (Airy, eps = 0.1,
random layout with the full population) is written to a temporary file; ``--rounds`` rounds
alternate (old, new, new, old, ...) subprocesses with PYTHONPATH at ``--old`` (a checkout of the
code before the change, e.g. ``git archive 388ba11 bsm_ml | tar -x -C /tmp/old``) and at
``--new`` (default: this checkout). Each
reads the file, runs ``bsm_ml.metadetect.run()`` once to warm up (imports, the cached operator)
and then ``--repeat`` times timed (CPU seconds; the minimum is reported), and prints a hash of
the catalogue: the hashes must be equal (bit-identical catalogues).

Part 2, varying PSF (this checkout only): the same field with the PSF e1 running from -0.06 to
+0.06 across x (psf_variation), run with ``psf_evaluation`` centre and local: the first local
run builds one MetaCalibration operator per cell, later runs (the matched variants of a field)
find them cached.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

WORKER = r"""
import sys, time
import numpy as np, pandas as pd
from bsm_ml.exposure import read_exposure
from bsm_ml.metadetect.pipeline import run
exposure = read_exposure(sys.argv[1])
repeat = int(sys.argv[2])
cat = run(exposure, rng=np.random.default_rng(1))        # warm-up
times = []
for _ in range(repeat):
    t0 = time.process_time()
    cat = run(exposure, rng=np.random.default_rng(1))
    times.append(time.process_time() - t0)
h = int(pd.util.hash_pandas_object(cat.astype(str), index=False).sum()) % (1 << 61)
print(f"{min(times):.3f} {len(cat)} {h:x}")
"""


def simulate(size: int, variation: dict | None):
    import numpy as np

    from bsm_ml.sim import SimConfig, simulate_field
    d = {"setup": "euclid", "layout": "random", "image_size": size, "psf_e1": 0.1,
         "variants": [], "n_fields": 1, "seed": 5}
    if variation:
        d.update(psf_e1=0.0, psf_variation=variation)
    field_id, seed, fcfg = SimConfig.from_dict(d).field_configs()[0]
    return simulate_field(fcfg, np.random.default_rng(seed), field_id, seed=seed)[0]


def side_by_side(args, path: Path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    rows = []
    for r in range(args.rounds):
        order = [("old", args.old), ("new", args.new)]
        for name, root in (order if r % 2 == 0 else order[::-1]):
            out = subprocess.run([sys.executable, "-c", WORKER, str(path), str(args.repeat)],
                                 env={**env, "PYTHONPATH": str(root)}, check=True,
                                 capture_output=True, text=True).stdout.split()
            rows.append((r + 1, name, float(out[0]), int(out[1]), out[2]))
            print(f"round {r + 1} {name}: {out[0]} CPU-s, {out[1]} rows, hash {out[2]}",
                  flush=True)
    hashes = {h for *_, h in rows}
    print("catalogues bit-identical" if len(hashes) == 1 else f"CATALOGUES DIFFER: {hashes}")
    for name in ("old", "new"):
        t = [s for _, n, s, _, _ in rows if n == name]
        print(f"{name}: min {min(t):.3f}, rounds {', '.join(f'{x:.3f}' for x in t)}")


def local_cost(args):
    import time

    import numpy as np

    from bsm_ml.metadetect.pipeline import run
    exposure = simulate(args.size, {"e1": {"x": 0.12}})
    for evaluation, label in (("centre", "centre"), ("local", "local, first (operators built)"),
                              ("local", "local, again (operators cached)")):
        t0 = time.process_time()
        cat = run(exposure, config={"psf_evaluation": evaluation}, rng=np.random.default_rng(1))
        print(f"varying PSF, {label}: {time.process_time() - t0:.2f} CPU-s, {len(cat)} rows",
              flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--old", type=Path, required=True, help="checkout of the code before")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--new", type=Path, default=HERE, help="checkout of the code after")
    ap.add_argument("--size", type=int, default=600)
    ap.add_argument("--skip-local", action="store_true", help="part 1 only")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "exposure.fits"
        simulate(args.size, None).write(path)
        side_by_side(args, path)
    if not args.skip_local:
        local_cost(args)


if __name__ == "__main__":
    main()
