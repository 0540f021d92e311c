"""Experiments: simulate -> MetaDetection -> m, c and b_sm, as one resumable, parallel run.

An experiment is a YAML file (the repository's are in ``training/experiments/``)::

    name: euclid_grid_eps            # output names
    description: m, c and b_sm versus PSF ellipticity, Euclid-like grid
    sim: {setup: euclid, layout: grid, image_size: 600, variants: [shear_sign, rotation,
          psf_sign], n_fields: 200}     # a bsm_ml.sim SimConfig
    quick: {n_fields: 4}             # overrides of `sim` for --quick
    metadetect: {}                   # MetadetectConfig keys
    selection: {}                    # calibrate Selection keys
    scan: {key: psf_e1, values: [0.0, 0.05, 0.1]}   # optional: one sub-run per value
    bins: {mag_w: 6}                 # optional: b_sm, m, c in quantile bins of columns
                                     # (catalogue or bsm_ml.catalog.DERIVED_COLUMNS, e.g.
                                     # nn_dist_arcsec, the distance to the nearest detection)
    baseline_b: 1.14                 # optional: also m and c with this fixed b ("bbase"), e.g.
                                     # the b_sm of a baseline run applied to a perturbed one
    reference: 0.0                   # optional scan value: changes of m and c against it
    tolerances: {c1: 7.6e-5, m: 3.0e-4}  # optional: limits on those changes -> tolerances
    n_boot: 300

With ``reference``, every point of the scan must hold the same fields (the same galaxies and
noise: only the scanned quantity differs). The changes ``d_<b>_<est>`` (est = m, c1, c_psf1,
...; b = b0, b1, bbase: fixed boosts, so the change is the scanned effect alone) are then
measured with every point resampled by the same field counts, so shape and pixel noise cancel
in them. Their slope against the scanned value (least squares through the reference, per
bootstrap replicate) and, for each limit in ``tolerances``, the scanned error that keeps the
change within the limit (limit / |slope|) go into the JSON under ``slopes``.

The unit of work is one field: it is simulated in memory, every matched variant is run through
MetaDetection with b = 1, its catalogue is written atomically to
``RUN_DIR/<scan label>/part-<field>.parquet`` (unless catalogues are not kept) and then reduced
to the sums that ``bias`` and ``boost`` need (``bsm_ml.calibrate.reduced``, a few kB), written
atomically to ``FIELDS_DIR/<scan label>/<field>.parquet``: a field is done when its reduced
table exists. The reduced tables record the code version (:func:`code_version`) and a hash of
the field's resolved settings (:func:`field_settings`), so a run can be committed, moved and
continued elsewhere (``resume``), refusing tables of other code or settings unless told
otherwise (docs/formats.md 6). Because chi_corr is linear in b and the selection does not
depend on b, the analysis computes m, c for b = 0, 1 and b_sm from the sums of chi and
P^sm p (``bsm_ml.calibrate``) instead of re-running the images; only bins of a column need
the catalogues.

Every field's seed comes from the experiment's sim seed (``SimConfig.field_configs``), and the
noise fix of each exposure from ``exposure_rng``: results do not depend on ``--jobs``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from bsm_ml.atomic import atomic_path, write_text_atomic
from bsm_ml.calibrate import (
    BIAS_ESTIMATES,
    Selection,
    bias,
    boost,
    boost_in_bins,
    bootstrap_error,
    paired_bias_replicates,
    reduce_catalogue,
)
from bsm_ml.calibrate.reduced import read_reduced, read_reduced_metadata, write_reduced
from bsm_ml.catalog import (
    read_catalogue,
    validate_catalogue,
    with_derived_columns,
    write_catalogue,
)
from bsm_ml.metadetect.pipeline import MetadetectConfig, exposure_rng
from bsm_ml.metadetect.pipeline import run as metadetect_exposure
from bsm_ml.parallel import map_units
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.scene import simulate_field

__all__ = ["Experiment", "load_experiment", "ExperimentRun", "run_experiment", "analyse",
           "write_results", "SCIENCE_VERSION", "code_version", "field_settings",
           "settings_hash"]


@dataclasses.dataclass
class Experiment:
    """One experiment (see the module docstring for the YAML keys)."""

    name: str
    sim: dict
    description: str = ""
    quick: dict = dataclasses.field(default_factory=dict)
    full: dict = dataclasses.field(default_factory=dict)
    metadetect: dict = dataclasses.field(default_factory=dict)
    selection: dict = dataclasses.field(default_factory=dict)
    scan: dict | None = None
    bins: dict = dataclasses.field(default_factory=dict)
    n_boot: int = 300
    baseline_b: float | None = None
    reference: float | None = None
    tolerances: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict, source: str = "experiment") -> "Experiment":
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {sorted(unknown)}")
        if "name" not in d or "sim" not in d:
            raise ValueError(f"{source}: needs 'name' and 'sim'")
        exp = cls(**d)
        if exp.scan is not None and (set(exp.scan) != {"key", "values"} or not exp.scan["values"]):
            raise ValueError(f"{source}: scan must be {{key: NAME, values: [...]}}")
        if exp.reference is not None and (exp.scan is None
                                          or exp.reference not in exp.scan["values"]):
            raise ValueError(f"{source}: reference {exp.reference!r} must be one of the scan "
                             "values")
        unknown_tol = set(exp.tolerances) - set(BIAS_ESTIMATES)
        if unknown_tol:
            raise ValueError(f"{source}: tolerances for unknown estimate(s) "
                             f"{sorted(unknown_tol)}; known {list(BIAS_ESTIMATES)}")
        MetadetectConfig.from_dict(exp.metadetect)
        Selection.from_dict(exp.selection)
        for quick in (False, True):  # validate both sizes before any work starts
            for sim in exp.sim_configs(quick).values():
                SimConfig.from_dict(sim, source)
        return exp

    def scan_points(self) -> list[tuple[str, object]]:
        """(label, value) per scan value; one point labelled 'all' without a scan."""
        if self.scan is None:
            return [("all", None)]
        return [(f"{self.scan['key']}={v}", v) for v in self.scan["values"]]

    def sim_configs(self, quick: bool) -> dict:
        """Scan label -> the sim config dict of that sub-run."""
        out = {}
        for label, value in self.scan_points():
            d = {**self.sim, **(self.quick if quick else self.full)}
            if self.scan is not None:
                d[self.scan["key"]] = value
            out[label] = d
        return out


def load_experiment(name_or_path, experiments_dir=None) -> Experiment:
    """An experiment from a YAML path, or by NAME from ``experiments_dir/NAME.yaml``.

    The library has no default directory: a bare name needs ``experiments_dir`` (the
    repository's experiments are in ``training/experiments``).
    """
    path = Path(name_or_path)
    if not path.suffix:
        if experiments_dir is None:
            raise FileNotFoundError(f"{name_or_path}: give the experiment's YAML path, or its "
                                    "name with --experiments-dir DIR")
        experiments_dir = Path(experiments_dir)
        path = experiments_dir / f"{name_or_path}.yaml"
        if not path.exists():
            known = sorted(p.stem for p in experiments_dir.glob("*.yaml"))
            raise FileNotFoundError(f"{path}: no such experiment (known in {experiments_dir}: "
                                    f"{known})")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such experiment")
    return Experiment.from_dict(yaml.safe_load(path.read_text()) or {}, str(path))


#: Version of the science code that turns a field's settings into its catalogue (simulation,
#: MetaDetection, KSB): raised by hand with every change that alters the numbers a field gives,
#: so that reduced tables made before it are not silently mixed with new ones. With the
#: package version it is the "code version" a resumed run checks (docs/formats.md 6).
SCIENCE_VERSION = 1


def code_version() -> dict:
    """What a reduced field table records as the code that made it."""
    from bsm_ml import __version__

    return {"bsm_ml": __version__, "science": SCIENCE_VERSION}


def field_settings(field_id: str, seed: int, field_cfg: SimConfig, exp: Experiment,
                   sim_keys) -> dict:
    """What the experiment sets for one field: its id and seed, the field's values of the
    simulation keys the experiment gives (``sim_keys``: those of its sim config, with the
    quick/full overrides and the scan key; each range resolved to the field's value), the
    MetaDetection keys and the selection keys as given, and the boost MetaDetection applies.

    Defaults are the code's part (:func:`code_version`), so a new config key with a default
    that keeps the old behaviour does not orphan a run. ``n_fields`` is left out: a field does
    not depend on it, so a run can grow."""
    resolved = field_cfg.to_dict()
    sim = {k: resolved[k] for k in sorted(set(sim_keys) - {"n_fields"})}
    return {"field_id": field_id, "field_seed": int(seed), "sim": sim,
            "metadetect": exp.metadetect, "metadetect_boost": METADETECT_BOOST,
            "selection": exp.selection}


def settings_hash(settings: dict) -> str:
    """The first 16 hex digits (64 bits) of the SHA-256 of the settings as canonical JSON
    (sorted keys): enough to tell settings apart, and 48 bytes less in every field table."""
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


#: The boost of the stored chi_corr columns; the analysis recomputes b = 0, 1, b_sm from chi.
METADETECT_BOOST = 1.0


def _reduce_and_write(cat: pd.DataFrame, selection: dict, path, provenance: dict) -> None:
    # A field may keep no row of some mcal_type (or none at all): only the whole run must.
    write_reduced(reduce_catalogue(cat, selection=Selection.from_dict(selection),
                                   source=str(path), require=False), path,
                  provenance=provenance)


def _run_field(unit) -> float:
    """Simulate one field, MetaDetect its variants (b = 1), write its catalogue part (if kept)
    and then its reduced table, which marks the field done; returns its CPU seconds."""
    field_id, seed, sim_dict, md_config, part_path, reduced_path, selection, provenance = unit
    t0 = time.process_time()
    cfg = SimConfig.from_dict(sim_dict)
    exposures = simulate_field(cfg, np.random.default_rng(seed), field_id=field_id, seed=seed)
    cats = [metadetect_exposure(e, boost=METADETECT_BOOST, config=md_config,
                                rng=exposure_rng(e, seed)) for e in exposures]
    cat = validate_catalogue(pd.concat(cats, ignore_index=True), field_id)
    cpu = time.process_time() - t0
    if part_path is not None:
        # The CPU time goes beside the part, written first, so a finished part always has it.
        write_text_atomic(Path(part_path).with_suffix(".cpu"), f"{cpu:.3f}\n")
        write_catalogue(cat, part_path)
    _reduce_and_write(cat, selection, reduced_path, {**provenance, "cpu_s": round(cpu, 3)})
    return cpu


@dataclasses.dataclass
class ExperimentRun:
    """Where a run's fields are, per scan point label.

    Attributes
    ----------
    reduced : label -> list of the reduced-table files of the point's fields (all finished).
    catalogues : label -> directory of the catalogue parts (which may be absent: not kept, or
        made on another machine).
    cpu_s : CPU seconds of the fields computed in this call.
    resumed : fields taken from reduced tables that were already there.
    notes : what the analysis should say (mixed versions, extra tables left out).
    """

    reduced: dict
    catalogues: dict
    cpu_s: float = 0.0
    resumed: int = 0
    notes: list = dataclasses.field(default_factory=list)

    def sums(self) -> dict:
        """label -> the CatalogueSums of the point's fields (from the reduced tables)."""
        return {label: read_reduced(files) for label, files in self.reduced.items()}

    def recorded_cpu_seconds(self) -> float:
        """CPU seconds of every field of the run, this call or earlier ones, on any machine."""
        return sum(float(read_reduced_metadata(f)["provenance"].get("cpu_s", 0.0))
                   for files in self.reduced.values() for f in files)

    def have_catalogues(self) -> bool:
        """Whether the catalogue part of every field is on this machine."""
        return all((d / f"part-{Path(f).stem}.parquet").exists()
                   for label, d in self.catalogues.items() for f in self.reduced[label])


def _check_resumed(path: Path, meta: dict, code: dict, digest: str) -> str | None:
    """Why the reduced table at ``path`` was made by other code or settings (None if not)."""
    made = meta.get("provenance", {})
    if made.get("code") != code:
        return f"{path}: made with {made.get('code')}, this run is {code}"
    if made.get("settings_sha256") != digest:
        return (f"{path}: made with other settings (sha256 {made.get('settings_sha256')}, "
                f"this run {digest})")
    return None


def run_experiment(exp: Experiment, *, quick: bool = False, run_dir=None, fields_dir=None,
                   resume: bool = False, allow_mixed: bool = False, catalogues: bool = True,
                   jobs: int = 1, backend: str = "local", scheduler=None,
                   progress: bool = True) -> ExperimentRun:
    """Run every field of every scan point that has no reduced table yet.

    Parameters
    ----------
    run_dir : catalogue parts go to ``run_dir/<label>/part-<field>.parquet`` (default
        ``runs/NAME[_quick]`` under the working directory).
    fields_dir : reduced tables go to ``fields_dir/<label>/<field>.parquet`` (default
        ``run_dir/reduced/NAME``: per experiment name, since another selection, e.g. the
        sharp cuts of the same catalogues, gives other sums); these are what a run keeps
        across machines.
    resume : continue from the reduced tables already in ``fields_dir``: their fields are
        skipped, after checking that each was made by this code version and with this field's
        settings. Without it, reduced tables already there are an error.
    allow_mixed : accept reduced tables of other code versions or settings (noted in
        ``notes``) instead of refusing them.
    catalogues : keep the catalogue parts (bins and model training need them); without,
        only the reduced tables are written.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir or Path("runs") / (exp.name + ("_quick" if quick else "")))
    fields_dir = Path(fields_dir) if fields_dir is not None else run_dir / "reduced" / exp.name
    run_dir.mkdir(parents=True, exist_ok=True)
    # The experiment beside its run, so that `bsm-ml status RUN_DIR` knows what to expect.
    write_text_atomic(run_dir / "experiment.yaml",
                      yaml.safe_dump(dataclasses.asdict(exp), sort_keys=False))
    code = code_version()
    units, reduced, parts, mismatched, adopted, notes = [], {}, {}, [], [], []
    resumed = 0
    for label, sim in exp.sim_configs(quick).items():
        sub = label.replace("=", "_")
        fdir, cdir = fields_dir / sub, run_dir / sub
        existing = {p.stem: p for p in fdir.glob("*.parquet")} if fdir.is_dir() else {}
        if existing and not resume:
            raise ValueError(f"{fdir}: holds {len(existing)} reduced field table(s) of an "
                             "earlier run; --resume continues from them (checking their code "
                             "version and settings), or choose another --fields-dir")
        if catalogues:
            cdir.mkdir(parents=True, exist_ok=True)
        fdir.mkdir(parents=True, exist_ok=True)
        reduced[label], parts[label] = [], cdir
        expected = set()
        for field_id, seed, field_cfg in SimConfig.from_dict(sim).field_configs():
            expected.add(field_id)
            path = fdir / f"{field_id}.parquet"
            digest = settings_hash(field_settings(field_id, seed, field_cfg, exp, sim))
            provenance = {"code": code, "settings_sha256": digest}
            reduced[label].append(path)
            if path.exists():
                why = _check_resumed(path, read_reduced_metadata(path), code, digest)
                if why is not None:
                    mismatched.append(why)
                resumed += 1
                continue
            part = cdir / f"part-{field_id}.parquet"
            if part.exists():
                # A catalogue finished before its reduced table was written (an interrupted
                # run, or a run directory of an older version): reduce it, do not redo it.
                cpu_file = part.with_suffix(".cpu")
                cpu = float(cpu_file.read_text()) if cpu_file.exists() else 0.0
                adopted.append((part, path, {**provenance, "cpu_s": cpu}))
                continue
            units.append((field_id, seed, field_cfg.to_dict(), exp.metadetect,
                          str(part.resolve()) if catalogues else None, str(path.resolve()),
                          exp.selection, provenance))  # remote workers: absolute paths
        extra = sorted(set(existing) - expected)
        if extra:
            notes.append(f"{fdir}: {len(extra)} reduced table(s) of fields outside this run "
                         f"left out (e.g. {extra[0]})")
    if mismatched:
        if not allow_mixed:
            raise ValueError(f"{len(mismatched)} reduced table(s) were made by other code or "
                             f"settings, e.g. {mismatched[0]}; --allow-mixed uses them anyway")
        notes.append(f"{len(mismatched)} reduced table(s) made by other code or settings "
                     f"(--allow-mixed), e.g. {mismatched[0]}")
    for part, path, provenance in adopted:
        _reduce_and_write(read_catalogue(part), exp.selection, path, provenance)
    cpu = 0.0
    with tqdm(total=len(units), desc=exp.name, unit="field", disable=not progress or None) as bar:
        for _, seconds in map_units(_run_field, units, jobs=jobs, backend=backend,
                                    scheduler=scheduler):
            cpu += seconds
            bar.update(1)
    return ExperimentRun(reduced=reduced, catalogues=parts, cpu_s=cpu, resumed=resumed,
                         notes=notes)


def _flatten(prefix: str, result: dict) -> dict:
    out = {}
    for k, v in result.items():
        if isinstance(v, (list, tuple)) and len(v) == 2:
            out[f"{prefix}{k}_1"], out[f"{prefix}{k}_2"] = v
        elif isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = float(v)
    return out


def analyse(exp: Experiment, run: ExperimentRun, *, seed: int = 0):
    """(table, binned, slopes): m, c at b = 0, 1, b_sm per scan point, with the changes against
    the ``reference`` point if there is one; b_sm etc. in bins (dict of tables); the slopes and
    tolerances of the changes (empty without a reference).

    Everything but the bins comes from the reduced tables (the same numbers as from the
    catalogues). Bins are quantile bins of the rows, so they need every field's catalogue:
    without them they are left out, with a line in ``run.notes``.
    """
    selection = Selection.from_dict(exp.selection)
    sums = run.sums()
    with_bins = bool(exp.bins) and run.have_catalogues()
    if exp.bins and not with_bins:
        run.notes.append(f"bins of {sorted(exp.bins)} left out: they need the catalogue of "
                         "every field, and some are not on this machine")
    rows, binned = [], {}
    for label, value in exp.scan_points():
        rng = np.random.default_rng(seed)
        row = {"label": label}
        if exp.scan is not None:
            row[exp.scan["key"]] = value
        bst = boost(sums[label], n_boot=exp.n_boot, rng=rng, source=label).to_dict()
        row.update(_flatten("", bst))
        # Why a value of the row is undefined (NaN in the table, null in the JSON).
        reasons = dict(bst["reasons"])
        corrections = [("b0", 0.0), ("b1", 1.0), ("bsm", bst["b_sm"])]
        if exp.baseline_b is not None:
            corrections.append(("bbase", float(exp.baseline_b)))
        for name, b in corrections:
            if not np.isfinite(b):  # no PSF anisotropy: b_sm is undefined
                continue
            res = bias(sums[label], b=b, n_boot=exp.n_boot, rng=np.random.default_rng(seed),
                       source=label).to_dict()
            keep = ("m", "m1", "m2", "c1", "c2", "c_psf1", "c_psf2", "R", "N")
            row.update(_flatten(f"{name}_", {k: res[k] for k in res
                                            if k in keep or k.removesuffix("_err") in keep}))
            reasons.update({f"{name}_{k}": why for k, why in res["reasons"].items()
                            if k.removesuffix("_err") in keep})
        row["reasons"] = "; ".join(f"{k}: {why}" for k, why in reasons.items())
        rows.append(row)
        if with_bins:
            d = run.catalogues[label]
            cat = with_derived_columns(read_catalogue(d), exp.bins, str(d))
            for column, n_bins in exp.bins.items():
                t = boost_in_bins(cat, column, n_bins, selection=selection, n_boot=exp.n_boot,
                                  rng=np.random.default_rng(seed))
                t.insert(0, "label", label)
                binned.setdefault(column, []).append(t)
    table = pd.DataFrame(rows)
    slopes = pd.DataFrame()
    if exp.reference is not None:
        table, slopes = _paired_changes(exp, sums, table, seed)
    return table, {k: pd.concat(v, ignore_index=True) for k, v in binned.items()}, slopes


def _paired_changes(exp: Experiment, sums: dict, table: pd.DataFrame, seed: int):
    """Changes of m and c against the reference point, with paired bootstrap errors, and their
    slopes and tolerances (module docstring)."""
    points = exp.scan_points()
    values = np.array([v for _, v in points], dtype=float)
    ref = [v for _, v in points].index(exp.reference)
    point_sums = [sums[label] for label, _ in points]
    fixed = [("b0", 0.0), ("b1", 1.0)] + ([("bbase", float(exp.baseline_b))]
                                          if exp.baseline_b is not None else [])
    dx = values - values[ref]
    slopes = []
    for name, b in fixed:
        reps = paired_bias_replicates(point_sums, b=b, n_boot=exp.n_boot,
                                      rng=np.random.default_rng(seed))
        for est in BIAS_ESTIMATES:
            d = np.stack([r[est] - reps[ref][est] for r in reps])     # (points, 1 + n_boot)
            table[f"d_{name}_{est}"] = d[:, 0]
            table[f"d_{name}_{est}_err"] = [float(bootstrap_error(di)) for di in d]
            slope = (dx[:, None] * d).sum(axis=0) / (dx**2).sum()
            row = {"b": name, "estimate": est, "slope": float(slope[0]),
                   "slope_err": float(bootstrap_error(slope))}
            if est in exp.tolerances:
                limit = float(exp.tolerances[est])
                row["limit"] = limit
                row["tolerance"] = limit / abs(row["slope"]) if row["slope"] else np.inf
                # The tolerance if the slope is one error steeper than measured.
                row["tolerance_1sigma"] = limit / (abs(row["slope"]) + row["slope_err"])
            slopes.append(row)
    return table, pd.DataFrame(slopes)


def write_results(exp: Experiment, table: pd.DataFrame, binned: dict, out_dir, *, quick: bool,
                  cpu_s: float, command: str, slopes: pd.DataFrame | None = None,
                  notes: list | None = None) -> list[Path]:
    """Tables (CSV + JSON) and figures (PNG) under ``out_dir``; returns the files written.

    ``notes``: lines about the run that the JSON keeps (e.g. ``ExperimentRun.notes``)."""
    from bsm_ml.report.plots import plot_binned, plot_scan

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = exp.name + ("_quick" if quick else "")
    files = [out_dir / f"{stem}.csv", out_dir / f"{stem}.json"]
    with atomic_path(files[0]) as tmp:
        table.to_csv(tmp, index=False)
    meta = {"experiment": exp.name, "description": exp.description, "quick": quick,
            "command": command, "cpu_seconds_fields": round(cpu_s, 1),
            "n_fields_per_point": int(exp.sim_configs(quick)[table["label"].iloc[0]].get(
                "n_fields", 4)),
            "code": code_version(), "notes": list(notes or []),
            "results": json.loads(table.to_json(orient="records"))}
    if slopes is not None and len(slopes):
        meta["reference"] = exp.reference
        meta["slopes"] = json.loads(slopes.to_json(orient="records"))
    write_text_atomic(files[1], json.dumps(meta, indent=1))
    if exp.scan is not None and len(table) > 1:
        files.append(plot_scan(table, exp.scan["key"], out_dir / f"{stem}.png",
                               title=exp.description or exp.name))
    for column, t in binned.items():
        csv = out_dir / f"{stem}_bins_{column}.csv"
        with atomic_path(csv) as tmp:
            t.to_csv(tmp, index=False)
        files += [csv, plot_binned(t, column, out_dir / f"{stem}_bins_{column}.png",
                                   title=exp.description or exp.name)]
    return files
