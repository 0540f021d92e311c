"""Throughput of bsm_ml.measure.measure_stamps against a per-stamp Python loop.

Same inputs, same formulas (docs/method.md section 3), measured side by side in one run: 48 x 48
Euclid-like stamps (0.1" pixels, sigma_w = 0.2", s = 2 pixels) of noisy Sersic galaxies with
sub-pixel offsets, all quantities (centroid, chi, T, P^sm, P^sh, flux_w). CPU time is
``time.process_time`` (all threads), so the figure is stamps per CPU-second.

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python benchmarks/bench_measure.py
"""

from __future__ import annotations

import argparse
import time

import galsim
import numpy as np

from bsm_ml.measure import measure_stamps

PIXEL_SCALE, SIGMA_W, SIZE = 0.1, 0.2, 48


def make_stamps(n: int, rng: np.random.Generator) -> np.ndarray:
    """n noisy stamps built from 50 distinct GalSim galaxies (drawing is not what we time)."""
    psf = galsim.Airy(lam_over_diam=800e-9 / 1.2 * 206265, obscuration=0.3)
    protos = []
    for _ in range(50):
        gal = galsim.Sersic(n=rng.uniform(0.5, 4.0), half_light_radius=rng.uniform(0.1, 0.5),
                            flux=rng.uniform(200, 2000))
        gal = gal.shear(g1=rng.uniform(-0.3, 0.3), g2=rng.uniform(-0.3, 0.3))
        protos.append(galsim.Convolve(gal, psf).drawImage(
            nx=SIZE, ny=SIZE, scale=PIXEL_SCALE, offset=tuple(rng.uniform(-0.5, 0.5, 2)),
            dtype=np.float64).array)
    stamps = np.stack([protos[i] for i in rng.integers(0, 50, n)])
    return stamps + rng.normal(0.0, 1.0, stamps.shape)


def loop_measure(stamp: np.ndarray, s: float, tol: float = 0.01, max_iter: int = 200) -> dict:
    """The straightforward per-stamp version of the same formulas (the baseline)."""
    ny, nx = stamp.shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    xc, yc = (nx - 1) / 2.0, (ny - 1) / 2.0
    for _ in range(max_iter):
        w = np.exp(-((xx - xc) ** 2 + (yy - yc) ** 2) / (2 * s**2)) * stamp
        dx, dy = (w * (xx - xc)).sum() / w.sum(), (w * (yy - yc)).sum() / w.sum()
        xc, yc = xc + dx, yc + dy
        if np.hypot(dx, dy) < tol:
            break
    x, y = xx - xc, yy - yc
    r2 = x**2 + y**2
    wi = np.exp(-r2 / (2 * s**2)) * stamp
    w1, w2 = -wi / (2 * s**2), wi / (4 * s**4)          # W' I and W'' I
    eps = (x**2 - y**2, 2 * x * y)
    t = (wi * r2).sum()
    chi = np.array([(wi * eps[0]).sum() / t, (wi * eps[1]).sum() / t])
    psm, psh = np.empty((2, 2)), np.empty((2, 2))
    e_sm = np.array([(e * (2 * w1 + r2 * w2)).sum() / t for e in eps])
    e_sh = 2 * chi + np.array([(2 * w1 * r2 * e).sum() / t for e in eps])
    for a in range(2):
        for b in range(2):
            delta = 1.0 if a == b else 0.0
            x_sm = ((wi + 2 * r2 * w1) * delta + w2 * eps[a] * eps[b]).sum() / t
            x_sh = (2 * wi * r2 * delta + 2 * w1 * eps[a] * eps[b]).sum() / t
            psm[a, b] = x_sm - chi[a] * e_sm[b]
            psh[a, b] = x_sh - chi[a] * e_sh[b]
    t_pix2 = t / wi.sum()
    return {"x": xc, "y": yc, "chi1": chi[0], "chi2": chi[1], "T_pix2": t_pix2,
            "psm11": psm[0, 0], "psm22": psm[1, 1], "psm12": psm[0, 1], "psm21": psm[1, 0],
            "psh11": psh[0, 0], "psh22": psh[1, 1], "psh12": psh[0, 1], "psh21": psh[1, 0],
            "flux_w": wi.sum() / (1 - t_pix2 / (2 * s**2))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=4000, help="stamps for the vectorised run")
    parser.add_argument("--n-loop", type=int, default=1000, help="stamps for the loop run")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    stamps = make_stamps(args.n, rng)
    s = SIGMA_W / PIXEL_SCALE

    def best_time(fn, repeat):
        """Smallest CPU time of ``repeat`` runs (the machine is shared) and the last result."""
        times = []
        for _ in range(repeat):
            t0 = time.process_time()
            result = fn()
            times.append(time.process_time() - t0)
        return min(times), result

    t_vec, df = best_time(lambda: measure_stamps(stamps, pixel_scale=PIXEL_SCALE,
                                                 sigma_w_arcsec=SIGMA_W), args.repeat)
    t_vec_same, df_same = best_time(lambda: measure_stamps(
        stamps[:args.n_loop], pixel_scale=PIXEL_SCALE, sigma_w_arcsec=SIGMA_W), args.repeat)
    t_loop, rows = best_time(lambda: [loop_measure(st, s) for st in stamps[:args.n_loop]],
                             args.repeat)

    good = (df_same["flags"] == 0).to_numpy()
    worst = max(np.nanmax(np.abs(df_same[k].to_numpy()[good]
                                 - np.array([r[k] for r in rows])[good])
                          / np.nanmax(np.abs(df_same[k].to_numpy()[good])))
                for k in rows[0] if k not in ("x", "y"))
    print(f"stamps {SIZE}x{SIZE}, s = {s:g} px, flagged {int((df['flags'] != 0).sum())}/{args.n}")
    print(f"vectorised, {args.n} stamps: {args.n / t_vec:10.0f} stamps/CPU-s")
    print(f"vectorised, {args.n_loop} stamps: {args.n_loop / t_vec_same:10.0f} stamps/CPU-s")
    print(f"per-stamp loop, {args.n_loop} stamps: {args.n_loop / t_loop:10.0f} stamps/CPU-s")
    print(f"speed-up (same {args.n_loop} stamps): {t_loop / t_vec_same:.1f}x; "
          f"(large stack): {t_loop / args.n_loop / (t_vec / args.n):.1f}x")
    print(f"max |vectorised - loop| / max|value| over shape columns: {worst:.1e}")


if __name__ == "__main__":
    main()
