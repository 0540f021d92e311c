"""``bsm-ml metadetect DIR -o CAT``: catalogues from simulated or observed exposures.

The output is a partitioned Parquet dataset: a directory with one ``part-<exposure>.parquet``
per exposure, each written atomically. A re-run skips exposures whose part exists, so an
interrupted run resumes where it stopped and loses nothing finished. ``pandas.read_parquet``
and ``bsm_ml.catalog.read_catalogue`` read the directory as one table.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import re
import sys
from pathlib import Path

import yaml

from bsm_ml.atomic import write_text_atomic
from bsm_ml.catalog import write_catalogue
from bsm_ml.exposure import read_exposure
from bsm_ml.metadetect.run import MetadetectConfig, exposure_rng
from bsm_ml.metadetect.run import run as metadetect_exposure
from bsm_ml.parallel import add_parallel_arguments, map_units

__all__ = ["add_arguments", "run_command", "part_path", "find_exposures", "run_settings",
           "prepare_output", "file_sha256", "SETTINGS_FILE"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", type=Path,
                   help="exposure FITS files or directories of them (bsm-ml simulate output)")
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_parallel_arguments(p)


#: The file beside the parts that records the settings they were made with.
SETTINGS_FILE = "metadetect_settings.yaml"


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes (the identity of a boost model a catalogue was made with)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def run_settings(args, config: dict) -> dict:
    """Everything that decides a part's content besides its exposure: recorded beside the
    parts, so that a resumed run cannot mix catalogues made with other settings."""
    from bsm_ml import __version__

    boost = ({"boost_model_sha256": file_sha256(args.boost_model)}
             if args.boost_model is not None else {"boost": float(args.boost)})
    return {"bsm_ml_version": __version__, **boost, "seed": int(args.seed),
            "config": dataclasses.asdict(MetadetectConfig.from_dict(config))}


def _differences(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]


def prepare_output(out: Path, settings: dict, overwrite: bool = False) -> None:
    """Create ``out`` and record ``settings`` there, or check them against the record of an
    earlier run into the same directory (a ValueError naming what differs, unless
    ``overwrite``, which deletes that run's parts first)."""
    record = out / SETTINGS_FILE
    parts = sorted(out.glob("part-*.parquet")) if out.is_dir() else []
    if record.exists() or parts:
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


def _process(unit) -> tuple[str, int]:
    path, out_dir, boost, boost_model, config, seed = unit
    exposure = read_exposure(path)
    if boost_model is not None:
        # A trained model is an input to this stage, made by an earlier run of a later stage.
        from bsm_ml.surrogate import load
        boost = load(boost_model)
    cat = metadetect_exposure(exposure, boost=boost, config=config, rng=exposure_rng(exposure, seed))
    write_catalogue(cat, part_path(out_dir, Path(path)))
    return str(path), len(cat)


def run_command(args) -> int:
    from tqdm import tqdm

    files = find_exposures(args.inputs)
    config = {}
    if args.config is not None:
        try:
            config = yaml.safe_load(args.config.read_text()) or {}
        except yaml.YAMLError as err:
            raise ValueError(f"{args.config}: not valid YAML ({err})".replace("\n", " ")) from err
    if args.boost_model is not None and not args.boost_model.exists():
        raise FileNotFoundError(f"{args.boost_model}: no such model file")
    out = args.output
    prepare_output(out, run_settings(args, config), overwrite=args.overwrite)
    todo = [f for f in files if not part_path(out, f).exists()]
    if len(todo) < len(files):
        print(f"{len(files) - len(todo)} of {len(files)} exposures already done in {out}; "
              f"skipping them", file=sys.stderr)
    # Absolute paths: Dask workers on other hosts need not share this working directory.
    model = None if args.boost_model is None else args.boost_model.resolve()
    units = [(str(f.resolve()), str(out.resolve()), args.boost, model, config, args.seed)
             for f in todo]
    n_rows = 0
    with tqdm(total=len(units), desc="metadetect", unit="exp",
              disable=True if args.no_progress else None) as bar:
        for _, (_, n) in map_units(_process, units, jobs=args.jobs, backend=args.backend,
                                   scheduler=args.scheduler):
            n_rows += n
            bar.update(1)
    print(f"wrote {len(units)} exposure catalogue(s), {n_rows} rows, to {out}")
    return 0


run = run_command  # the CLI entry point (bsm_ml.cli calls module.run(args))
