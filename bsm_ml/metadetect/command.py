"""``bsm-ml metadetect DIR -o CAT``: catalogues from simulated or observed exposures.

The output is a partitioned Parquet dataset: a directory with one ``part-<exposure>.parquet``
per exposure, each written atomically. A re-run skips exposures whose part exists, so an
interrupted run resumes where it stopped and loses nothing finished. ``pandas.read_parquet``
and ``bsm_ml.catalog.read_catalogue`` read the directory as one table.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import yaml

from bsm_ml.catalog import write_catalogue
from bsm_ml.exposure import read_exposure
from bsm_ml.metadetect.run import MetadetectConfig, exposure_rng
from bsm_ml.metadetect.run import run as metadetect_exposure
from bsm_ml.parallel import add_parallel_arguments, map_units

__all__ = ["add_arguments", "run_command", "part_path", "find_exposures"]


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
    add_parallel_arguments(p)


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
        config = yaml.safe_load(args.config.read_text()) or {}
    MetadetectConfig.from_dict(config)  # validate before starting workers
    if args.boost_model is not None and not args.boost_model.exists():
        raise FileNotFoundError(f"{args.boost_model}: no such model file")
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    todo = [f for f in files if not part_path(out, f).exists()]
    if len(todo) < len(files):
        print(f"{len(files) - len(todo)} of {len(files)} exposures already done in {out}; "
              f"skipping them", file=sys.stderr)
    # Absolute paths: Dask workers on other hosts need not share this working directory.
    model = None if args.boost_model is None else args.boost_model.resolve()
    units = [(str(f.resolve()), str(out.resolve()), args.boost, model, config, args.seed)
             for f in todo]
    n_rows = 0
    with tqdm(total=len(units), desc="metadetect", unit="exp", disable=None) as bar:
        for _, (_, n) in map_units(_process, units, jobs=args.jobs, backend=args.backend,
                                   scheduler=args.scheduler):
            n_rows += n
            bar.update(1)
    print(f"wrote {len(units)} exposure catalogue(s), {n_rows} rows, to {out}")
    return 0


run = run_command  # the CLI entry point (bsm_ml.cli calls module.run(args))
