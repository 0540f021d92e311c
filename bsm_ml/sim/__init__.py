"""Simulation stage: GalSim fields in matched variants -> Exposure (method.md section 6).

Simulate one field in Python::

    import numpy as np
    from bsm_ml.sim import SimConfig, simulate_field

    cfg = SimConfig.from_dict({"setup": "euclid", "image_size": 300, "n_fields": 1})
    field_id, seed, field_cfg = cfg.field_configs()[0]
    exposures = simulate_field(field_cfg, np.random.default_rng(seed), field_id, seed=seed)

or from the command line: ``bsm-ml simulate CONFIG.yaml -o DIR`` (``bsm_ml.sim.command``).
"""

from .config import SimConfig, field_seed
from .population import Population
from .psf import PSFSpec, effective_psf_image
from .scene import SETUPS, VARIANTS, Setup, exposure_id, simulate_field, variant_list

__all__ = ["SimConfig", "field_seed", "Population", "PSFSpec", "effective_psf_image", "SETUPS",
           "VARIANTS", "Setup", "exposure_id", "simulate_field", "variant_list"]
