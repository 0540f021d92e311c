"""Experiments: simulate -> MetaDetection -> m, c and b_sm, as one resumable, parallel run.

An experiment is a YAML file (``training/experiments/NAME.yaml``)::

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
MetaDetection with b = 1, and its catalogue is written atomically to
``RUN_DIR/<scan label>/part-<field>.parquet``; a re-run skips finished fields. Because chi_corr
is linear in b and the selection does not depend on b, the analysis recomputes the catalogues
for b = 0, 1 and b_sm from the stored columns (``bsm_ml.calibrate``) instead of re-running the
images.

Every field's seed comes from the experiment's sim seed (``SimConfig.field_configs``), and the
noise fix of each exposure from ``exposure_rng``: results do not depend on ``--jobs``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from bsm_ml.atomic import write_text_atomic
from bsm_ml.calibrate import (
    BIAS_ESTIMATES,
    Selection,
    bias,
    boost,
    boost_in_bins,
    bootstrap_error,
    paired_bias_replicates,
)
from bsm_ml.catalog import read_catalogue, with_derived_columns, write_catalogue
from bsm_ml.metadetect.run import MetadetectConfig, exposure_rng
from bsm_ml.metadetect.run import run as metadetect_exposure
from bsm_ml.parallel import map_units
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.scene import simulate_field

__all__ = ["Experiment", "load_experiment", "run_experiment", "analyse", "write_results",
           "recorded_cpu_seconds", "EXPERIMENT_DIR"]

#: Where ``bsm-ml experiment NAME`` looks for NAME.yaml (relative to the working directory).
EXPERIMENT_DIR = Path("training") / "experiments"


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


def load_experiment(name_or_path) -> Experiment:
    """An experiment from a YAML path, or by name from ``training/experiments/``."""
    path = Path(name_or_path)
    if not path.suffix:
        path = EXPERIMENT_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in EXPERIMENT_DIR.glob("*.yaml"))
        raise FileNotFoundError(f"{path}: no such experiment (known in {EXPERIMENT_DIR}: {known})")
    return Experiment.from_dict(yaml.safe_load(path.read_text()) or {}, str(path))


def _run_field(unit) -> float:
    """Simulate one field, MetaDetect its variants (b = 1), write its part; CPU seconds."""
    field_id, seed, sim_dict, md_config, out_path = unit
    t0 = time.process_time()
    cfg = SimConfig.from_dict(sim_dict)
    exposures = simulate_field(cfg, np.random.default_rng(seed), field_id=field_id, seed=seed)
    cats = [metadetect_exposure(e, boost=1.0, config=md_config, rng=exposure_rng(e, seed))
            for e in exposures]
    cpu = time.process_time() - t0
    # The CPU time goes beside the part, written first, so a finished part always has it.
    write_text_atomic(Path(out_path).with_suffix(".cpu"), f"{cpu:.3f}\n")
    write_catalogue(pd.concat(cats, ignore_index=True), out_path)
    return cpu


def recorded_cpu_seconds(dirs: dict) -> float:
    """CPU seconds of every finished field of a run (from the ``.cpu`` files beside parts)."""
    return sum(float(p.read_text()) for d in dirs.values() if isinstance(d, Path)
               for p in Path(d).glob("part-*.cpu"))


def run_experiment(exp: Experiment, *, quick: bool = False, run_dir=None, jobs: int = 1,
                   backend: str = "local", scheduler=None, progress: bool = True) -> dict:
    """Run (or resume) every field of every scan point; return {label: catalogue directory}.

    Also returns the CPU seconds spent on fields in this call under the key ``"_cpu_s"``.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir or Path("runs") / (exp.name + ("_quick" if quick else "")))
    units, dirs = [], {}
    for label, sim in exp.sim_configs(quick).items():
        d = run_dir / label.replace("=", "_")
        d.mkdir(parents=True, exist_ok=True)
        dirs[label] = d
        for field_id, seed, field_cfg in SimConfig.from_dict(sim).field_configs():
            part = d / f"part-{field_id}.parquet"
            if not part.exists():
                units.append((field_id, seed, field_cfg.to_dict(), exp.metadetect,
                              str(part.resolve())))  # remote workers: absolute paths
    cpu = 0.0
    with tqdm(total=len(units), desc=exp.name, unit="field", disable=not progress or None) as bar:
        for _, seconds in map_units(_run_field, units, jobs=jobs, backend=backend,
                                    scheduler=scheduler):
            cpu += seconds
            bar.update(1)
    return {**dirs, "_cpu_s": cpu}


def _flatten(prefix: str, result: dict) -> dict:
    out = {}
    for k, v in result.items():
        if isinstance(v, (list, tuple)) and len(v) == 2:
            out[f"{prefix}{k}_1"], out[f"{prefix}{k}_2"] = v
        elif isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = float(v)
    return out


def analyse(exp: Experiment, dirs: dict, *, seed: int = 0):
    """(table, binned, slopes): m, c at b = 0, 1, b_sm per scan point, with the changes against
    the ``reference`` point if there is one; b_sm etc. in bins (dict of tables); the slopes and
    tolerances of the changes (empty without a reference)."""
    selection = Selection.from_dict(exp.selection)
    rows, binned = [], {}
    for label, value in exp.scan_points():
        cat = with_derived_columns(read_catalogue(dirs[label]), exp.bins, str(dirs[label]))
        rng = np.random.default_rng(seed)
        row = {"label": label}
        if exp.scan is not None:
            row[exp.scan["key"]] = value
        bst = boost(cat, selection=selection, n_boot=exp.n_boot, rng=rng)
        row.update(_flatten("", bst.to_dict()))
        corrections = [("b0", 0.0), ("b1", 1.0), ("bsm", bst.b_sm)]
        if exp.baseline_b is not None:
            corrections.append(("bbase", float(exp.baseline_b)))
        for name, b in corrections:
            if not np.isfinite(b):  # no PSF anisotropy: b_sm is undefined
                continue
            res = bias(cat, b=b, selection=selection, n_boot=exp.n_boot,
                       rng=np.random.default_rng(seed)).to_dict()
            keep = ("m", "m1", "m2", "c1", "c2", "c_psf1", "c_psf2", "R", "N")
            row.update(_flatten(f"{name}_", {k: res[k] for k in res
                                            if k in keep or k.removesuffix("_err") in keep}))
        rows.append(row)
        for column, n_bins in exp.bins.items():
            t = boost_in_bins(cat, column, n_bins, selection=selection, n_boot=exp.n_boot,
                              rng=np.random.default_rng(seed))
            t.insert(0, "label", label)
            binned.setdefault(column, []).append(t)
    table = pd.DataFrame(rows)
    slopes = pd.DataFrame()
    if exp.reference is not None:
        table, slopes = _paired_changes(exp, dirs, table, selection, seed)
    return table, {k: pd.concat(v, ignore_index=True) for k, v in binned.items()}, slopes


def _paired_changes(exp: Experiment, dirs: dict, table: pd.DataFrame, selection: Selection,
                    seed: int):
    """Changes of m and c against the reference point, with paired bootstrap errors, and their
    slopes and tolerances (module docstring)."""
    points = exp.scan_points()
    values = np.array([v for _, v in points], dtype=float)
    ref = [v for _, v in points].index(exp.reference)
    cats = [read_catalogue(dirs[label]) for label, _ in points]
    fixed = [("b0", 0.0), ("b1", 1.0)] + ([("bbase", float(exp.baseline_b))]
                                          if exp.baseline_b is not None else [])
    dx = values - values[ref]
    slopes = []
    for name, b in fixed:
        reps = paired_bias_replicates(cats, b=b, selection=selection, n_boot=exp.n_boot,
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
                  cpu_s: float, command: str, slopes: pd.DataFrame | None = None) -> list[Path]:
    """Tables (CSV + JSON) and figures (PNG) under ``out_dir``; returns the files written."""
    from bsm_ml.report.plots import plot_binned, plot_scan

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = exp.name + ("_quick" if quick else "")
    files = [out_dir / f"{stem}.csv", out_dir / f"{stem}.json"]
    table.to_csv(files[0], index=False)
    meta = {"experiment": exp.name, "description": exp.description, "quick": quick,
            "command": command, "cpu_seconds_fields": round(cpu_s, 1),
            "n_fields_per_point": int(exp.sim_configs(quick)[table["label"].iloc[0]].get(
                "n_fields", 4)),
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
        t.to_csv(csv, index=False)
        files += [csv, plot_binned(t, column, out_dir / f"{stem}_bins_{column}.png",
                                   title=exp.description or exp.name)]
    return files
