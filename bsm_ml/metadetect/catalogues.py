"""One exposure's MetaDetection catalogue as a part of a resumable catalogue directory (the
library side of ``bsm-ml metadetect``, whose options are in ``bsm_ml.cli.metadetect``).

``find_exposures`` lists the inputs, ``prepare_output`` records (or checks) the settings beside
the parts, ``resume_plan`` decides which exposures a re-run does (those without a part, and
those whose inputs changed since their part was written: an error unless asked to redo them;
``bsm_ml.metadetect.fingerprint``), ``process_exposure_file`` / ``measure_exposure`` measure
one exposure into ``part_path(out, exposure)``, written atomically with the record of its
inputs (``process_survey_inputs`` the same for one exposure of survey files, a manifest row);
``resolve_sigma_w`` is the weight-width rule.
"""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from bsm_ml.atomic import write_text_atomic
from bsm_ml.catalog import write_catalogue
from bsm_ml.exposure import read_exposure
from bsm_ml.metadetect.fingerprint import (
    INPUTS_KEY,
    exposure_file_inputs,
    file_sha256,
    input_changes,
    missing_files,
    read_inputs_record,
    survey_inputs_record,
)
from bsm_ml.metadetect.pipeline import (
    MetadetectConfig,
    exposure_rng,
    flag_radius_pix,
    weight_width,
)
from bsm_ml.metadetect.pipeline import run as metadetect_exposure

__all__ = ["part_path", "find_exposures", "prepare_output", "file_sha256", "SETTINGS_FILE",
           "resolve_sigma_w", "measure_exposure", "process_exposure_file",
           "process_survey_inputs", "resume_plan"]

def resolve_sigma_w(exposure, option, config_value) -> tuple[float, str | None]:
    """The weight width (arcsec) for an exposure, and a note when a rule chose it.

    ``option`` (--sigma-w: a number or 'auto') first, then the config's ``sigma_w_arcsec``,
    then the exposure's ``meta['sigma_w_arcsec']`` (header BSM SIGMA_W_ARCSEC); none of them is
    an ExposureError: there is no default for foreign data (the rule of
    ``bsm_ml.metadetect.pipeline.weight_width``, which ``run()`` applies too).
    """
    if option is not None and str(option).lower() != "auto":
        try:
            option = float(option)
        except ValueError:
            raise ValueError(f"--sigma-w must be a number of arcsec or 'auto', got "
                             f"{option!r}") from None
        if not 0 < option < float("inf"):
            raise ValueError(f"--sigma-w must be a positive finite number, got {option!r}")
    return weight_width(exposure, option if option is not None else config_value)


#: The file beside the parts that records the settings they were made with.
SETTINGS_FILE = "metadetect_settings.yaml"


def _differences(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]


def prepare_output(out: Path, settings: dict, overwrite: bool = False) -> None:
    """Create ``out`` and record ``settings`` there, or check them against the record of an
    earlier run into the same directory (a ValueError naming what differs, unless
    ``overwrite``, which deletes that run's parts first). A record without parts (an earlier
    run that failed before finishing an exposure) has nothing to mix with: it is replaced."""
    record = out / SETTINGS_FILE
    parts = sorted(out.glob("part-*.parquet")) if out.is_dir() else []
    if parts:
        old = yaml.safe_load(record.read_text()) if record.exists() else None
        if old != settings:
            if not overwrite:
                what = ("; ".join(_differences(old, settings)) if isinstance(old, dict)
                        else f"its {len(parts)} part(s) have no record of their settings")
                raise ValueError(f"{out}: holds catalogue parts made with other settings "
                                 f"({what}); use a new output or --overwrite")
            for part in parts:
                part.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(record, yaml.safe_dump(settings, sort_keys=True))


def find_exposures(inputs) -> list[Path]:
    """The exposure files named by ``inputs`` (files, or directories searched for *.fits)."""
    files = []
    for item in inputs:
        item = Path(item)
        if item.is_dir():
            files.extend(sorted(item.glob("*.fits")))
        elif item.exists():
            files.append(item)
        else:
            raise FileNotFoundError(f"{item}: no such file or directory")
    if not files:
        raise FileNotFoundError(f"no exposure files (*.fits) in {[str(i) for i in inputs]}")
    return files


def part_path(out_dir: Path, exposure_file: Path) -> Path:
    safe = re.sub(r"[^A-Za-z0-9_.+-]", "_", exposure_file.stem)
    return Path(out_dir) / f"part-{safe}.parquet"


def resume_plan(units, redo_changed: bool = False) -> tuple[list[int], list[str]]:
    """Which units a re-run into a catalogue directory does: (their indices, notes to print).

    ``units``: (name, part, record) per exposure, ``record`` a callable returning the record
    of the exposure's inputs now (``fingerprint.exposure_file_inputs``,
    ``survey_inputs_record``; called only for an exposure whose part exists, since it hashes
    the files). An exposure without a part is done; one whose part records other inputs
    (``fingerprint.input_changes``) is a ValueError naming it and what changed (one line per
    exposure), unless ``redo_changed``: then it is redone, its new part replacing the old one
    atomically (the old part stays if the redo fails). A part written without a record
    (before 2026-12-17) cannot be checked, nor one whose input files no longer exist (archived
    or deleted after processing; the values and the remaining files are still compared): it
    is resumed as it is, and a note says so.
    """
    todo, changed, unrecorded, gone = [], [], [], []
    for i, (name, part, record) in enumerate(units):
        if not part.exists():
            todo.append(i)
            continue
        recorded = read_inputs_record(part)
        if recorded is None:
            unrecorded.append(part)
            continue
        current = record()
        what = input_changes(recorded, current)
        if what:
            changed.append((f"{name}: {'; '.join(what)} since its part was written", part))
            todo.append(i)
        elif missing_files(current):
            gone.append(f"{name}: {', '.join(missing_files(current))} no longer exist(s), so "
                        f"its part cannot be checked against them; resuming it as it is")
    if changed and not redo_changed:
        if len(changed) == 1:
            line, part = changed[0]
            raise ValueError(f"{line}; remove {part} to redo it, or pass --redo-changed")
        # One line per exposure, so that a long list can be read and grepped.
        raise ValueError(f"the inputs of {len(changed)} exposures changed since their parts "
                         f"were written; remove those parts to redo them, or pass "
                         f"--redo-changed:" + "".join(f"\n  {line}" for line, _ in changed))
    notes = [f"{line}; redoing it (--redo-changed)" for line, _ in changed]
    notes += gone
    if unrecorded:
        notes.append(f"{len(unrecorded)} part(s) ({unrecorded[0].name}"
                     f"{', ...' if len(unrecorded) > 1 else ''}) were written without a record "
                     f"of their inputs (bsm-ml before 2026-12-17): their inputs cannot be "
                     f"checked; resuming them as they are (remove them to redo them)")
    return todo, notes


def _prepare(exposure, options: dict, config: dict) -> tuple[object, dict, list[str]]:
    """Background subtraction and the resolved weight width: (exposure, config, notes)."""
    notes = []
    if options["background"]:
        from bsm_ml.survey import subtract_background
        exposure, note = subtract_background(exposure, box_size=options["background_box"])
        notes.append(note)
    sigma_w, note = resolve_sigma_w(exposure, options["sigma_w"], config.get("sigma_w_arcsec"))
    notes += [note] if note else []
    config = {**config, "sigma_w_arcsec": sigma_w}
    if exposure.mask is not None and (exposure.mask != 0).any():
        cfg = MetadetectConfig.from_dict(config)
        notes.append(f"{exposure.exposure_id}: {int((exposure.mask != 0).sum())} masked pixels "
                     f"({'interpolated' if cfg.interpolate_masked else 'set to zero'}); "
                     f"MASKED_NEIGHBOUR radius {flag_radius_pix(exposure, cfg, sigma_w):.2f} px")
    return exposure, config, notes


def measure_exposure(exposure, part: Path, boost, boost_model, config, seed,
                     options, inputs: dict | None = None) -> tuple[int, list]:
    """Prepare (background, sigma_w), measure and write one exposure's catalogue to ``part``:
    (rows, notes). ``options``: sigma_w, background, background_box. ``inputs``: the record of
    the exposure's inputs (``bsm_ml.metadetect.fingerprint``), stored in the part's metadata
    under ``INPUTS_KEY``; hash the files before reading them, so that a file changed in
    between is redone, not kept under its new hash."""
    exposure, config, notes = _prepare(exposure, options, config)
    if boost_model is not None:
        # A trained model is an input to this stage, made by an earlier run of a later stage.
        from bsm_ml.surrogate import load
        boost = load(boost_model)
    cat = metadetect_exposure(exposure, boost=boost, config=config,
                              rng=exposure_rng(exposure, seed))
    write_catalogue(cat, part, metadata=None if inputs is None else {INPUTS_KEY: inputs})
    return len(cat), notes


def process_exposure_file(unit) -> tuple[str, int | None, list[str]]:
    """One exposure file; a bad exposure gives (path, None, [its error]) instead of raising,
    so the others go on."""
    path, out_dir, boost, boost_model, config, seed, options = unit
    try:
        inputs = exposure_file_inputs(path)
        exposure = read_exposure(path)
        n, notes = measure_exposure(exposure, part_path(out_dir, Path(path)), boost,
                                    boost_model, config, seed, options, inputs)
    except ValueError as err:
        # A bad exposure (ExposureError, PSFModelError, MetacalError are ValueErrors): the
        # others go on. Environment failures (OSError: disk full, read-only) stop the run.
        return str(path), None, [str(err)]
    return str(path), n, notes


def process_survey_inputs(unit) -> tuple[str, int | None, list[str]]:
    """One exposure of survey files (a ``bsm_ml.survey.SurveyInputs``, e.g. a manifest row,
    with its ``exposure_id`` set); a bad exposure gives (its id, None, [its error]) instead of
    raising, so the others go on."""
    from bsm_ml.survey import read_survey_exposure

    inputs, out_dir, boost, boost_model, config, seed, options = unit
    try:
        record = survey_inputs_record(inputs)
        exposure, notes = read_survey_exposure(inputs)
        n, more = measure_exposure(exposure, part_path(out_dir, Path(exposure.exposure_id)),
                                   boost, boost_model, config, seed, options, record)
    except ValueError as err:
        return inputs.exposure_id, None, [f"{inputs.exposure_id}: {err}"]
    return inputs.exposure_id, n, notes + more
