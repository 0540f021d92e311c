"""``bsm-ml metadetect DIR -o CAT``: catalogues from simulated or observed exposures (the
command-line glue of ``bsm_ml.metadetect.catalogues``).

Two kinds of input:

- exposure files in the project layout (docs/formats.md; what ``bsm-ml simulate`` writes), given
  as files or directories;
- survey products (docs/survey.md): ``--image FILE[HDU]`` with ``--weight`` or ``--variance``,
  optionally ``--mask`` / ``--bad-bits``, a zero point (``--zero-point`` or ``--zp-key``) and
  ``--psf``; or ``--manifest FILE`` listing several exposures' files, one row each
  (``bsm_ml.survey.read_manifest``), processed with ``--jobs`` like a directory. They are read
  directly (``bsm_ml.survey.read_survey_exposure``) rather than by a
  separate ingest step that copies them into the project layout: a survey image is large, its
  PSF model is a file of its own, and one command leaves nothing half-converted behind.

No silent defaults for foreign data: the weight width comes from ``--sigma-w`` (a number, or
``auto``: the documented rule of ``catalogues.resolve_sigma_w``, printed), the config, or the exposure
file's own ``BSM SIGMA_W_ARCSEC`` header (the project's simulations write it); otherwise the
exposure is an error. An exposure that fails (a bad file, no usable pixels) does not stop the
others: the failures are listed at the end, the command exits 1, and no part is written for
them, so a re-run retries them.

The output is a partitioned Parquet dataset: a directory with one ``part-<exposure>.parquet``
per exposure, each written atomically with the record of the exposure's inputs (its files'
sizes and SHA-256, its zero point, ...; ``bsm_ml.metadetect.fingerprint``). A re-run skips
exposures whose part exists and was made from the same inputs, so an interrupted run resumes
where it stopped and loses nothing finished; an exposure whose inputs changed is an error
naming it and what changed, unless ``--redo-changed`` (``catalogues.resume_plan``).
``bsm_ml.catalog.read_catalogue`` reads the directory as one table (docs/formats.md 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import yaml

from bsm_ml.cli.options import add_parallel_arguments
from bsm_ml.metadetect.catalogues import (
    file_sha256,
    find_exposures,
    measure_exposure,
    part_path,
    prepare_output,
    process_exposure_file,
    process_survey_inputs,
    resume_plan,
)
from bsm_ml.metadetect.fingerprint import exposure_file_inputs, survey_inputs_record
from bsm_ml.metadetect.pipeline import SIGMA_W_AUTO_FACTOR, MetadetectConfig
from bsm_ml.parallel import map_units

__all__ = ["add_arguments", "run_command", "run_settings"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="*", type=Path,
                   help="exposure FITS files or directories of them (bsm-ml simulate output); "
                        "or none, with --image")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="output catalogue directory (partitioned Parquet), e.g. cat.parquet")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--boost", type=float, default=1.0,
                   help="scalar b of chi_corr = chi - b P^sm p (1 = KSB, 0 = none; default 1)")
    g.add_argument("--boost-model", type=Path, default=None,
                   help="trained b(x) model (bsm-ml train) applied in all five catalogues")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML with MetadetectConfig keys (step, cell_size, detect: {...}, ...)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise fix (default 0)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete a finished or partial catalogue in OUTPUT made with other "
                        "settings, instead of refusing to mix them")
    p.add_argument("--redo-changed", action="store_true",
                   help="redo the exposures whose inputs (files' bytes, HDU, zero point, "
                        "pixel scales, field id) changed since their part was written, "
                        "replacing those parts, instead of refusing to mix the versions")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--sigma-w", default=None, metavar="ARCSEC|auto",
                   help=f"weight width in arcsec, or 'auto' ({SIGMA_W_AUTO_FACTOR:g} x the "
                        f"effective PSF FWHM, printed); required unless the config or the "
                        f"exposure file gives it")
    p.add_argument("--background", action="store_true",
                   help="subtract a sep background estimate first (off: the project's "
                        "simulations are sky-subtracted)")
    p.add_argument("--background-box", type=int, default=64, metavar="PIX",
                   help="sep background mesh size in pixels (default 64)")
    s = p.add_argument_group("survey products (docs/survey.md); FILE or FILE[HDU]")
    s.add_argument("--manifest", type=Path, default=None,
                   help="CSV or YAML file listing several exposures, one row each (columns "
                        "image, weight/variance, mask, psf, zero_point/zp_key, psf_pixel_scale, "
                        "pixel_scale, exposure_id, field_id); instead of --image")
    s.add_argument("--image", default=None, help="science image (its header: WCS, PIXSCALE)")
    s.add_argument("--weight", default=None, help="inverse-variance map (0 = no data)")
    s.add_argument("--variance", default=None, help="variance map (instead of --weight)")
    s.add_argument("--mask", default=None, help="integer bit mask, 0 = good")
    s.add_argument("--bad-bits", type=_bit_mask, default=None, metavar="INT",
                   help="mask bits that make a pixel bad, e.g. 0x5 (default: every non-zero "
                        "bit except informational planes named in the mask header)")
    s.add_argument("--zero-point", type=float, default=None, help="magnitude zero point")
    s.add_argument("--zp-key", default=None, help="image header key holding the zero point")
    s.add_argument("--psf", default=None,
                   help="PSF model: a PSFEx .psf file, a PSF table file (HDUs PSF and "
                        "POSITIONS) or one PSF image FILE[HDU] (a constant PSF)")
    s.add_argument("--psf-pixel-scale", type=float, default=None, metavar="ARCSEC",
                   help="arcsec per PSF pixel, for a PSF image or table without PIXSCALE "
                        "(a PSFEx file gives PSF_SAMP x the image scale)")
    s.add_argument("--pixel-scale", type=float, default=None, metavar="ARCSEC",
                   help="arcsec per image pixel, if the image has no WCS and no PIXSCALE")
    s.add_argument("--exposure-id", default=None,
                   help="exposure id (default: the image file name without .fits)")
    s.add_argument("--field-id", default=None,
                   help="field id (default: the exposure id); with --seed it seeds the noise "
                        "fix, shared by the exposures of one field")
    add_parallel_arguments(p)


def _bit_mask(text: str) -> int:
    """--bad-bits: a positive integer, decimal or 0x-hexadecimal."""
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer bit mask such as 5 or 0x5, got "
                                         f"{text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive bit mask, got {text!r}")
    return value


_SURVEY_OPTIONS = ("weight", "variance", "mask", "bad_bits", "zero_point", "zp_key", "psf",
                   "psf_pixel_scale", "pixel_scale", "exposure_id", "field_id")


def run_settings(args, config: dict) -> dict:
    """Everything that decides a part's content besides its exposure: recorded beside the
    parts, so that a resumed run cannot mix catalogues made with other settings."""
    from bsm_ml import __version__

    boost = ({"boost_model_sha256": file_sha256(args.boost_model)}
             if args.boost_model is not None else {"boost": float(args.boost)})
    return {"bsm_ml_version": __version__, **boost, "seed": int(args.seed),
            "config": dataclasses.asdict(MetadetectConfig.from_dict(config)),
            # The options shared by every exposure of a run (the survey files' names and ids
            # are per exposure: several --image runs may fill one catalogue).
            **_options(args), "bad_bits": args.bad_bits}


#: Survey options that are per exposure files: in a manifest's rows, never for every row.
_PER_FILE_OPTIONS = ("weight", "variance", "mask", "psf", "exposure_id", "field_id")


def _manifest_run(args, config, out: Path) -> int:
    from bsm_ml.survey import read_manifest

    given = [f"--{k.replace('_', '-')}" for k in _PER_FILE_OPTIONS if getattr(args, k) is not None]
    if given:
        raise ValueError(f"{', '.join(given)}: give them per exposure in the manifest's columns, "
                         f"not for every row")
    defaults = {k: getattr(args, k) for k in ("zero_point", "zp_key", "psf_pixel_scale",
                                              "pixel_scale")}
    rows = read_manifest(args.manifest, defaults, bad_bits=args.bad_bits)
    prepare_output(out, run_settings(args, config), overwrite=args.overwrite)
    todo = _resumed(out, rows, [(r.exposure_id, part_path(out, Path(r.exposure_id)),
                                 lambda r=r: survey_inputs_record(r)) for r in rows], args)
    model = None if args.boost_model is None else args.boost_model.resolve()
    units = [(r, str(out.resolve()), args.boost, model, config, args.seed, _options(args))
             for r in todo]
    return _run_units(process_survey_inputs, units, args, out)


def _resumed(out: Path, items: list, units: list, args) -> list:
    """The ``items`` a run into ``out`` still has to do (``catalogues.resume_plan`` over their
    ``units``); says how many are done already and prints the plan's notes."""
    todo, notes = resume_plan(units, redo_changed=args.redo_changed)
    for note in notes:
        print(note, file=sys.stderr)
    if len(todo) < len(items):
        print(f"{len(items) - len(todo)} of {len(items)} exposures already done in {out}; "
              f"skipping them", file=sys.stderr)
    return [items[i] for i in todo]


def _run_units(worker, units: list, args, out: Path) -> int:
    """Run ``worker`` over ``units`` (``map_units``: --jobs, --backend); print the notes, the
    rows written and, at the end, the exposures that failed (exit status 1 then)."""
    from tqdm import tqdm

    n_rows, failed, n_done = 0, [], 0
    with tqdm(total=len(units), desc="metadetect", unit="exp",
              disable=True if args.no_progress else None) as bar:
        for _, (_, n, notes) in map_units(worker, units, jobs=args.jobs,
                                             backend=args.backend, scheduler=args.scheduler):
            if n is None:
                failed.append(notes[0])
            else:
                n_rows += n
                n_done += 1
                for note in notes:
                    tqdm.write(note, file=sys.stderr)
            bar.update(1)
    print(f"wrote {n_done} exposure catalogue(s), {n_rows} rows, to {out}")
    if failed:
        print(f"bsm-ml metadetect: {len(failed)} of {len(units)} exposure(s) failed (no "
              f"catalogue written for them; a re-run retries them):", file=sys.stderr)
        for msg in failed:
            print(f"  {msg}", file=sys.stderr)
        return 1
    return 0


def _survey_run(args, config, out: Path) -> int:
    from bsm_ml.survey import SurveyInputs, read_survey_exposure

    inputs = SurveyInputs(image=args.image, **{k: getattr(args, k) for k in _SURVEY_OPTIONS})
    record = survey_inputs_record(inputs)   # hashed before reading (measure_exposure)
    exposure, notes = read_survey_exposure(inputs)
    prepare_output(out, run_settings(args, config), overwrite=args.overwrite)
    part = part_path(out, Path(exposure.exposure_id))
    if not _resumed(out, [inputs], [(exposure.exposure_id, part, lambda: record)], args):
        return 0
    n, more = measure_exposure(exposure, part, args.boost, args.boost_model, config, args.seed,
                               _options(args), record)
    for note in notes + more:
        print(note, file=sys.stderr)
    print(f"wrote 1 exposure catalogue, {n} rows, to {out}")
    return 0


def _options(args) -> dict:
    return {"sigma_w": args.sigma_w, "background": args.background,
            "background_box": args.background_box}


def run_command(args) -> int:
    config = {}
    if args.config is not None:
        try:
            config = yaml.safe_load(args.config.read_text()) or {}
        except yaml.YAMLError as err:
            raise ValueError(f"{args.config}: not valid YAML ({err})".replace("\n", " ")) from err
    if args.boost_model is not None:
        from bsm_ml.surrogate import load
        load(args.boost_model)  # an untrusted file: checked once before any worker starts
    out = args.output
    survey_given = [f"--{k.replace('_', '-')}" for k in _SURVEY_OPTIONS
                    if getattr(args, k) is not None]
    if args.manifest is not None:
        if args.inputs or args.image is not None:
            raise ValueError("give one of: exposure files/directories, --image, --manifest")
        return _manifest_run(args, config, out)
    if args.image is not None:
        if args.inputs:
            raise ValueError("give exposure files/directories or --image, not both")
        return _survey_run(args, config, out)
    if survey_given:
        raise ValueError(f"{', '.join(survey_given)} need(s) --image")
    if not args.inputs:
        raise ValueError("give exposure files or directories, or --image (survey products)")
    files = find_exposures(args.inputs)
    prepare_output(out, run_settings(args, config), overwrite=args.overwrite)
    todo = _resumed(out, files, [(f.stem, part_path(out, f), lambda f=f: exposure_file_inputs(f))
                                 for f in files], args)
    # Absolute paths: Dask workers on other hosts need not share this working directory.
    model = None if args.boost_model is None else args.boost_model.resolve()
    units = [(str(f.resolve()), str(out.resolve()), args.boost, model, config, args.seed,
              _options(args)) for f in todo]
    return _run_units(process_exposure_file, units, args, out)


run = run_command  # the CLI entry point (bsm_ml.cli calls module.run(args))
