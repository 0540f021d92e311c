"""What recording a catalogue part's inputs costs against MetaDetection, on the same exposure.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_input_hash.py [--size 1000]
        [--repeat 5]

The seeded Euclid-like benchmark exposure of ``bench_metadetect.py`` is written as survey files
(``bsm_ml.survey.write_survey_products``: science, weight, mask and PSF FITS files) into a
temporary directory. Timed in one run, in CPU seconds: the record of its inputs
(``bsm_ml.metadetect.fingerprint.survey_inputs_record``: every file's size and SHA-256; the
minimum of ``--repeat`` runs, files in the page cache), and MetaDetection of the exposure read
from those files (``read_survey_exposure`` + ``metadetect.run``, once). A re-run pays the record
once more per finished exposure, to check it.
"""

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bsm_ml.metadetect.fingerprint import survey_inputs_record
from bsm_ml.metadetect.pipeline import run
from bsm_ml.sim import SimConfig, simulate_field
from bsm_ml.survey import SurveyInputs, read_survey_exposure, write_survey_products


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    cfg = SimConfig.from_dict({"setup": "euclid", "layout": "random", "image_size": args.size,
                               "psf_e1": 0.1, "variants": [], "n_fields": 1, "seed": 5})
    field_id, seed, fcfg = cfg.field_configs()[0]
    exposure = simulate_field(fcfg, np.random.default_rng(seed), field_id, seed=seed)[0]
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_survey_products(exposure, tmp)
        inputs = SurveyInputs(image=str(paths["sci"]), weight=str(paths["wht"]),
                              mask=str(paths["mask"]), psf=str(paths["psf"]), zp_key="ZP",
                              exposure_id=exposure.exposure_id)
        n_bytes = sum(os.path.getsize(p) for p in paths.values() if Path(p).exists())
        times = []
        for _ in range(args.repeat):
            t0 = time.process_time()
            survey_inputs_record(inputs)
            times.append(time.process_time() - t0)
        t0 = time.process_time()
        observed, _ = read_survey_exposure(inputs)
        cat = run(observed, config={"sigma_w_arcsec": 0.2}, rng=np.random.default_rng(1))
        t_md = time.process_time() - t0
    t_hash = min(times)
    print(f"{args.size} x {args.size} exposure, {n_bytes / 1e6:.1f} MB of survey files")
    print(f"inputs record (size + sha256 of every file): {1e3 * t_hash:.1f} CPU-ms "
          f"(min of {args.repeat}; max {1e3 * max(times):.1f}), "
          f"{n_bytes / t_hash / 1e9:.2f} GB per CPU-s")
    print(f"read + MetaDetection: {t_md:.2f} CPU-s ({len(cat)} rows)")
    print(f"record / MetaDetection: {t_hash / t_md:.2%}")


if __name__ == "__main__":
    main()
