"""Masks on foreign-data-like images: selected fraction and m with and without interpolation.

The project's ground-like set-up (0.2" pixels, Moffat PSF, blended random layout) with what a
survey image has and the simulations do not: four bad columns (two adjacent) and a saturated
star with a bleed trail, their pixels set to junk and masked. Every field is MetaDetected
three ways on the same pixels and noise:

- ``unmasked``: the clean image (the reference);
- ``interpolated``: masked, the masked pixels filled before MetaCalibration (noise-consistent
  interpolation) and only detections within the MASKED_NEIGHBOUR radius flagged (the default);
- ``zero_filled``: masked, the masked pixels set to zero and every detection within the
  operator's response radius flagged (``interpolate_masked: false``, the older behaviour).

Printed: the selected noshear rows (default science cut) and their fraction of the unmasked
run's, m and c with bootstrap errors over fields, and the paired differences from the
unmasked run (same fields and noise, so shape noise cancels in them).

    python -m training.diagnostics.masked_columns --fields 6 --image-size 200 --out DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import pandas as pd
from scipy import ndimage

from bsm_ml.calibrate.response import bootstrap_error
from bsm_ml.calibrate.shear_bias import bias, paired_bias_replicates
from bsm_ml.catalog import FLAGS, write_catalogue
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--fields", type=int, default=8)
    p.add_argument("--image-size", type=int, default=400)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--n-boot", type=int, default=500)
    p.add_argument("--shear", type=float, default=0.05,
                   help="|g| of the +-g pairs (g1 only); larger than the project's 0.01 for "
                        "precision on m from few fields (m's g^2 terms are ~0.3%% of m here)")
    p.add_argument("--out", default=None, help="directory for the three catalogues (Parquet)")
    p.add_argument("--from", dest="source", default=None,
                   help="re-analyse the catalogues an earlier run wrote with --out")
    args = p.parse_args(argv)

    cfg = SimConfig.from_dict({"setup": "ground", "image_size": args.image_size,
                               "layout": "random", "density_factor": 1.0, "shear": args.shear,
                               "shear_angle_deg": 0.0,
                               "variants": ["shear_sign", "rotation"], "psf_e1": 0.05,
                               "n_fields": args.fields, "seed": args.seed})
    masks = {fid: detector_mask((args.image_size,) * 2, np.random.default_rng([seed, 1]))
             for fid, seed, _ in cfg.field_configs()}
    if args.source:
        from bsm_ml.catalog import read_catalogue
        cats = {m: read_catalogue(f"{args.source}/{m}.parquet") for m in MODES}
        report(cats, masks, args, cpu=float("nan"))
        return 0
    cats = {m: [] for m in MODES}
    t0 = time.process_time()
    for fid, seed, fcfg in cfg.field_configs():
        exposures = simulate_field(fcfg, np.random.default_rng(seed), fid, seed=seed)
        mask = detector_mask(exposures[0].shape, np.random.default_rng([seed, 1]))
        for exp in exposures:
            junk = np.where(mask == 2, 5e4, 300.0 * np.random.default_rng(seed).standard_normal(
                exp.shape))
            masked = dataclasses.replace(exp, image=np.where(mask != 0, junk, exp.image),
                                         mask=mask, truth=None)
            for mode, config in MODES.items():
                e = exp if config is None else masked
                cats[mode].append(run(e, config=config, rng=exposure_rng(e, 0)))
    cpu = time.process_time() - t0
    cats = {m: pd.concat(c, ignore_index=True) for m, c in cats.items()}
    if args.out:
        from pathlib import Path
        Path(args.out).mkdir(parents=True, exist_ok=True)
        for m, c in cats.items():
            write_catalogue(c, Path(args.out) / f"{m}.parquet")
    report(cats, masks, args, cpu)
    return 0


def report(cats: dict, masks: dict, args, cpu: float) -> None:
    """Print the table of the module doc. ``unmasked_cut``: the unmasked catalogue with the
    interpolated run's MASKED_NEIGHBOUR radius applied to its own rows (same galaxies as far as
    the geometry goes), the reference in which the interpolation alone is tested."""
    radius = float(cats["interpolated"].mask_flag_radius_pix.iloc[0])
    ref = cats["unmasked"].copy()
    near = np.zeros(len(ref), dtype=bool)
    for fid, rows in ref.groupby("field_id").indices.items():
        near[rows] = masked_neighbour(masks[fid] != 0, ref.x.to_numpy()[rows],
                                      ref.y.to_numpy()[rows], radius)
    ref["flags"] = ref["flags"].to_numpy() | np.where(near, FLAGS["MASKED_NEIGHBOUR"], 0)
    cats = {**cats, "unmasked_cut": ref}
    rng = np.random.default_rng(0)
    res = {m: bias(c, n_boot=args.n_boot, rng=np.random.default_rng(1)) for m, c in cats.items()}
    reps = dict(zip(cats, paired_bias_replicates(list(cats.values()), b=None,
                                                 n_boot=args.n_boot, rng=rng)))
    n_ref = res["unmasked"].N
    area = np.mean([np.mean(ndimage.distance_transform_edt(m == 0) > radius)
                    for m in masks.values()])
    print(f"{args.fields} fields x 4 variants (g1 = +-{args.shear}), ground set-up "
          f"{args.image_size}^2 px; masked pixels {np.mean([(m != 0).mean() for m in masks.values()]):.1%}, "
          f"area beyond the flagging radius {radius:.1f} px: {area:.1%}; MetaDetection CPU "
          f"{cpu:.0f} s")
    print("frac: selected noshear rows / the unmasked run's; dm: paired difference of m from "
          "the reference row named")
    print(f"{'mode':13s} {'N sel':>6s} {'frac':>6s} {'m':>10s} {'+-':>8s} {'dm':>10s} "
          f"{'+-':>8s} {'ref':>13s} {'c1':>10s} {'+-':>8s}")
    for mode, r in res.items():
        against = "unmasked_cut" if mode == "interpolated" else "unmasked"
        dm = reps[mode]["m"] - reps[against]["m"]
        print(f"{mode:13s} {r.N:6d} {r.N / n_ref:6.3f} {r.m:10.2e} {r.m_err:8.1e} "
              f"{dm[0]:10.2e} {bootstrap_error(dm):8.1e} {against:>13s} {r.c1:10.2e} "
              f"{r.c1_err:8.1e}")


if __name__ == "__main__":
    raise SystemExit(main())
