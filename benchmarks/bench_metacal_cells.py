"""MetaCalibration of object cells, the step alone, in several source trees side by side.

    python benchmarks/bench_metacal_cells.py --exposure FILE --checkout OLD --checkout NEW
        [--rounds 7] [--calls 20]

What MetaDetection does per batch of cells (``MetacalOperator.apply_all`` on 8 cells' images
and their noise-fix images: 16 inputs of 67 x 67 pixels, the default object cell of the
Euclid-like set-up), with the exposure's PSF operator, ``--calls`` times per round. Each tree
runs in a worker process of its own (one thread, warmed up once), the rounds alternate between
the trees, and the times are the workers' CPU seconds (``time.process_time``). The outputs of
every tree are compared with the first one's (max |difference| over all types and inputs).
``--exposure``: a FITS file written by ``bench_peers.py`` (or any exposure of the Euclid-like
set-up).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

CELL = 67
CELLS = 8


def worker(args) -> None:
    """Serve timed rounds: one line on stdin -> one JSON line (CPU-s, outputs' checksum)."""
    from bsm_ml.exposure import read_exposure
    from bsm_ml.metadetect.metacal import MCAL_TYPES
    from bsm_ml.metadetect.pipeline import MetadetectConfig, metacal_operator
    exposure = read_exposure(args.exposure)
    op = metacal_operator(exposure, MetadetectConfig())
    rng = np.random.default_rng(3)
    ny, nx = exposure.shape
    y0 = rng.integers(0, ny - CELL, CELLS)
    x0 = rng.integers(0, nx - CELL, CELLS)
    inputs = [exposure.image[a:a + CELL, b:b + CELL].copy() for a, b in zip(y0, x0)]
    inputs += [rng.standard_normal((CELL, CELL)) for _ in range(CELLS)]
    out = op.apply_all(inputs)  # warm-up: kernels, resamplers
    np.save(args.outputs, np.stack([[o[t] for t in MCAL_TYPES] for o in out]))
    for line in sys.stdin:
        if line.strip() != "run":
            break
        t0 = time.process_time()
        for _ in range(args.calls):
            op.apply_all(inputs)
        print(json.dumps(time.process_time() - t0), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--exposure", required=True, help="exposure FITS file")
    ap.add_argument("--checkout", action="append", required=True,
                    help="a source tree with bsm_ml/ (repeatable)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=20, help="apply_all calls per round")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--outputs", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    import tempfile
    with tempfile.TemporaryDirectory(prefix="bench_metacal_cells_") as tmp:
        procs, outputs = [], []
        for i, tree in enumerate(args.checkout):
            out = str(Path(tmp) / f"outputs_{i}.npy")
            outputs.append(out)
            env = {**os.environ, "PYTHONPATH": str(Path(tree).resolve())}
            procs.append(subprocess.Popen(
                [sys.executable, __file__, "--worker", "--exposure", args.exposure,
                 "--calls", str(args.calls), "--outputs", out, "--checkout", tree],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env))
        times = [[] for _ in procs]
        for r in range(args.rounds):
            order = range(len(procs)) if r % 2 == 0 else reversed(range(len(procs)))
            for i in order:
                procs[i].stdin.write("run\n")
                procs[i].stdin.flush()
                times[i].append(json.loads(procs[i].stdout.readline()))
        for p in procs:
            p.stdin.close()
            p.wait()
        print(f"CPU-s per {args.calls} apply_all calls ({2 * CELLS} inputs of {CELL}^2), "
              f"{args.rounds} rounds alternated, one thread each")
        for tree, t in zip(args.checkout, times):
            print(f"  {tree:40s} " + "  ".join(f"{x:6.3f}" for x in t))
        reference = np.load(outputs[0])
        for tree, t, out in zip(args.checkout[1:], times[1:], outputs[1:]):
            ratios = [a / b for a, b in zip(t, times[0])]
            print(f"  ratio {tree} / {args.checkout[0]}: " + "  ".join(f"{x:5.3f}" for x in ratios)
                  + f"   median {np.median(ratios):.3f}")
            diff = np.abs(np.load(out) - reference).max() / np.abs(reference).max()
            print(f"  outputs {tree} vs {args.checkout[0]}: max |difference| / max |output| "
                  f"{diff:.1e}")


if __name__ == "__main__":
    main()
