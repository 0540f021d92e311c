"""The star cut on m and c: the same simulated fields without stars, with stars, and with
stars rejected by the size cut (``Selection(reject_stars=True)``; docs/method.md 12) or by the
cut in units of the size's noise error (``star_cut="size_sigma"``; docs/method.md 5.8).

Stars are drawn after the galaxies and the noise (``bsm_ml.sim.scene.field_stars``), so the
fields with and without stars share every galaxy and noise pixel, and the four estimates

    (a) no stars, (b) no stars + cut, (c) stars, (d) stars + cut,
    (e) no stars + sigma cut, (f) stars + sigma cut

are resampled with the same field counts: their differences get paired errors
(``bsm_ml.calibrate.paired_bias_replicates``). Detections are matched to the truth only to
count the stars in the selected sample (diagnostics; the estimators never match).

    python training/diagnostics/star_cut.py --setup euclid --n-fields 12 --image-size 500

``--save DIR`` writes the two catalogues as Parquet, ``--load DIR`` analyses saved ones again
(other cuts) without simulating. ``--stars-only`` simulates the star fields with the galaxy
grid spaced wider than the field (no galaxy light near the stars) and prints only the stars'
size statistics: the noise of the size without neighbours, detected or not.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from bsm_ml.calibrate import Selection, paired_bias_replicates, select
from bsm_ml.catalog import (
    STAR_N_SIGMA,
    STAR_SIZE_FLOOR,
    STAR_T_RATIO_MAX,
    nearest_neighbour_arcsec,
    point_source,
    size_excess_sigma,
    star_candidate,
)
from bsm_ml.metadetect.pipeline import exposure_rng
from bsm_ml.metadetect.pipeline import run as metadetect
from bsm_ml.sim import SimConfig, simulate_field


def _is_star(cat: pd.DataFrame, truth: pd.DataFrame, radius_pix: float = 1.5) -> np.ndarray:
    if "star" not in truth or not len(cat):
        return np.zeros(len(cat), bool)
    d, j = cKDTree(truth[["x", "y"]].to_numpy()).query(cat[["x", "y"]].to_numpy())
    return truth["star"].to_numpy(bool)[j] & (d < radius_pix)


#: Galaxy grid step of ``--stars-only`` (arcsec): wider than any field here, so no galaxy.
STARS_ONLY_GRID_ARCSEC = 1000.0


def catalogues(config: dict, densities):
    """The catalogues of the same fields with each of the star ``densities`` (per arcmin^2)."""
    out = []
    for density in densities:
        cfg = SimConfig.from_dict({**config, "star_density_arcmin2": density})
        parts = []
        for fid, seed, fcfg in cfg.field_configs():
            for e in simulate_field(fcfg, np.random.default_rng(seed), fid, seed=seed):
                cat = metadetect(e, rng=exposure_rng(e, seed))
                parts.append(cat.assign(is_star=_is_star(cat, e.truth)))
        out.append(pd.concat(parts, ignore_index=True))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--setup", default="euclid")
    p.add_argument("--n-fields", type=int, default=12)
    p.add_argument("--image-size", type=int, default=500)
    p.add_argument("--star-density", type=float, default=20.0, help="stars per arcmin^2")
    p.add_argument("--seed", type=int, default=31)
    p.add_argument("--n-boot", type=int, default=500)
    p.add_argument("--star-t-ratio-max", type=float, default=STAR_T_RATIO_MAX,
                   help=f"the size cut (default {STAR_T_RATIO_MAX})")
    p.add_argument("--star-n-sigma", type=float, default=STAR_N_SIGMA,
                   help=f"threshold of the sigma cut (default {STAR_N_SIGMA})")
    p.add_argument("--star-size-floor", type=float, default=STAR_SIZE_FLOOR,
                   help=f"floor of the sigma cut (default {STAR_SIZE_FLOOR})")
    p.add_argument("--save", type=Path, help="write the two catalogues to this directory")
    p.add_argument("--load", type=Path, help="read the two catalogues from this directory")
    p.add_argument("--stars-only", action="store_true",
                   help="fields without galaxies: the stars' size statistics only")
    args = p.parse_args(argv)
    t0 = time.process_time()
    config = {"setup": args.setup, "image_size": args.image_size, "n_fields": args.n_fields,
              "seed": args.seed, "variants": ["shear_sign", "rotation"]}
    if args.stars_only:
        (starry,) = catalogues({**config, "grid_spacing_arcsec": STARS_ONLY_GRID_ARCSEC},
                               (args.star_density,))
        print(f"{args.setup}, {args.n_fields} fields of {args.image_size}^2 pixels x 4 variants, "
              f"stars {args.star_density}/arcmin^2, no galaxies")
        star_statistics(starry)
        print(f"CPU time {time.process_time() - t0:.0f} s")
        return 0
    names = ("no_stars.parquet", "stars.parquet")
    if args.load:
        plain, starry = (pd.read_parquet(args.load / n) for n in names)
    else:
        plain, starry = catalogues(config, (0.0, args.star_density))
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
        for n, c in zip(names, (plain, starry)):
            c.to_parquet(args.save / n)
    cut = args.star_t_ratio_max

    def sigma_cut(c):
        return c[~point_source(c, n_sigma=args.star_n_sigma, floor=args.star_size_floor)]

    cats = {"(a) no stars": plain,
            "(b) no stars, cut": plain[~star_candidate(plain, t_ratio_max=cut)],
            "(c) stars": starry, "(d) stars, cut": starry[~star_candidate(starry, t_ratio_max=cut)],
            "(e) no stars, sigma": sigma_cut(plain), "(f) stars, sigma": sigma_cut(starry)}
    sel = Selection()
    reps = paired_bias_replicates(list(cats.values()), b=None, selection=sel,
                                  n_boot=args.n_boot, rng=np.random.default_rng(args.seed))

    def err(x):
        return 0.5 * np.subtract(*np.nanpercentile(x[1:], [84.135, 15.865]))

    print(f"{args.setup}, {args.n_fields} fields of {args.image_size}^2 pixels x 4 variants, "
          f"stars {args.star_density}/arcmin^2; cut T_ratio < {cut}; sigma cut T_ratio < 1 + "
          f"{args.star_size_floor} + {args.star_n_sigma} sigma(T_ratio); selection "
          f"{sel.to_dict()}")
    print(f"{'':20s} {'N':>6s} {'stars':>6s} {'m':>10s} {'err':>8s} {'m-m(a)':>10s} "
          f"{'err':>8s} {'c1':>10s} {'err':>8s} {'c1-c1(a)':>10s} {'err':>8s}")
    ref = reps[0]
    for (name, cat), r in zip(cats.items(), reps):
        ns = cat[(cat.mcal_type == "noshear") & select(cat, sel)]
        print(f"{name:20s} {len(ns):6d} {int(ns.is_star.sum()):6d} {r['m'][0]:10.3e} "
              f"{err(r['m']):8.1e} {r['m'][0] - ref['m'][0]:10.3e} {err(r['m'] - ref['m']):8.1e} "
              f"{r['c1'][0]:10.3e} {err(r['c1']):8.1e} {r['c1'][0] - ref['c1'][0]:10.3e} "
              f"{err(r['c1'] - ref['c1']):8.1e}")
    star_statistics(starry)
    print(f"CPU time {time.process_time() - t0:.0f} s")
    return 0


def star_statistics(starry: pd.DataFrame) -> None:
    """Print T_ratio and (T_ratio - 1) / sigma(T_ratio) of the selected noshear stars and
    galaxies, and of the stars by snr_w, isolated or not."""
    ns = starry[(starry.mcal_type == "noshear") & select(starry, Selection())]
    t = ns["T_pix2"] / ns["psf_T_pix2"]
    for name, g in ((" stars", t[ns.is_star]), (" galaxies", t[~ns.is_star])):
        if len(g) == 0:
            continue
        print(f"T_ratio of selected{name}: n = {len(g)}, percentiles 1/5/50/95/99 = "
              f"{np.round(np.percentile(g, [1, 5, 50, 95, 99]), 3).tolist()}")
    z = size_excess_sigma(ns)
    for name, keep in ((" stars", ns.is_star.to_numpy()), (" galaxies", ~ns.is_star.to_numpy())):
        zs = z[keep]
        if len(zs) == 0:
            continue
        print(f"(T_ratio - 1) / sigma of selected{name}: mean {np.mean(zs):.3f}, std "
              f"{np.std(zs):.3f}, median {np.median(zs):.3f}, percentiles 1/5/50/95/99 = "
              f"{np.round(np.percentile(zs, [1, 5, 50, 95, 99]), 2).tolist()}")
    snr = ns["snr_w"].to_numpy()
    # Isolated stars (no other detection within 3") separate the noise from blends.
    isolated = nearest_neighbour_arcsec(starry)[ns.index.to_numpy()] > 3.0
    for lo, hi in ((10, 30), (30, 100), (100, np.inf)):
        for name, near in (("", np.ones(len(ns), bool)), (", isolated", isolated),
                           (", neighbour within 3\"", ~isolated)):
            zs = z[ns.is_star.to_numpy() & (snr > lo) & (snr <= hi) & near]
            if len(zs) > 2:
                p16, p50, p84 = np.percentile(zs, [15.865, 50, 84.135])
                print(f"  stars with {lo} < snr_w <= {hi}{name}: n = {len(zs)}, mean "
                      f"{np.mean(zs):.3f}, std {np.std(zs):.3f}, median {p50:.3f}, "
                      f"(p84 - p16) / 2 {0.5 * (p84 - p16):.3f}")


if __name__ == "__main__":
    raise SystemExit(main())
