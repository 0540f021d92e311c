"""Scaling of ``bsm-ml metadetect``: strong scaling 1 -> N workers, throughput per worker, and the
peak memory of one worker, on Euclid-like exposures of several sizes.

    python benchmarks/bench_scaling.py    # 1000^2 x 8 and 4000^2 x 2 exposures, 1 and 2 workers
    python benchmarks/bench_scaling.py --sizes 200 --n-exposures 4    # smoke test (30 s)

Steps (results in benchmarks/scaling.md):

1. Exposures are simulated once into ``--data`` (``bsm-ml simulate`` in a subprocess; not timed;
   re-used by later runs): Euclid-like set-up, random layout (blending), galaxies
   20 < m < 26.5, one exposure per field.
2. Memory: for every size, one exposure is MetaDetected in a fresh process (``--probe``), which
   reports its high-water resident memory (``ru_maxrss``) after the imports, after reading the
   exposure, and after MetaDetection.
3. Scaling: for every size and worker count w, the wall time of MetaDetecting all exposures with
   ``bsm_ml.parallel.map_units``, each w in a fresh process, so every run starts cold (imports
   and MetaCalibration kernels paid as in a real run). ``--backend local``: w = 1 runs in that
   process, w > 1 in a process pool; ``--backend dask``: a LocalCluster of w workers (its
   start-up included). Efficiency E(w) = T(1) / (w T(w)); per-worker throughput is
   exposures / s / w and detections (rows / 5) / s / w.

The machine is shared: note the load average printed with the results (it is measured before
and after), and compare the ratios measured side by side in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

#: Galaxies fainter than this are not drawn: they are rarely detected (completeness measured on
#: these exposures: 40 % at 25.5 < m < 26, 11 % at 26 < m < 26.5) but would make most of the
#: simulation cost of the 4000^2 exposures (the population rises by 10^0.37 per magnitude).
FAINT_MAG_LIMIT = 26.5


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def prepare(data: Path, size: int, n: int, seed: int) -> list[Path]:
    """n simulated size x size exposures in data/size<size>/ (made once, then re-used)."""
    out = data / f"size{size}"
    cfg = {"setup": "euclid", "image_size": size, "layout": "random", "density_factor": 1.0,
           "faint_mag_limit": FAINT_MAG_LIMIT, "variants": [], "psf_e1": 0.05, "n_fields": n,
           "seed": seed}
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out.parent / f"size{size}.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    subprocess.run([sys.executable, "-m", "bsm_ml.cli", "simulate", str(cfg_path), "-o",
                    str(out), "--no-progress"], check=True, stdout=subprocess.DEVNULL)
    files = sorted(out.glob("*.fits"))
    assert len(files) == n, files
    return files


def _unit(unit) -> dict:
    """Worker: MetaDetect one exposure (b = 1), write its part; time, rows, worker memory."""
    from bsm_ml.metadetect.catalogues import process_exposure_file

    path, out_dir = unit
    t0, c0 = time.perf_counter(), time.process_time()
    _, n_rows, _ = process_exposure_file((path, out_dir, 1.0, None, {}, 0,
                             {"sigma_w": None, "background": False, "background_box": 64}))
    return {"file": Path(path).name, "pid": os.getpid(), "rows": n_rows,
            "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            "maxrss_mb": _maxrss_mb()}


def probe(path: Path) -> dict:
    """Peak resident memory of MetaDetecting one exposure in this (fresh) process."""
    from bsm_ml.exposure import read_exposure
    from bsm_ml.metadetect.pipeline import exposure_rng
    from bsm_ml.metadetect.pipeline import run as metadetect

    after_import = _maxrss_mb()
    exposure = read_exposure(path)
    after_read = _maxrss_mb()
    t0 = time.perf_counter()
    cat = metadetect(exposure, rng=exposure_rng(exposure, 0))
    image_mb = exposure.image.nbytes / 2**20
    return {"file": path.name, "shape": list(exposure.shape), "image_mb": image_mb,
            "maxrss_import_mb": after_import, "maxrss_read_mb": after_read,
            "maxrss_peak_mb": _maxrss_mb(), "wall_s": time.perf_counter() - t0,
            "rows": len(cat), "detections_noshear": int((cat.mcal_type == "noshear").sum())}


def scale_run(files, w: int, backend: str) -> dict:
    """MetaDetect ``files`` over w workers (called in a fresh process, so every worker count
    starts cold: imports and MetaCalibration kernels are paid as in a real run)."""
    from bsm_ml.parallel import map_units

    with tempfile.TemporaryDirectory(prefix="bench_scaling_") as out:
        units = [(str(f), out) for f in files]
        t0 = time.perf_counter()
        results = [r for _, r in map_units(_unit, units, jobs=w, backend=backend)]
        wall = time.perf_counter() - t0
    det = sum(r["rows"] for r in results) / 5  # five catalogues per exposure
    return {"workers": w, "wall_s": wall, "n": len(files),
            "cpu_s": sum(r["cpu_s"] for r in results),
            "exp_per_s_per_worker": len(files) / wall / w,
            "det_per_s_per_worker": det / wall / w,
            "worker_maxrss_mb": max(r["maxrss_mb"] for r in results),
            "n_processes": len({r["pid"] for r in results})}


def scaling(files, workers, backend) -> list[dict]:
    rows = []
    for w in workers:
        out = subprocess.run([sys.executable, __file__, "--scale-run", str(w), "--backend",
                              backend, "--files", *map(str, files)],
                             check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
    t1 = rows[0]["wall_s"] * rows[0]["workers"]
    for r in rows:
        r["efficiency"] = t1 / (r["workers"] * r["wall_s"])
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000])
    p.add_argument("--n-exposures", type=int, nargs="+", default=[8, 2],
                   help="exposures per size (one number, or one per size)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--backend", choices=("local", "dask"), default="local")
    p.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "bsm_bench_scaling")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--skip-probe", action="store_true")
    p.add_argument("--prepare-only", action="store_true",
                   help="only simulate the exposures (e.g. niced, while the machine is busy)")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument("--probe", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument("--scale-run", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--files", type=Path, nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    # Fresh-process measurements, run as subprocesses by the steps below.
    if args.probe is not None:
        print(json.dumps(probe(args.probe)))
        return 0
    if args.scale_run is not None:
        print(json.dumps(scale_run(args.files, args.scale_run, args.backend)))
        return 0
    counts = args.n_exposures * (len(args.sizes) if len(args.n_exposures) == 1 else 1)
    if len(counts) != len(args.sizes):
        p.error("--n-exposures: give one number or one per size")

    results = {"load_before": os.getloadavg(), "sizes": {}}
    print(f"load average before: {results['load_before']}", flush=True)
    for size, n in zip(args.sizes, counts):
        files = prepare(args.data, size, n, args.seed)
        if args.prepare_only:
            continue
        entry = results["sizes"][size] = {}
        if not args.skip_probe:
            out = subprocess.run([sys.executable, __file__, "--probe", str(files[0])],
                                 check=True, capture_output=True, text=True).stdout
            entry["memory"] = json.loads(out.strip().splitlines()[-1])
            m = entry["memory"]
            print(f"{size}^2 memory: image {m['image_mb']:.0f} MB; maxrss after imports "
                  f"{m['maxrss_import_mb']:.0f} MB, after read {m['maxrss_read_mb']:.0f} MB, "
                  f"peak {m['maxrss_peak_mb']:.0f} MB ({m['detections_noshear']} noshear "
                  f"detections, {m['wall_s']:.1f} s)", flush=True)
        entry["scaling"] = scaling(files, args.workers, args.backend)
        print(f"\n{size}^2, {n} exposures, backend {args.backend}\n"
              "| workers | wall s | CPU s | efficiency | exposures/s/worker | detections/s/worker "
              "| worker maxrss MB |\n|---|---|---|---|---|---|---|")
        for r in entry["scaling"]:
            print(f"| {r['workers']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
                  f"{r['efficiency']:.2f} | {r['exp_per_s_per_worker']:.3g} | "
                  f"{r['det_per_s_per_worker']:.3g} | {r['worker_maxrss_mb']:.0f} |", flush=True)
    results["load_after"] = os.getloadavg()
    print(f"\nload average after: {results['load_after']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
