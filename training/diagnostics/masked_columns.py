"""Masks on foreign-data-like images: selected fraction and m with and without interpolation.

The project's ground-like set-up (0.2" pixels, Moffat PSF) with what a survey image has and
the simulations do not: four bad columns (two adjacent) and a saturated star with a bleed
trail, their pixels set to junk and masked. Every field is MetaDetected up to three ways on the
same pixels and noise:

- ``unmasked``: the clean image (the reference);
- ``interpolated``: masked, the masked pixels filled before MetaCalibration (noise-consistent
  interpolation) and only detections within the MASKED_NEIGHBOUR radius flagged (the default);
- ``zero_filled``: masked, the masked pixels set to zero and every detection within the
  operator's response radius flagged (``interpolate_masked: false``, the older behaviour).

Each field is simulated in the matched variants +-g and 90-degree rotation (docs/method.md
6.7: same galaxies and pixel noise, and ``exposure_rng`` gives them the same noise-fix and
fill draws), so shape and pixel noise cancel in m (docs/method.md 11). The grid layout (no
blending) and |g| equal to the MetaCalibration step with ramped cuts are the project's
precision set-up; the random layout is an option (its blending noise needs ~100x the fields).

Printed: the selected noshear rows and their fraction of the unmasked run's, m and c with
bootstrap errors over fields, and the paired differences of m (same fields, same resampling
weights, so the common noise cancels). ``unmasked_cut`` is the clean run with the interpolated
run's MASKED_NEIGHBOUR radius applied to its own rows: the reference in which the interpolation
alone is tested.

With ``--out DIR`` every finished field's catalogues are written to ``DIR/<mode>/`` (one part
per field) and its CPU time to ``DIR/cpu_seconds.json``; a re-run skips finished fields, and
``--from DIR`` re-analyses what is there (the fields every mode has).

    python -m training.diagnostics.masked_columns --fields 6 --image-size 200 --out DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import ndimage

from bsm_ml.atomic import write_text_atomic
from bsm_ml.calibrate.response import bootstrap_error
from bsm_ml.calibrate.selection import Selection
from bsm_ml.calibrate.shear_bias import bias, paired_bias_replicates
from bsm_ml.catalog import FLAGS, read_catalogue, write_catalogue
from bsm_ml.metadetect.masks import masked_neighbour
from bsm_ml.metadetect.pipeline import exposure_rng, run
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.scene import simulate_field

MODES = {"unmasked": None, "interpolated": {"interpolate_masked": True},
         "zero_filled": {"interpolate_masked": False}}


def detector_mask(shape, rng: np.random.Generator) -> np.ndarray:
    """Four bad columns (two adjacent) and a saturated star (radius 6 px) with a bleed trail
    (3 px wide, 80 px long, along the columns), at random places."""
    ny, nx = shape
    mask = np.zeros(shape, np.int32)
    c0 = int(rng.integers(20, nx - 21))
    for c in (c0, c0 + 1, *rng.integers(20, nx - 20, size=2)):
        mask[:, c] = 1
    sx, sy = rng.integers(40, nx - 40), rng.integers(60, ny - 60)
    y, x = np.mgrid[0:ny, 0:nx]
    mask[(x - sx) ** 2 + (y - sy) ** 2 <= 36] = 2
    mask[max(sy - 40, 0):sy + 40, sx - 1:sx + 2] = 2
    return mask


def sim_config(args) -> SimConfig:
    return SimConfig.from_dict({"setup": "ground", "image_size": args.image_size,
                                "layout": args.layout, "density_factor": 1.0,
                                "shear": args.shear, "shear_angle_deg": args.shear_angle_deg,
                                "variants": ["shear_sign", "rotation"], "psf_e1": 0.05,
                                "n_fields": args.fields, "seed": args.seed})


def measure_field(fid, seed, fcfg, modes) -> dict:
    """The catalogues of one field's variants in each mode: {mode: DataFrame}."""
    exposures = simulate_field(fcfg, np.random.default_rng(seed), fid, seed=seed)
    mask = detector_mask(exposures[0].shape, np.random.default_rng([seed, 1]))
    cats = {m: [] for m in modes}
    for exp in exposures:
        junk = np.where(mask == 2, 5e4, 300.0 * np.random.default_rng(seed).standard_normal(
            exp.shape))
        masked = dataclasses.replace(exp, image=np.where(mask != 0, junk, exp.image),
                                     mask=mask, truth=None)
        for mode in modes:
            e = exp if MODES[mode] is None else masked
            cats[mode].append(run(e, config=MODES[mode], rng=exposure_rng(e, 0)))
    return {m: pd.concat(c, ignore_index=True) for m, c in cats.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--fields", type=int, default=8)
    p.add_argument("--image-size", type=int, default=400)
    p.add_argument("--layout", choices=("grid", "random"), default="grid")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--n-boot", type=int, default=500)
    p.add_argument("--shear", type=float, default=0.01,
                   help="|g| of the +-g pairs (default 0.01, the MetaCalibration step: the same "
                        "galaxies then cross the cuts in both differences, docs/method.md 11)")
    p.add_argument("--shear-angle-deg", type=float, nargs="+", default=[0.0, 45.0],
                   help="shear angles, cycled over fields (default 0 45: m1 and m2)")
    p.add_argument("--mag-ramp", type=float, default=0.2)
    p.add_argument("--snr-ramp", type=float, default=0.2)
    p.add_argument("--modes", nargs="+", choices=tuple(MODES), default=list(MODES))
    p.add_argument("--out", type=Path, default=None,
                   help="directory for the catalogues (one part per field and mode); a re-run "
                        "skips the fields already there")
    p.add_argument("--from", dest="source", type=Path, default=None,
                   help="only re-analyse the catalogues in this --out directory")
    p.add_argument("--shard", default="0/1", metavar="I/N",
                   help="measure only the fields with index %% N == I (N processes sharing one "
                        "--out; the analysis reads every shard's fields)")
    args = p.parse_args(argv)
    if args.layout == "grid" and args.image_size < 100:
        p.error("--image-size must be >= 100 for the grid layout")
    cfg = sim_config(args)
    fields = list(cfg.field_configs())
    masks = {fid: detector_mask((args.image_size,) * 2, np.random.default_rng([seed, 1]))
             for fid, seed, _ in fields}
    out = args.source or args.out
    shard, n_shards = (int(v) for v in args.shard.split("/"))
    cpu_file = None if out is None else out / f"cpu_seconds_{shard}of{n_shards}.json"
    cpu = json.loads(cpu_file.read_text()) if cpu_file is not None and cpu_file.exists() else {}
    cats = {m: [] for m in args.modes}
    if args.source is None:
        for i, (fid, seed, fcfg) in enumerate(fields):
            if i % n_shards != shard:
                continue
            parts = {m: None if out is None else out / m / f"part-{fid}.parquet"
                     for m in args.modes}
            if out is not None and all(path.exists() for path in parts.values()):
                continue
            t0 = time.process_time()
            new = measure_field(fid, seed, fcfg, args.modes)
            cpu[fid] = cpu.get(fid, 0.0) + time.process_time() - t0
            for m, c in new.items():
                if out is None:
                    cats[m].append(c)
                else:
                    parts[m].parent.mkdir(parents=True, exist_ok=True)
                    write_catalogue(c, parts[m])
            if out is not None:
                write_text_atomic(cpu_file, json.dumps(cpu, indent=1, sort_keys=True))
    if out is not None:
        cats = {m: [read_catalogue(path) for path in sorted((out / m).glob("part-*.parquet"))]
                for m in args.modes}
        cpu = {k: v for f in out.glob("cpu_seconds_*.json")
               for k, v in json.loads(f.read_text()).items()}
    cats = {m: pd.concat(c, ignore_index=True) for m, c in cats.items()}
    report(cats, masks, args, sum(cpu.values()))
    return 0


def report(cats: dict, masks: dict, args, cpu: float) -> None:
    """Print the table of the module doc (needs the ``unmasked`` and ``interpolated`` modes
    for the paired rows)."""
    selection = Selection(mag_ramp=args.mag_ramp, snr_ramp=args.snr_ramp)
    fields = sorted(set.intersection(*(set(c.field_id) for c in cats.values())))
    cats = {m: c[c.field_id.isin(fields)] for m, c in cats.items()}
    radius = float(cats["interpolated"].mask_flag_radius_pix.iloc[0]) \
        if "interpolated" in cats else float("nan")
    if "unmasked" in cats and "interpolated" in cats:
        ref = cats["unmasked"].copy()
        near = np.zeros(len(ref), dtype=bool)
        for fid, rows in ref.groupby("field_id").indices.items():
            near[rows] = masked_neighbour(masks[fid] != 0, ref.x.to_numpy()[rows],
                                          ref.y.to_numpy()[rows], radius)
        ref["flags"] = ref["flags"].to_numpy() | np.where(near, FLAGS["MASKED_NEIGHBOUR"], 0)
        cats = {**cats, "unmasked_cut": ref}
    res = {m: bias(c, selection=selection, n_boot=args.n_boot, rng=np.random.default_rng(1))
           for m, c in cats.items()}
    reps = dict(zip(cats, paired_bias_replicates(list(cats.values()), b=None,
                                                 selection=selection, n_boot=args.n_boot,
                                                 rng=np.random.default_rng(0))))
    area = np.mean([np.mean(ndimage.distance_transform_edt(masks[f] == 0) > radius)
                    for f in fields])
    print(f"{len(fields)} fields x 4 variants (|g| = {args.shear}, angles "
          f"{args.shear_angle_deg}), ground set-up, {args.layout} layout, {args.image_size}^2 "
          f"px; ramps mag {args.mag_ramp}, snr {args.snr_ramp}; masked pixels "
          f"{np.mean([(masks[f] != 0).mean() for f in fields]):.1%}, area beyond the flagging "
          f"radius {radius:.1f} px: {area:.1%}; CPU {cpu:.0f} s")
    print("frac: selected noshear rows / the unmasked run's; dm: paired difference of m from "
          "the reference row named")
    print(f"{'mode':13s} {'N sel':>6s} {'frac':>6s} {'m':>10s} {'+-':>8s} {'dm':>10s} "
          f"{'+-':>8s} {'ref':>13s} {'c1':>10s} {'+-':>8s} {'c2':>10s} {'+-':>8s}")
    n_ref = res["unmasked"].N if "unmasked" in res else np.nan
    pairs = {"interpolated": ["unmasked_cut", "unmasked"], "unmasked_cut": ["unmasked"],
             "zero_filled": ["unmasked"]}
    for mode, r in res.items():
        for against in [a for a in pairs.get(mode, []) if a in reps] or [None]:
            if against is None:
                dm, dm_err = np.nan, np.nan
            else:
                d = reps[mode]["m"] - reps[against]["m"]
                dm, dm_err = d[0], bootstrap_error(d)
            print(f"{mode:13s} {r.N:6d} {r.N / n_ref:6.3f} {r.m:10.2e} {r.m_err:8.1e} "
                  f"{dm:10.2e} {dm_err:8.1e} {str(against):>13s} {r.c1:10.2e} "
                  f"{r.c1_err:8.1e} {r.c2:10.2e} {r.c2_err:8.1e}")


if __name__ == "__main__":
    raise SystemExit(main())
