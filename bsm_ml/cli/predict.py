"""The ``bsm-ml predict`` verb (docs/method.md 8).

    bsm-ml predict MODEL CAT -o CAT2

Applies a model to every row of CAT (all five mcal types) and writes CAT2 with ``b_sm_pred``,
``b_sm`` set to it, ``chi_corr1``, ``chi_corr2`` recomputed as ``chi_a - b_sm psm_aa p_a``
(section 3) and the CHI_OUT_OF_RANGE flag recomputed for them: the library's
``bsm_ml.surrogate.apply_model``.
"""

from __future__ import annotations

import sys

__all__ = ["add_arguments", "run"]


def add_arguments(parser):
    parser.add_argument("model", help="model file written by `bsm-ml train`")
    parser.add_argument("catalogue", help="catalogue (Parquet) to correct")
    parser.add_argument("-o", "--output", required=True, help="corrected catalogue to write")


def run(args) -> int:
    import numpy as np

    from bsm_ml.catalog import read_catalogue, write_catalogue
    from bsm_ml.surrogate import apply_model, load
    from bsm_ml.surrogate.features import CHI_PAR_FEATURES
    model = load(args.model)
    cat = read_catalogue(args.catalogue)
    chi_par = [f for f in model.features_ if f in CHI_PAR_FEATURES]
    if chi_par:
        print(f"warning: {args.model} is a simulation-mode model with the feature(s) "
              f"{', '.join(chi_par)}: its b depends on each galaxy's own polarisation along the "
              "PSF and was learned from simulation truth; on a catalogue it is only as right as "
              "the simulations are, and on observed data there is no truth to check it "
              "(docs/method.md 8)", file=sys.stderr)
    out = apply_model(model, cat)
    write_catalogue(out, args.output)
    finite = np.isfinite(out["b_sm_pred"].to_numpy(np.float64))
    mean = (f"{out['b_sm_pred'][finite].mean():.4f}" if finite.any() else
            "undefined (no row has finite features)")
    print(f"b_sm for {len(out)} rows -> {args.output} (b mean {mean}; {int((~finite).sum())} "
          f"rows NaN: non-finite features)", file=sys.stdout)
    return 0
