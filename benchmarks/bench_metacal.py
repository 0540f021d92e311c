"""Throughput of MetaCalibration (5 types + noise fix) and sep detection, one core.

Euclid-like 1000 x 1000 exposure: 0.1" pixels, Airy 800 nm / 1.2 m / obscuration 0.3 (e1 = 0.05)
times the pixel, PSF image 5x oversampled (129^2 at 0.02"), noise mu = 27.7 (ZP 30), ~300
exponential galaxies. Cost does not depend on the content. Run:

    OMP_NUM_THREADS=1 python benchmarks/bench_metacal.py

Results are recorded in benchmarks/metacal.md.
"""

import cProfile
import os
import pstats
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import galsim  # noqa: E402
import numpy as np  # noqa: E402

from bsm_ml.exposure import Exposure  # noqa: E402
from bsm_ml.metadetect import MCAL_TYPES, MetacalOperator, detect, metacalibrate  # noqa: E402

PIX, PSF_SCALE, N = 0.1, 0.02, 1000


def euclid_exposure(seed=1, n=N, ngal=300):
    rng = np.random.default_rng(seed)
    airy = galsim.Airy(lam=800, diam=1.2, obscuration=0.3, scale_unit=galsim.arcsec)
    eff = galsim.Convolve(airy.shear(g1=0.05), galsim.Pixel(PIX))
    psf = eff.drawImage(nx=129, ny=129, scale=PSF_SCALE, method="no_pixel").array
    psf /= psf.sum()
    sigma = PIX * 10 ** (-0.4 * (27.7 - 30.0))
    image = galsim.ImageD(n, n, scale=PIX)
    for _ in range(ngal):
        mag = rng.uniform(20, 25)
        gal = galsim.Exponential(half_light_radius=rng.uniform(0.1, 0.5),
                                 flux=10 ** (-0.4 * (mag - 30))).shear(
            g1=rng.normal(0, 0.2), g2=rng.normal(0, 0.2))
        stamp = galsim.Convolve(gal, eff).drawImage(nx=64, ny=64, scale=PIX, method="no_pixel",
                                                    offset=rng.uniform(-0.5, 0.5, 2))
        stamp.setCenter(*rng.integers(32, n - 32, 2))
        bounds = stamp.bounds & image.bounds
        image[bounds] += stamp[bounds]
    pixels = image.array + rng.normal(0, sigma, (n, n))
    return Exposure(image=pixels, psf_image=psf, psf_pixel_scale=PSF_SCALE, pixel_scale=PIX,
                    variance=sigma**2, zero_point=30.0)


def best(fn, repeat=3):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def cells_time(exp, core, buffer, op, rng):
    """Metacal of every cell (core + 2 buffer) covering the exposure; returns seconds."""
    ncell = int(np.ceil(N / core)) ** 2
    size = core + 2 * buffer
    cell = Exposure(image=exp.image[:size, :size], psf_image=exp.psf_image,
                    psf_pixel_scale=PSF_SCALE, pixel_scale=PIX, zero_point=30.0, variance=exp.variance)
    metacalibrate(cell, rng=rng, operator=op)          # kernels for this cell shape
    t, _ = best(lambda: metacalibrate(cell, rng=rng, operator=op), 2)
    return t * ncell, ncell, size


def main():
    exp = euclid_exposure()
    rng = np.random.default_rng(2)
    print(f"exposure {exp.shape}, noise sigma {exp.noise_sigma:.3f}")
    rows = []
    for order in (5, 3):
        t_op, op = best(lambda order=order: MetacalOperator(exp.psf_image, PSF_SCALE, PIX,
                                                            spline_order=order), 1)
        t_first, _ = best(lambda op=op: metacalibrate(exp, rng=rng, operator=op), 1)
        t_whole, res = best(lambda op=op: metacalibrate(exp, rng=rng, operator=op), 2)
        prof = cProfile.Profile()
        prof.enable()
        metacalibrate(exp, rng=rng, operator=op)
        prof.disable()
        st = pstats.Stats(prof).stats
        fft = sum(v[2] for k, v in st.items() if "pocketfft" in k[2])
        interp = sum(v[2] for k, v in st.items() if "geometric_transform" in k[2])
        rng_t = sum(v[2] for k, v in st.items() if "standard_normal" in k[2])
        rows.append((f"fourier order {order}, whole image", t_whole, t_first + t_op))
        print(f"[order {order}] operator {t_op:.3f} s, first call (kernels) {t_first:.3f} s, "
              f"whole-image metacal {t_whole:.3f} s: FFTs {fft:.3f}, spline resampling "
              f"{interp:.3f}, noise draw {rng_t:.3f}, rest {t_whole - fft - interp - rng_t:.3f}")
        # In cells the buffer already isolates the core from the cyclic wrap: pad 8 suffices.
        op_cells = MetacalOperator(exp.psf_image, PSF_SCALE, PIX, spline_order=order, pad=8)
        for core in (128, 200, 256, 300):
            t, ncell, size = cells_time(exp, core, 32, op_cells, rng)
            rows.append((f"fourier order {order}, {ncell} cells {size}^2 (core {core}, pad 8)",
                         t, None))
            print(f"[order {order}] cells core {core} + 2x32 buffer: {ncell} x {size}^2 -> "
                  f"{t:.3f} s per exposure")
    t_gs, _ = best(lambda: metacalibrate(exp, rng=rng, method="galsim"), 1)
    rows.append(("galsim (10 drawImage, whole image)", t_gs, None))
    print(f"plain GalSim (10 drawImage calls, whole image): {t_gs:.3f} s")
    noise_only = Exposure(image=np.random.default_rng(3).normal(0, exp.noise_sigma, (N, N)),
                          psf_image=exp.psf_image, psf_pixel_scale=PSF_SCALE, pixel_scale=PIX,
                          zero_point=30.0, variance=exp.variance)
    noise_res = metacalibrate(noise_only, rng=rng, operator=op)
    print("noise rms of pure-noise metacal images / input sigma (docs/method.md 10):")
    for t in MCAL_TYPES:
        r = noise_res.images[t][50:-50, 50:-50].std() / exp.noise_sigma
        print(f"  {t}: rms/input {r:.3f}, predicted {np.sqrt(res.noise_variance[t]) / exp.noise_sigma:.3f}")
    t_det, cats = best(lambda: [detect(res.images[t], np.sqrt(res.noise_variance[t]),
                                       pixel_scale=PIX, zero_point=30.0) for t in MCAL_TYPES], 2)
    print(f"sep detection + photometry on the 5 images: {t_det:.3f} s "
          f"({[len(c) for c in cats]} detections)")
    print("\n| configuration | s per 1000^2 exposure |\n|---|---|")
    for name, t, _ in rows:
        print(f"| {name} | {t:.2f} |")
    print(f"| sep detection, 5 images | {t_det:.2f} |")


if __name__ == "__main__":
    main()
