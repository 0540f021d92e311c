"""MetaDetection + KSB of this project against AnaCal, on the same pixels, one core each.

    python benchmarks/bench_peers.py [--size 1000] [--rounds 3] [--exposure FILE]
        [--checkout DIR ...] [--config JSON ...] [--no-anacal]

One Euclid-like exposure of the project's simulator (``bench_metadetect.euclid_exposure``: Airy,
eps = 0.1, random layout, full population) is written once to a FITS file (``--exposure FILE``
keeps it for later runs); every code then reads that file and runs on its pixels. Each code runs
in a worker process of its own with one thread (OMP/BLAS variables = 1 and threadpoolctl),
warmed up once (imports, kernels, caches), and the rounds alternate between the codes, so a
change of the machine's load hits them alike. Times are CPU seconds of the worker
(``time.process_time``) for one exposure, file reading excluded; the ratio per round is what to
trust on a shared machine.

Codes:

- the project, once per ``--checkout DIR`` (a source tree with ``bsm_ml/``; default: the one this
  script imports), running ``bsm_ml.metadetect.pipeline.run`` with its defaults: five catalogues
  (noshear, 1p, 1m, 2p, 2m), KSB moments, correlated-noise fix. Several checkouts compare code
  versions side by side (e.g. ``git archive COMMIT | tar -x -C DIR``); the catalogues of every
  checkout are compared with the first one's (rows per type, max |difference| of x, y, chi;
  for catalogues with other rows: how many rows are identical in every column, and how much of
  the selected weight, with the experiments' selection, lies in rows that are not). With
  ``--config JSON`` (repeatable: a ``MetadetectConfig`` mapping, e.g. '{"seed_snr_min": 7}'),
  every checkout runs once per config instead of with the defaults;
- AnaCal (``pip install 'bsm-ml[bench]'``): ``anacal.task.Task.process_image``, which detects,
  measures FPFS shapes with their analytic shear responses and the selection weight's response
  in one pass, with a pure-noise image for its renoising (the counterpart of the noise fix).
  Settings (not tuned): the detection/measurement kernel sigma = 0.2 arcsec (the project's
  weight width), peak S/N >= 5 (the project's seed threshold), thresholds omega_f = 0.218,
  omega_v = 0.011 (AnaCal's blended-galaxy example, defined at its reference zero point and
  rescaled by the Task to ours), 64-pixel stamps, 250-pixel cells with 80 pixels of overlap,
  FPFS at the detected centres without AnaCal's Gaussian model fit (``num_epochs=0,
  force_center=True``, as in its blended-galaxy example: the fit has no counterpart in the
  project and costs 4x the rest); the PSF is the stored effective PSF sampled at the image
  pixels.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def image_scale_psf(exposure, size: int = 64) -> np.ndarray:
    """The effective PSF at the image's pixels on a (size, size) array centred on pixel
    (size // 2, size // 2), unit sum (AnaCal's convention).

    The stored PSF is oversampled by an integer factor about its central pixel, and sampled at
    every factor-th pixel from the centre it is the image-scale drawing (``bsm_ml.sim.psf``).
    """
    factor = exposure.pixel_scale / exposure.psf_pixel_scale
    step = int(round(factor))
    if abs(factor - step) > 1e-9:
        raise ValueError(f"PSF oversampling {factor} is not an integer")
    p = exposure.psf_image
    cy, cx = p.shape[0] // 2, p.shape[1] // 2
    ky = min(cy // step, size // 2 - 1)
    kx = min(cx // step, size // 2 - 1)
    sub = p[cy - ky * step:cy + ky * step + 1:step, cx - kx * step:cx + kx * step + 1:step]
    out = np.zeros((size, size))
    out[size // 2 - ky:size // 2 + ky + 1, size // 2 - kx:size // 2 + kx + 1] = sub
    return out / out.sum()


class ProjectCode:
    """The project's MetaDetection + KSB, from whichever ``bsm_ml`` is on the path."""

    def __init__(self, exposure, catalogue_out=None, config=None):
        from bsm_ml.metadetect.pipeline import run
        self.run_md = run
        self.exposure = exposure
        self.catalogue_out = catalogue_out
        self.config = config

    def run(self) -> dict:
        cat = self.run_md(self.exposure, rng=np.random.default_rng(1), config=self.config)
        if self.catalogue_out:
            cat.to_parquet(self.catalogue_out)
            self.catalogue_out = None
        counts = cat["mcal_type"].value_counts()
        return {t: int(counts.get(t, 0)) for t in ("noshear", "1p", "1m", "2p", "2m")}


class AnaCalCode:
    """AnaCal's detection + FPFS shear + analytic responses (module docstring for settings)."""

    def __init__(self, exposure):
        import anacal
        self.anacal = anacal
        p = exposure.pixel_scale
        self.image = np.asarray(exposure.image, dtype=np.float32)
        self.psf = image_scale_psf(exposure, 64)
        self.variance = float(np.mean(exposure.variance))
        noise_rng = np.random.default_rng(2)
        self.noise = (noise_rng.standard_normal(self.image.shape)
                      * np.sqrt(self.variance)).astype(np.float32)
        self.task = anacal.task.Task(scale=p, sigma_arcsec=0.2, snr_peak_min=5.0,
                                     omega_f=0.218, omega_v=0.011, stamp_size=64,
                                     num_epochs=0, force_center=True,
                                     mag_zero=float(exposure.zero_point))
        ny, nx = self.image.shape
        self.cells = anacal.geometry.get_cell_list(img_nx=nx, img_ny=ny, cell_nx=250,
                                                   cell_ny=250, cell_overlap=80, scale=p)

    def run(self) -> dict:
        cat = self.task.process_image(self.image, self.psf, variance=self.variance,
                                      cell_list=self.cells, noise_array=self.noise)
        return {"all": int(len(cat)), "wsel>0": int(np.sum(cat["wsel"] > 0))}


def worker(args) -> None:
    """Serve timed runs: one line 'run' on stdin -> one JSON line on stdout."""
    from threadpoolctl import threadpool_limits

    from bsm_ml.exposure import read_exposure
    exposure = read_exposure(args.exposure)
    with threadpool_limits(1):
        code = AnaCalCode(exposure) if args.worker == "anacal" else ProjectCode(
            exposure, args.catalogue_out, json.loads(args.config[0]) if args.config else None)
        code.run()  # warm-up: imports, kernels, caches
        for line in sys.stdin:
            if line.strip() != "run":
                break
            t0 = time.process_time()
            counts = code.run()
            cpu = time.process_time() - t0
            print(json.dumps({"cpu_s": cpu, "counts": counts}), flush=True)


class Worker:
    def __init__(self, label, argv, env):
        self.label = label
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env)

    def run(self) -> dict:
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.label} died (exit {self.proc.wait()})")
        return json.loads(line)

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


#: The selection the experiments use (training/experiments/*.yaml: the default cuts with
#: ramps of 0.2 mag and 0.2 in ln S/N), for the selected weight of rows that differ.
EXPERIMENT_SELECTION = {"mag_ramp": 0.2, "snr_ramp": 0.2}


def differing_rows(a, b) -> str:
    """For catalogues with other rows: the rows identical in every column common to both
    (matched on mcal_type, x, y), and the selected weight (``EXPERIMENT_SELECTION``) of the
    rows that are not, in each."""
    from bsm_ml.calibrate.selection import Selection, selection_weight
    key = ["mcal_type", "x", "y"]
    columns = [c for c in a.columns if c in b.columns and c not in key]
    merged = a.merge(b, on=key, how="inner", suffixes=("_a", "_b"))
    same = np.ones(len(merged), dtype=bool)
    for c in columns:
        u, v = merged[f"{c}_a"], merged[f"{c}_b"]
        same &= ((u == v) | (u.isna() & v.isna())).to_numpy()
    identical = set(map(tuple, merged.loc[same, key].to_numpy()))
    selection = Selection(**EXPERIMENT_SELECTION)
    parts = []
    for cat in (a, b):
        w = selection_weight(cat, selection)
        kept = np.array([k in identical for k in map(tuple, cat[key].to_numpy())], dtype=bool)
        parts.append(f"{w[~kept].sum():.2f} of {w.sum():.2f}")
    return (f"other detections ({len(a)} against {len(b)} rows; {len(identical)} rows "
            f"identical in all {len(columns)} columns; selected weight in the other rows "
            + " against ".join(parts) + ")")


def compare_catalogues(reference, other) -> str:
    """Rows per type equal? Max |difference| of x, y, chi1, chi2 after sorting by position
    (:func:`differing_rows` otherwise)."""
    import pandas as pd
    a, b = pd.read_parquet(reference), pd.read_parquet(other)
    if len(a) != len(b) or (a["mcal_type"].value_counts().sort_index()
                            != b["mcal_type"].value_counts().sort_index()).any():
        return differing_rows(a, b)
    key = ["mcal_type", "y", "x"]
    a = a.sort_values(key).reset_index(drop=True)
    b = b.sort_values(key).reset_index(drop=True)
    diffs = {c: float(np.nanmax(np.abs(a[c].to_numpy() - b[c].to_numpy())))
             for c in ("x", "y", "chi1", "chi2")}
    flags = int((a["flags"] != b["flags"]).sum())
    return ("same rows per type; max |diff| " + ", ".join(f"{c} {v:.1e}" for c, v in diffs.items())
            + f"; {flags} rows with other flags")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=1000, help="exposure side in pixels")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--exposure", help="exposure FITS file: read if it exists, else simulated "
                    "and written there (default: a temporary file)")
    ap.add_argument("--checkout", action="append", default=None,
                    help="a source tree with bsm_ml/ (repeatable; default: this one)")
    ap.add_argument("--config", action="append", default=None,
                    help="a MetadetectConfig as JSON, e.g. '{\"seed_snr_min\": 7}' (repeatable: "
                         "every checkout runs once per config; default: the defaults)")
    ap.add_argument("--no-anacal", action="store_true", help="time the project only")
    ap.add_argument("--worker", choices=["project", "anacal"], help=argparse.SUPPRESS)
    ap.add_argument("--catalogue-out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    for config in args.config or []:
        try:
            from bsm_ml.metadetect.pipeline import MetadetectConfig
            MetadetectConfig.from_dict(json.loads(config))
        except (ValueError, TypeError) as exc:   # json's JSONDecodeError is a ValueError
            ap.error(f"--config {config!r}: {exc}")
    with tempfile.TemporaryDirectory(prefix="bench_peers_") as tmp:
        exposure_path = args.exposure or str(Path(tmp) / "exposure.fits")
        if not Path(exposure_path).exists():
            sys.path.insert(0, str(HERE))
            from bench_metadetect import euclid_exposure

            from bsm_ml.exposure import write_exposure
            exposure = euclid_exposure(args.size)
            write_exposure(exposure, exposure_path)
            print(f"exposure {args.size}x{args.size} written once to {exposure_path} "
                  f"({int(exposure.meta.get('n_galaxies', len(exposure.truth)))} galaxies)")
        workers, catalogues = [], []
        configs = args.config or [None]
        for checkout in args.checkout or [str(ROOT)]:
            env = {**os.environ, "PYTHONPATH": str(Path(checkout).resolve())}
            for config in configs:
                out = str(Path(tmp) / f"catalogue_{len(catalogues)}.parquet")
                catalogues.append(out)
                argv = [sys.executable, __file__, "--worker", "project", "--exposure",
                        exposure_path, "--catalogue-out", out]
                argv += ["--config", config] if config else []
                workers.append(Worker(f"project@{checkout}" + (f" {config}" if config else ""),
                                      argv, env))
        if not args.no_anacal:
            workers.append(Worker("anacal", [sys.executable, __file__, "--worker", "anacal",
                                             "--exposure", exposure_path], dict(os.environ)))
        results = {w.label: [] for w in workers}
        for r in range(args.rounds):
            for w in workers if r % 2 == 0 else workers[::-1]:
                results[w.label].append(w.run())
        for w in workers:
            w.close()
        labels = [w.label for w in workers]
        print(f"CPU-s per exposure, {args.rounds} rounds alternated, one thread each")
        for label in labels:
            times = [res["cpu_s"] for res in results[label]]
            print(f"  {label:40s} " + "  ".join(f"{t:6.2f}" for t in times)
                  + f"   detections {results[label][0]['counts']}")
        ref = labels[0]
        pairs = [(label, ref) for label in labels[1:len(catalogues)]]
        if not args.no_anacal:
            pairs += [(label, "anacal") for label in labels[:len(catalogues)]]
        for num, den in pairs:
            ratios = [a["cpu_s"] / b["cpu_s"] for a, b in zip(results[num], results[den])]
            print(f"  ratio {num} / {den}: " + "  ".join(f"{x:5.2f}" for x in ratios))
        for label, out in zip(labels[1:len(catalogues)], catalogues[1:]):
            print(f"  catalogue {label} vs {ref}: {compare_catalogues(catalogues[0], out)}")


if __name__ == "__main__":
    main()
