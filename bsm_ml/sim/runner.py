"""A simulation run into a directory (``bsm-ml simulate``, ``bsm_ml.cli.simulate``): FITS
exposures, their truth and the resolved config from a SimConfig.

``run_simulation(cfg, DIR)`` writes into DIR:

- ``{exposure_id}.fits``, one per exposure (``Exposure.write``: atomic, so an existing file is a
  finished exposure and a re-run skips it);
- ``truth.parquet``: the truth tables of all exposures with ``exposure_id`` and ``field_id``,
  rebuilt from the FITS files at the end (atomically);
- ``config_resolved.yaml``: the config and every field's resolved values. A re-run into a DIR
  whose resolved config differs is refused rather than mixing two runs;
- with ``--survey-products``, ``survey/{exposure_id}_{sci,wht,mask,psf}.fits``: each exposure as
  a survey hands it over (``bsm_ml.survey.write_survey_products``: science image with the WCS
  and ZP in its header, inverse-variance weight, bit mask, PSF image with PIXSCALE; with a
  varying PSF also ``{exposure_id}.psf``, its PSFEx model), for
  ``bsm-ml metadetect --image ...`` (docs/survey.md). In a subdirectory, so that ``bsm-ml
  metadetect DIR`` does not take them for exposures. A re-run with the option writes those
  still missing.

Fields are the work units, mapped by ``bsm_ml.parallel.map_units`` over local processes or
Dask workers; every field has its own seed (``config.field_seed``), so the files do not depend
on the back-end or the number of workers.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from bsm_ml.atomic import atomic_path, write_text_atomic

# GalSim and the stage's modules are imported inside the functions: ``bsm-ml simulate``
# imports this module to build its parser, and ``--help`` should not pay for GalSim.

__all__ = ["run_simulation", "write_truth_table", "default_config_path", "SURVEY_DIR"]

#: Subdirectory of a simulate output holding the survey-style products.
SURVEY_DIR = "survey"


def default_config_path() -> Path:
    return Path(str(resources.files("bsm_ml") / "configs" / "default.yaml"))


def _field_exposure_ids(field_id, cfg) -> list[str]:
    from .scene import exposure_id, variant_list

    return [exposure_id(field_id, *v) for v in variant_list(cfg.variants)]


def _simulate_and_write(unit) -> list[str]:
    """Worker: simulate one field ``(field_id, seed, cfg, out_dir)``, write the exposures not
    yet on disk."""
    import numpy as np

    from ..survey import write_survey_products
    from .scene import simulate_field

    field_id, seed, cfg, out_dir, survey_products = unit
    out_dir = Path(out_dir)
    written = []
    for exp in simulate_field(cfg, np.random.default_rng(seed), field_id, seed=seed):
        path = out_dir / f"{exp.exposure_id}.fits"
        if not path.exists():
            if survey_products:
                write_survey_products(exp, out_dir / SURVEY_DIR)
            exp.write(path)
            written.append(exp.exposure_id)
    return written


def _same_run(old, new, defaults: dict) -> bool:
    """Whether a directory's ``config_resolved.yaml`` (``old``) describes the run ``new``.

    A key that ``old`` lacks matches when ``new`` has its default there: a config key added to
    the code with a default that keeps the old pixels must not orphan directories written
    before it existed."""
    def same(a, b):
        if isinstance(a, dict) and isinstance(b, dict):
            missing = b.keys() - a.keys()
            return (a.keys() <= b.keys()
                    and all(k in defaults and b[k] == defaults[k] for k in missing)
                    and all(same(a[k], b[k]) for k in a))
        if isinstance(a, list) and isinstance(b, list):
            return len(a) == len(b) and all(map(same, a, b))
        return a == b

    return same(old, new)


def run_simulation(cfg, out_dir, jobs: int = 1, progress: bool = True, backend: str = "local",
                   scheduler: str | None = None, survey_products: bool = False) -> int:
    """Simulate every field of ``cfg`` (a SimConfig) into ``out_dir``; returns the number of
    exposures there.

    Exposures already in ``out_dir`` are kept (resumption); see the module doc. ``jobs``,
    ``backend`` and ``scheduler`` are those of ``bsm_ml.parallel.map_units``;
    ``survey_products`` also writes the survey-style files (module doc).
    """
    import yaml
    from tqdm import tqdm

    from ..parallel import map_units

    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    resolved = cfg.resolved_dict()
    text = yaml.safe_dump(resolved, sort_keys=False)
    cfg_path = out_dir / "config_resolved.yaml"
    if cfg_path.exists():
        defaults = yaml.safe_load(yaml.safe_dump(type(cfg)().to_dict()))
        if not _same_run(yaml.safe_load(cfg_path.read_text()), yaml.safe_load(text), defaults):
            raise ValueError(f"{out_dir}: holds a run with a different config "
                             f"({cfg_path}); use a new output directory")
    else:
        write_text_atomic(cfg_path, text)

    fields = cfg.field_configs()
    # An absolute path: Dask workers on other hosts need not share this working directory.
    todo = [(fid, seed, fcfg, str(out_dir.resolve()), survey_products)
            for fid, seed, fcfg in fields
            if not all((out_dir / f"{e}.fits").exists() for e in _field_exposure_ids(fid, fcfg))]
    bar = tqdm(total=len(fields), initial=len(fields) - len(todo), unit="field",
               desc="simulate", disable=not progress)
    for _ in map_units(_simulate_and_write, todo, jobs=jobs, backend=backend,
                       scheduler=scheduler):
        bar.update()
    bar.close()

    ids = [(fid, e) for fid, _, fcfg in fields for e in _field_exposure_ids(fid, fcfg)]
    if survey_products:
        # Exposures of an earlier run without the option: write theirs from the files.
        from ..exposure import read_exposure
        from ..survey import survey_product_paths, write_survey_products
        for _, eid in ids:
            paths = survey_product_paths(out_dir / SURVEY_DIR, eid)
            if not all(paths[k].exists() for k in ("sci", "wht", "mask", "psf")):
                write_survey_products(read_exposure(out_dir / f"{eid}.fits"),
                                      out_dir / SURVEY_DIR)
    write_truth_table(out_dir, ids)
    return len(ids)


def write_truth_table(out_dir, ids) -> Path:
    """Concatenate the TRUTH HDUs of the exposures ``ids`` [(field_id, exposure_id)] into
    ``out_dir/truth.parquet`` (atomically)."""
    import pandas as pd
    from astropy.io import fits
    from astropy.table import Table

    from ..exposure import ExposureError

    parts = []
    for fid, eid in ids:
        path = Path(out_dir) / f"{eid}.fits"
        try:
            with fits.open(path, memmap=False) as hdul:
                table = Table.read(hdul["TRUTH"]).to_pandas()
        except (OSError, KeyError, ValueError) as err:
            raise ExposureError(f"{path}: cannot read its TRUTH table ({err})") from err
        table.insert(0, "field_id", fid)
        table.insert(0, "exposure_id", eid)
        parts.append(table)
    truth = pd.concat(parts, ignore_index=True)
    path = Path(out_dir) / "truth.parquet"
    with atomic_path(path) as tmp:
        truth.to_parquet(tmp, index=False)
    return path


