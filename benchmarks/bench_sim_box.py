"""The FFT box of the galaxy stamps: GalSim's (at least 128 pixels) against ``fft_wrap_tolerance``.

One experiment field (default: round_airy_random, ``lens_positions=False``, f000002) is simulated
by ``simulate_field`` three ways, every matched variant:

- ``galsim_box``: the experiment's settings without ``fft_wrap_tolerance`` (GalSim's FFT box,
  the pixels of the code before the key existed, bit for bit);
- ``wrap_box``: with ``fft_wrap_tolerance`` (default 2.5e-5);
- ``reference``: with a tolerance of 1e-12, i.e. every box at least the stamp plus the 12.8"
  stamp cap (periodic copies beyond any stamp's reach), for the accuracy only.

Reported: the largest and rms pixel difference of the noiseless images (all variants) between
the codes and against the reference, in noise sigma; then the simulation's CPU seconds (with
noise, as an experiment runs it) of galsim_box and wrap_box alternated over ``--rounds``, after
one untimed simulation (Sersic tables built, as in a worker that has drawn many fields).

    python benchmarks/bench_sim_box.py [--experiment training/experiments/round_airy_random.yaml
        --label lens_positions=False --field 2 --tolerance 2.5e-5 --rounds 3]
"""

import argparse
import time

import numpy as np
import yaml

from bsm_ml.report.experiment import Experiment
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.scene import SETUPS, simulate_field


def field(sim: dict, index: int, tolerance):
    fid, seed, cfg = SimConfig.from_dict({**sim, "fft_wrap_tolerance": tolerance}
                                         ).field_configs()[index]
    return fid, seed, cfg


def simulate(sim, index, tolerance, noise=True):
    fid, seed, cfg = field(sim, index, tolerance)
    t = time.process_time()
    exposures = simulate_field(cfg, np.random.default_rng(seed), fid, seed=seed, noise=noise)
    return np.stack([e.image for e in exposures]), time.process_time() - t, cfg


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", default="training/experiments/round_airy_random.yaml")
    ap.add_argument("--label", default="lens_positions=False")
    ap.add_argument("--field", type=int, default=2)
    ap.add_argument("--tolerance", type=float, default=2.5e-5)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    exp = Experiment.from_dict(yaml.safe_load(open(args.experiment)))
    sim = {k: v for k, v in exp.sim_configs(False)[args.label].items()
           if k != "fft_wrap_tolerance"}

    images = {}
    for name, tol in (("galsim_box", None), ("wrap_box", args.tolerance),
                      ("reference", 1e-12)):
        images[name], cpu, cfg = simulate(sim, args.field, tol, noise=False)
        print(f"{name:>10}: noiseless simulation {cpu:.1f} CPU-s", flush=True)
    sigma = SETUPS[cfg.setup].noise_sigma(cfg.noise_factor)
    n_var = images["reference"].shape[0]
    print(f"field {args.field} of {args.experiment} [{args.label}]: {n_var} variants, "
          f"noise sigma {sigma:.4f}")
    for a, b in (("wrap_box", "galsim_box"), ("galsim_box", "reference"),
                 ("wrap_box", "reference")):
        d = (images[a] - images[b]) / sigma
        print(f"{a} - {b}: max |d| {np.abs(d).max():.2e} sigma, rms {np.sqrt((d**2).mean()):.2e}"
              f" sigma (per variant max {', '.join(f'{m:.2e}' for m in np.abs(d).reshape(n_var, -1).max(1))})")

    times = {"galsim_box": [], "wrap_box": []}
    for r in range(args.rounds):
        for name, tol in (("galsim_box", None), ("wrap_box", args.tolerance)):
            _, cpu, _ = simulate(sim, args.field, tol)
            times[name].append(cpu)
        ratio = times["wrap_box"][-1] / times["galsim_box"][-1]
        print(f"round {r + 1}: galsim_box {times['galsim_box'][-1]:.2f} CPU-s, wrap_box "
              f"{times['wrap_box'][-1]:.2f} CPU-s, ratio {ratio:.3f}", flush=True)
    print(f"mean: galsim_box {np.mean(times['galsim_box']):.2f}, wrap_box "
          f"{np.mean(times['wrap_box']):.2f} CPU-s per field simulation")


if __name__ == "__main__":
    main()
