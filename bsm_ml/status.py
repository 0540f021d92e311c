"""``bsm-ml status DIR``: what a (possibly interrupted) run has finished, from its files only.

It recognises the three resumable outputs:

- a ``bsm-ml simulate`` directory (it holds ``config_resolved.yaml``): exposures on disk against
  those the resolved config names, and whether ``truth.parquet`` was written;
- a ``bsm-ml metadetect`` catalogue directory (``part-*.parquet``): parts and rows; with
  ``--inputs EXPOSURES`` (or the run's manifest) also how many exposures still lack a part,
  and with ``--check-inputs`` which finished exposures' files changed since their part was
  written (``bsm_ml.metadetect.fingerprint``; this hashes the files);
- a ``bsm-ml experiment`` run directory (one sub-directory of ``part-<field>.parquet`` per scan
  point, and reduced tables under ``reduced/NAME/``): fields done per scan point; with the experiment
  (``--experiment YAML``, or the ``experiment.yaml`` the run wrote into the directory) also
  against the fields expected.

A finished file is one that exists: every writer writes a temporary file whose name starts with
``.`` and renames it into place (``os.replace``), so a killed run leaves at most such hidden
temporaries, which Parquet readers and the resume logic ignore; they are counted here as
``leftover_tmp`` and may be deleted once no run writes into the directory.

Nothing is computed or imported beyond the configs (except the hashes ``--check-inputs``
asks for): status is cheap while a run goes on.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

__all__ = ["Progress", "status"]


@dataclasses.dataclass
class Progress:
    """Progress of one run directory.

    Attributes
    ----------
    kind : ``"simulate"``, ``"metadetect"`` or ``"experiment"``.
    path : the directory.
    done : finished units (exposures, catalogue parts or fields).
    expected : units the run will produce when complete, or None if unknown.
    unit : what a unit is (``"exposure"``, ``"part"``, ``"field"``).
    rows : catalogue rows in the finished parts (metadetect, experiment), else None.
    leftover_tmp : hidden temporary files of interrupted writes (harmless, ignored by readers).
    points : experiment only: scan-point directory -> (done, expected or None).
    notes : further lines (e.g. missing truth table, the first unfinished units).
    """

    kind: str
    path: Path
    done: int
    expected: int | None
    unit: str
    rows: int | None = None
    leftover_tmp: int = 0
    points: dict = dataclasses.field(default_factory=dict)
    notes: list = dataclasses.field(default_factory=list)

    @property
    def remaining(self) -> int | None:
        return None if self.expected is None else self.expected - self.done

    @property
    def complete(self) -> bool:
        return self.expected is not None and self.done >= self.expected

    def lines(self) -> list[str]:
        """A human-readable summary."""
        total = f" of {self.expected}" if self.expected is not None else ""
        head = f"{self.kind} {self.path}: {self.done}{total} {self.unit}s done"
        if self.remaining is not None:
            head += f", {self.remaining} remaining" if self.remaining else ", complete"
        if self.rows is not None:
            head += f" ({self.rows} catalogue rows)"
        out = [head]
        for name, (done, expected) in self.points.items():
            out.append(f"  {name}: {done}" + (f" of {expected}" if expected is not None else "")
                       + f" {self.unit}s")
        if self.leftover_tmp:
            out.append(f"  {self.leftover_tmp} leftover temporary file(s) of interrupted writes "
                       f"(.*.tmp; ignored, safe to delete when no run is writing here)")
        out.extend(f"  {n}" for n in self.notes)
        return out


def _parts(directory: Path) -> list[Path]:
    return sorted(Path(directory).glob("part-*.parquet"))


def _n_tmp(directory: Path) -> int:
    return sum(1 for _ in Path(directory).glob(".*.tmp"))


def _n_rows(parts) -> int:
    import pyarrow.parquet as pq

    return sum(pq.read_metadata(p).num_rows for p in parts)


def _first(names, n=5) -> str:
    names = list(names)
    return ", ".join(names[:n]) + (f", ... ({len(names)} in all)" if len(names) > n else "")


def simulate_status(directory: Path) -> Progress:
    """Exposures of a ``bsm-ml simulate`` directory against its ``config_resolved.yaml``."""
    from bsm_ml.sim.scene import exposure_id, variant_list

    cfg_path = directory / "config_resolved.yaml"
    try:
        resolved = yaml.safe_load(cfg_path.read_text())
        variants = variant_list(resolved["config"]["variants"])
        field_ids = [f["field_id"] for f in resolved["fields"]]
    except (yaml.YAMLError, KeyError, TypeError) as err:
        raise ValueError(f"{cfg_path}: not a bsm-ml simulate resolved config ({err})") from err
    expected = [exposure_id(fid, *v) for fid in field_ids for v in variants]
    missing = [e for e in expected if not (directory / f"{e}.fits").exists()]
    prog = Progress("simulate", directory, len(expected) - len(missing), len(expected),
                    "exposure", leftover_tmp=_n_tmp(directory))
    if missing:
        prog.notes.append(f"missing: {_first(missing)}")
    if not (directory / "truth.parquet").exists():
        prog.notes.append("truth.parquet not written yet (written when all fields are done)")
    return prog


#: Suffixes of an exposure manifest (``bsm-ml metadetect --manifest``) among ``--inputs``.
_MANIFEST_SUFFIXES = (".csv", ".yaml", ".yml")


def metadetect_status(directory: Path, inputs=None, check_inputs: bool = False) -> Progress:
    """Parts of a ``bsm-ml metadetect`` catalogue; with ``inputs`` (exposure files or
    directories, or the manifest, as given to metadetect) also the exposures that still lack a
    part, and with ``check_inputs`` the finished ones whose input files changed since their
    part was written (files only: the command line's defaults of a manifest's rows, such as
    ``--zp-key``, are not known here)."""
    from bsm_ml.metadetect.catalogues import find_exposures, part_path
    from bsm_ml.metadetect.fingerprint import exposure_file_inputs, survey_inputs_record

    parts = _parts(directory)
    prog = Progress("metadetect", directory, len(parts), None, "part", rows=_n_rows(parts),
                    leftover_tmp=_n_tmp(directory))
    if inputs:
        manifests = [Path(i) for i in inputs if Path(i).suffix.lower() in _MANIFEST_SUFFIXES]
        others = [i for i in inputs if Path(i).suffix.lower() not in _MANIFEST_SUFFIXES]
        # (name, part, record of the inputs now) per exposure.
        units = [(f.name, part_path(directory, f), lambda f=f: exposure_file_inputs(f))
                 for f in (find_exposures(others) if others else [])]
        if manifests:
            from bsm_ml.survey import read_manifest

            # A manifest row's part is named by its exposure id, not by a file.
            units += [(row.exposure_id, part_path(directory, Path(row.exposure_id)),
                       lambda row=row: survey_inputs_record(row))
                      for m in manifests for row in read_manifest(m)]
        todo = [name for name, part, _ in units if not part.exists()]
        prog.expected, prog.done = len(units), len(units) - len(todo)
        if todo:
            prog.notes.append(f"to do: {_first(todo)}")
        extra = len(parts) - prog.done
        if extra:
            prog.notes.append(f"{extra} part(s) do not match any input exposure")
        if check_inputs:
            prog.notes.extend(_changed_inputs(units))
    elif check_inputs:
        raise ValueError("--check-inputs needs --inputs (the exposures or manifest of the run)")
    return prog


def _changed_inputs(units) -> list[str]:
    """Notes on the finished exposures of ``units`` whose files changed since their part was
    written, and on parts without a record of their inputs."""
    from bsm_ml.metadetect.fingerprint import input_changes, missing_files, read_inputs_record

    changed, unrecorded, gone = [], 0, 0
    for name, part, record in units:
        if not part.exists():
            continue
        recorded = read_inputs_record(part)
        if recorded is None:
            unrecorded += 1
            continue
        current = record()
        gone += bool(missing_files(current))
        if what := input_changes(recorded, current, files_only=True):
            changed.append(f"{name} ({'; '.join(what)})")
    notes = [f"inputs changed since their part was written: {_first(changed)} (a re-run "
             f"refuses them; --redo-changed redoes them)"] if changed else \
        ["inputs checked: every finished exposure's files are the ones its part records"]
    if unrecorded:
        notes.append(f"{unrecorded} part(s) without a record of their inputs (written before "
                     f"2026-12-17): not checked")
    if gone:
        notes.append(f"{gone} finished exposure(s) with input files that no longer exist: "
                     f"those files not checked")
    return notes


def _find_experiment(directory: Path, experiment, quick):
    """The experiment of a run directory: given, or the ``experiment.yaml`` the run wrote
    (``--quick`` also when the directory is named ``NAME_quick``)."""
    from bsm_ml.report.experiment import load_experiment

    if experiment is not None:
        return load_experiment(experiment), quick
    if (directory / "experiment.yaml").exists():
        return (load_experiment(directory / "experiment.yaml"),
                quick or directory.name.endswith("_quick"))
    return None, quick


def experiment_status(directory: Path, experiment=None, quick: bool = False,
                      fields_dir=None) -> Progress:
    """Fields per scan point of a ``bsm-ml experiment`` run directory.

    The layout (``<run dir>/<scan label with '=' as '_'>/part-<field>.parquet``) is the one
    ``bsm_ml.report.experiment.run_experiment`` writes.
    """
    from bsm_ml.sim.config import SimConfig

    exp, quick = _find_experiment(directory, experiment, quick)
    points = {}
    if exp is not None:
        for label, sim in exp.sim_configs(quick).items():
            fields = [fid for fid, _, _ in SimConfig.from_dict(sim).field_configs()]
            points[label.replace("=", "_")] = fields
    else:
        points = {d.name: None for d in sorted(directory.iterdir())
                  if d.is_dir() and _parts(d)}
    prog = Progress("experiment", directory, 0, 0 if exp is not None else None, "field", rows=0)
    if exp is not None:
        prog.notes.append(f"experiment {exp.name}{' (quick)' if quick else ''}")
    for name, fields in points.items():
        d = directory / name
        parts = _parts(d) if d.is_dir() else []
        if fields is not None:
            # Done: a catalogue part, or the reduced table (a run without catalogues).
            reduced = (Path(fields_dir) if fields_dir is not None
                       else directory / "reduced" / exp.name) / name
            done = [fid for fid in fields if (d / f"part-{fid}.parquet").exists()
                    or (reduced / f"{fid}.parquet").exists()]
            parts = [d / f"part-{fid}.parquet" for fid in done
                     if (d / f"part-{fid}.parquet").exists()]
            prog.expected += len(fields)
        else:
            done = parts
        prog.points[name] = (len(done), None if fields is None else len(fields))
        prog.done += len(done)
        prog.rows += _n_rows(parts)
        prog.leftover_tmp += _n_tmp(d) if d.is_dir() else 0
    return prog


def status(directory, *, inputs=None, experiment=None, quick: bool = False,
           fields_dir=None, check_inputs: bool = False) -> Progress:
    """Progress of a run directory of ``bsm-ml simulate``, ``metadetect`` or ``experiment``
    (the kind is recognised from its files; see the module docstring)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such directory")
    if (directory / "config_resolved.yaml").exists():
        return simulate_status(directory)
    if _parts(directory) or inputs:
        return metadetect_status(directory, inputs, check_inputs)
    if experiment is not None or (directory / "experiment.yaml").exists() or any(
            d.is_dir() and _parts(d) for d in directory.iterdir()):
        return experiment_status(directory, experiment, quick, fields_dir)
    raise ValueError(f"{directory}: not a bsm-ml run directory (no config_resolved.yaml, "
                     f"no part-*.parquet, no scan-point sub-directories with parts)")
