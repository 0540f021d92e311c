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

Part 2, varying PSF (this checkout only), side by side in one process: the same field
(``--size``, default 1000) with a constant PSF (e1 = 0.1) and with the PSF e1 running from -0.06
to +0.06 across x (psf_variation, PSFEx model of degree 4), MetaDetection + KSB with
``psf_evaluation`` centre and local: the first local run builds one MetaCalibration operator
per object cell (its PSF transforms from the PSFEx basis images' transforms, computed once
per model), a second finds them cached (the matched variants of a field). Then the
construction of a cell's operator itself, for ``--operators`` cell PSFs of the exposure, the
way the local cells build it (``psf_transform="direct"``, gains on the cell's kernels) and the
way the exposure's operator is built (PSF k-table, gains on a large image), alternated.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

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


def _cell_operator(psf, model, exposure, cell_shape, way: str):
    """A cell's operator, kernels, gains and reconvolution PSF, built ``way`` ("cell": as the
    local cells build it; "exposure": with the PSF k-table and the large-image gains)."""
    from bsm_ml.catalog import MCAL_TYPES
    from bsm_ml.metadetect.metacal import MetacalOperator
    kw = dict(psf_transform="direct", gain_shape=cell_shape) if way == "cell" else {}
    op = MetacalOperator(psf, model.pixel_scale, exposure.pixel_scale, pad=8, **kw)
    op.apply_all([np.zeros(cell_shape)])
    for t in MCAL_TYPES:
        op.noise_gain(t)
    return op, op.psf_meta_image


def local_cost(args):
    import time

    import bsm_ml.metadetect.pipeline as pipeline
    from bsm_ml.metadetect.pipeline import run
    constant = simulate(args.size, None)
    varying = simulate(args.size, {"e1": {"x": 0.12}})
    times = {}
    for label, exposure, evaluation in (
            ("constant PSF", constant, "local"),
            ("varying PSF, centre", varying, "centre"),
            ("varying PSF, local, first (operators built)", varying, "local"),
            ("varying PSF, local, again (operators cached)", varying, "local")):
        t0 = time.process_time()
        cat = run(exposure, config={"psf_evaluation": evaluation}, rng=np.random.default_rng(1))
        times[label] = time.process_time() - t0
        print(f"{label}: {times[label]:.2f} CPU-s, {len(cat)} rows", flush=True)
    layout = pipeline.cell_layout(varying, pipeline.MetadetectConfig(), 0.2)
    n_ops = len({cell.psf_xy for cell in layout})     # one operator per distinct cell PSF
    first = times["varying PSF, local, first (operators built)"]
    print(f"local (first) / constant PSF: {first / times['constant PSF']:.2f}x; "
          f"{n_ops} cell operators, {(first - times['varying PSF, centre']) / max(n_ops, 1):.3f} "
          f"CPU-s per operator over the centre-only run", flush=True)
    model = varying.psf_model
    built = {"cell": [], "exposure": []}
    for i, cell in enumerate(layout[:args.operators]):
        y0, y1, x0, x1 = cell.extent
        psf = model.image_at(*cell.psf_xy)
        for way in (("cell", "exposure") if i % 2 == 0 else ("exposure", "cell")):
            t0 = time.process_time()
            _cell_operator(psf, model, varying, (y1 - y0, x1 - x0), way)
            built[way].append(time.process_time() - t0)
    for way, t in built.items():
        print(f"cell operator built the {way} way: median {np.median(t):.3f} CPU-s "
              f"({', '.join(f'{x:.3f}' for x in t)})")
    print(f"ratio exposure way / cell way: {np.median(built['exposure']) / np.median(built['cell']):.1f}x")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--old", type=Path, required=True, help="checkout of the code before")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--new", type=Path, default=HERE, help="checkout of the code after")
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--operators", type=int, default=6, help="cell operators built both ways")
    ap.add_argument("--skip-local", action="store_true", help="part 1 only")
    ap.add_argument("--skip-constant", action="store_true", help="part 2 only")
    args = ap.parse_args()
    if not args.skip_constant:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "exposure.fits"
            simulate(args.size, None).write(path)
            side_by_side(args, path)
    if not args.skip_local:
        local_cost(args)


if __name__ == "__main__":
    main()
