"""CPU seconds per experiment field, two (or more) checkouts side by side.

An experiment field as ``bsm-ml experiment`` runs it (docs/formats.md 5): simulate every
matched variant, MetaDetect each (b = 1), concatenate, reduce with the experiment's selection.
Each checkout runs in its own subprocess (PYTHONPATH at the checkout, one BLAS/OpenMP thread),
which first runs one warm-up field (imports, PSF and MetaDetection caches: what a worker pays
once) and then times each field's phases in CPU seconds (``time.process_time``). GalSim builds a
Sersic table per index and accuracy tier the first time a process draws it (about 240 of them,
23.5 CPU-s in all, benchmarks/sim.md), which a long run pays once but a fresh process pays over
its first tens of fields (about 1 CPU-s per round-Airy grid field there); so each timed field is
first simulated once untimed (``--cold-tables`` leaves that out), and the timing is that of a
worker in its steady state.
Rounds alternate the checkouts, so a changing load on a shared machine affects both alike.
Per field it also prints a hash of the catalogue (every column, rows in order) and of the
reduced sums, so that identical outputs of the checkouts are checked in the same run.

    python benchmarks/bench_field.py --checkout old=/tmp/old --checkout new=. \\
        --experiment training/experiments/round_airy_grid.yaml --fields 1,2 --rounds 3

The experiment's reduction (``reduce_catalogue``) exists only in newer checkouts; for older
ones the reduce phase and the sums hash are left empty. With ``--experiment-in-checkout`` each
checkout reads the experiment from its own tree (the path taken relative to it), so a setting
that only the newer code knows (e.g. ``fft_wrap_tolerance``) is timed as each code defines it.
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

WORKER = r"""
import hashlib, json, sys, time
import numpy as np, pandas as pd
try:
    from bsm_ml.metadetect.pipeline import exposure_rng, run as metadetect_exposure
except ImportError:
    from bsm_ml.metadetect.run import exposure_rng, run as metadetect_exposure
import yaml
from bsm_ml.report.experiment import Experiment
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.scene import simulate_field
try:
    from bsm_ml.calibrate.response import reduce_catalogue
    from bsm_ml.calibrate.selection import Selection
except ImportError:
    reduce_catalogue = None
try:
    from bsm_ml.catalog import validate_catalogue
except ImportError:
    validate_catalogue = None

args = json.loads(sys.argv[1])
spec = yaml.safe_load(open(args["experiment"]))
try:
    exp = Experiment.from_dict(spec)
except ValueError:   # a checkout older than the experiment's selection keys: no reduction
    exp = Experiment.from_dict({k: v for k, v in spec.items() if k != "selection"})
    reduce_catalogue = None
sims = exp.sim_configs(args["quick"])
label, sim = next(iter(sims.items())) if args["label"] is None else (args["label"], sims[args["label"]])
configs = SimConfig.from_dict(sim).field_configs()

def one(field_id, seed, cfg):
    t = [time.process_time()]
    exposures = simulate_field(cfg, np.random.default_rng(seed), field_id=field_id, seed=seed)
    t.append(time.process_time())
    cats = [metadetect_exposure(e, boost=1.0, config=exp.metadetect, rng=exposure_rng(e, seed))
            for e in exposures]
    t.append(time.process_time())
    cat = pd.concat(cats, ignore_index=True)
    if validate_catalogue is not None:
        cat = validate_catalogue(cat, field_id)
    t.append(time.process_time())
    out = {"field": field_id, "sim": t[1] - t[0], "metadetect": t[3] - t[1],
           "rows": len(cat),
           "cat_sha": hashlib.sha256(pd.util.hash_pandas_object(cat, index=False)
                                     .to_numpy().tobytes()
                                     + ",".join(cat.columns).encode()).hexdigest()[:16]}
    if reduce_catalogue is not None:
        t0 = time.process_time()
        selection = Selection.from_dict(exp.selection)
        try:
            sums = reduce_catalogue(cat, selection=selection, require=False)
        except TypeError:   # a checkout from before ``require``
            sums = reduce_catalogue(cat, selection=selection)
        out["reduce"] = time.process_time() - t0
        out["sums_sha"] = hashlib.sha256(np.ascontiguousarray(sums.data).tobytes()).hexdigest()[:16]
    return out

one(*configs[args["warmup"]])
for i in args["fields"]:
    field_id, seed, cfg = configs[i]
    if args["warm_tables"]:
        simulate_field(cfg, np.random.default_rng(seed), field_id=field_id, seed=seed)
    print(json.dumps(one(field_id, seed, cfg)), flush=True)
"""


def run_worker(checkout: Path, payload: dict) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", WORKER, json.dumps(payload)], env=env,
                         cwd=checkout, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{checkout}: worker failed:\n{out.stderr[-3000:]}")
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkout", action="append", required=True, metavar="NAME=DIR",
                    help="a checkout to time (repeat); its code is imported from DIR")
    ap.add_argument("--experiment", required=True, help="experiment YAML (absolute or cwd)")
    ap.add_argument("--experiment-in-checkout", action="store_true",
                    help="read --experiment (a relative path) from each checkout's own tree")
    ap.add_argument("--label", default=None, help="scan point (default: the first)")
    ap.add_argument("--quick", action="store_true", help="the experiment's quick size")
    ap.add_argument("--fields", default="1,2", help="field indices to time (comma separated)")
    ap.add_argument("--warmup", type=int, default=0, help="index of the untimed warm-up field")
    ap.add_argument("--cold-tables", action="store_true",
                    help="do not simulate each timed field once untimed first (by default its "
                         "GalSim Sersic tables are built before the timing, as in a worker "
                         "that has drawn many fields)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None, help="also write every measurement here")
    args = ap.parse_args()
    checkouts = [(c.split("=", 1)[0], Path(c.split("=", 1)[1]).resolve()) for c in args.checkout]
    payload = {"experiment": str(Path(args.experiment).resolve()), "label": args.label,
               "quick": args.quick, "warmup": args.warmup, "warm_tables": not args.cold_tables,
               "fields": [int(i) for i in args.fields.split(",")]}
    records = []
    for r in range(args.rounds):
        for name, path in checkouts:
            experiment = path / args.experiment if args.experiment_in_checkout else None
            for rec in run_worker(path, payload if experiment is None else
                                  {**payload, "experiment": str(experiment)}):
                rec.update(code=name, round=r + 1)
                records.append(rec)
                total = rec["sim"] + rec["metadetect"] + rec.get("reduce", 0.0)
                print(f"round {r + 1} {name:>8} {rec['field']}: sim {rec['sim']:.2f} "
                      f"metadetect {rec['metadetect']:.2f} reduce {rec.get('reduce', 0.0):.3f} "
                      f"total {total:.2f} CPU-s  rows {rec['rows']} cat {rec['cat_sha']} "
                      f"sums {rec.get('sums_sha', '-')}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=1))


if __name__ == "__main__":
    main()
