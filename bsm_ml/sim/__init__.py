"""Simulation stage: GalSim fields in matched variants -> Exposure (docs/method.md section 6).

Simulate one field in Python::

    import numpy as np
    from bsm_ml.sim import SimConfig, simulate_field

    cfg = SimConfig.from_dict({"setup": "euclid", "image_size": 300, "n_fields": 1})
    field_id, seed, field_cfg = cfg.field_configs()[0]
    exposures = simulate_field(field_cfg, np.random.default_rng(seed), field_id, seed=seed)

or from the command line: ``bsm-ml simulate CONFIG.yaml -o DIR`` (``bsm_ml.sim.runner``).
"""

import importlib

# Names are loaded on first use (PEP 562) so that the CLI can import bsm_ml.sim.runner without
# paying for GalSim.
_WHERE = {"SimConfig": "config", "field_seed": "config", "Population": "population",
          "PSFSpec": "psf", "effective_psf_image": "psf", "SETUPS": "scene",
          "VARIANTS": "scene", "Setup": "scene", "exposure_id": "scene",
          "simulate_field": "scene", "variant_list": "scene"}

__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
