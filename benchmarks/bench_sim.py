"""Simulation throughput and accuracy: stamp drawing (bsm_ml.sim.scene) against the naive way.

A Euclid-like field (1000 x 1000 pixels of 0.1", Airy PSF with e1 = 0.05, random layout with the
full population down to m = 29) is drawn three ways:

- fast: ``scene.draw_galaxies`` (per-galaxy stamps sized by the PSF-wing bound, cached Sersic
  tables, GSPARAMS_TIERS by flux), timed on the whole field;
- naive: ``galsim.Convolve(galaxy, psf).drawImage(full image, add_to_image=True)`` per galaxy
  with GalSim's default settings, timed on a random subset (it is ~100x slower);
- reference: the naive way with tight settings (folding_threshold 5e-4, maxk_threshold 1e-6,
  kvalue_accuracy 1e-7), on the accuracy subset (the random subset plus the brightest
  galaxies, where truncation and aliasing errors are largest).

Reported: galaxies per CPU-second for fast and naive, and the maximum pixel difference of the
fast and the naive drawings from the reference on the accuracy subset, in units of the noise
sigma. Run:  python benchmarks/bench_sim.py [--n-naive 60 --n-bright 15]
"""

import argparse
import time

import galsim
import numpy as np

from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.population import Population
from bsm_ml.sim.scene import (
    GSPARAMS_TIERS,
    SERSIC_TRUNC,
    SETUPS,
    draw_galaxies,
    field_layout,
    stamp_half_widths,
)

TIGHT = galsim.GSParams(folding_threshold=5e-4, maxk_threshold=1e-6, kvalue_accuracy=1e-7,
                        maximum_fft_size=32768)


def naive(gals, shape, psf, scale, gsparams=None):
    image = galsim.ImageD(shape[1], shape[0], xmin=0, ymin=0, scale=scale)
    for g in gals.itertuples():
        gal = galsim.Sersic(g.sersic_n, half_light_radius=g.r_half_arcsec,
                            trunc=SERSIC_TRUNC * g.r_half_arcsec, flux=g.flux, gsparams=gsparams)
        gal = gal.shear(g1=g.e1_int, g2=g.e2_int).shear(g1=0.01, g2=0.0)
        galsim.Convolve(gal, psf, gsparams=gsparams).drawImage(
            image=image, center=galsim.PositionD(g.x, g.y), add_to_image=True, method="auto")
    return image.array


def cpu(f, *args, **kw):
    t = time.process_time()
    out = f(*args, **kw)
    return out, time.process_time() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--n-naive", type=int, default=60)
    ap.add_argument("--n-bright", type=int, default=15)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    setup = SETUPS["euclid"]
    cfg = SimConfig.from_dict({"image_size": args.size, "layout": "random", "n_fields": 1,
                               "psf_e1": 0.05, "psf_e2": 0.0}).field_configs()[0][2]
    rng = np.random.default_rng(args.seed)
    gals = field_layout(cfg, setup, Population(), rng)
    shape = (args.size, args.size)
    sigma = setup.noise_sigma()
    spec = setup.psf.__class__("airy", e1=0.05)
    psf_fast, psf_default, psf_tight = (spec.galsim(gs) for gs in (None, None, TIGHT))
    p = setup.pixel_scale

    # Fast, whole field (stamp sizing included in the timing). The Sersic tables are built
    # first and timed separately: each worker process builds them once (80 indices) and reuses
    # them for every field it draws.
    from bsm_ml.sim.scene import unit_sersic
    t0 = time.process_time()
    for n in Population().sersic_grid():
        for _, gs in GSPARAMS_TIERS:
            galsim.Convolve(unit_sersic(n, gs), psf_fast.withGSParams(gs)).drawImage(
                nx=9, ny=9, scale=p)
    t_tables = time.process_time() - t0
    (half, fast_img), t_fast = cpu(lambda: (h := stamp_half_widths(
        gals, spec, p, sigma, setup.max_stamp_radius_arcsec, 0.01),
        draw_galaxies(shape, gals, h, psf_fast, p, sigma, shear=(0.01, 0.0))))

    sub_idx = rng.choice(len(gals), size=min(args.n_naive, len(gals)), replace=False)
    bright_idx = np.argsort(gals["flux"].to_numpy())[::-1][:args.n_bright]
    sub = gals.iloc[sub_idx]
    acc_idx = np.unique(np.concatenate([sub_idx, bright_idx]))
    acc = gals.iloc[acc_idx]

    _, t_naive = cpu(naive, sub, shape, psf_default, p)
    ref, t_ref = cpu(naive, acc, shape, psf_tight, p, TIGHT)
    naive_acc = naive(acc, shape, psf_default, p)
    fast_acc = draw_galaxies(shape, acc, half[acc_idx], psf_fast, p, sigma, shear=(0.01, 0.0))

    rate_fast = len(gals) / t_fast
    rate_naive = len(sub) / t_naive
    print(f"field: {args.size}x{args.size} px of {p}\", {len(gals)} galaxies (m 20-29), "
          f"noise sigma {sigma:.4f}")
    print(f"fast  : {rate_fast:8.1f} galaxies / CPU-s  ({t_fast:.1f} CPU-s for the field)")
    print(f"naive : {rate_naive:8.2f} galaxies / CPU-s  ({len(sub)} random galaxies, "
          f"{t_naive:.1f} CPU-s)")
    print(f"speed-up: {rate_fast / rate_naive:.0f}x   (one-off Sersic tables per process: "
          f"{t_tables:.1f} CPU-s)")
    print(f"accuracy subset: {len(acc)} galaxies (random + {args.n_bright} brightest, "
          f"m >= {gals['mag'].min():.2f}); reference {t_ref:.0f} CPU-s")
    print(f"max |fast  - reference| = {np.abs(fast_acc - ref).max() / sigma:.2e} sigma")
    print(f"max |naive - reference| = {np.abs(naive_acc - ref).max() / sigma:.2e} sigma")
    print(f"stamp half-widths: median {np.median(half):.0f} px, max {half.max()} px")


if __name__ == "__main__":
    main()
