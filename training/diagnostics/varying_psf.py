"""The varying-PSF experiment: the same fields MetaDetected with the PSF at each cell and with
the PSF at the image centre only (docs/method.md 12; docs/results.md, "A PSF varying across the
field").

    python -m training.diagnostics.varying_psf [--quick] [--run-dir runs/varying_psf]
        [--out docs/figures/varying_psf] [--experiment training/experiments/varying_psf.yaml]
        [--fields SETUP=N ...] [--errors bootstrap|jackknife] [--shard I/N | --analyse-only]

The experiment YAML (``bsm-ml experiment varying_psf`` runs its ``local`` half alone) defines
the fields; here every field is simulated once and run through MetaDetection (b = 1) with
``psf_evaluation: centre`` and ``local``, each catalogue written atomically to
``RUN_DIR/<evaluation>/<scan label>/part-<field>.parquet`` with its CPU seconds beside it (a
re-run skips finished fields). The analysis gives, per set-up and evaluation, in bins of x (one
per grid column; the local PSF ellipticity, which depends on x alone, with them): c_psf1 at b = 0, 1 and
at the constant-PSF b_sm of the set-up (``CONSTANT_PSF_BSM``), the bin's own b_sm, and the bin's
PSF e1 from the simulated pattern.

``--fields ground=40`` runs that many fields of a set-up instead of the YAML's ``n_fields``
(the first fields are the same ones: field seeds depend on the index only). ``--errors``:
``bootstrap`` (the library's bootstrap over fields, ``n_boot`` of the YAML) or ``jackknife``
(delete-one over fields: sigma^2 = (N - 1) / N sum_i (t_i - t_bar)^2 for the estimate t_i
without field i; every field keeps its matched variants together). The bootstrap of a ratio
over few fields is biased low in its spread; the jackknife is the standard error estimate for a
smooth statistic at N of tens of fields. ``--shard I/N`` runs the fields whose index is I
modulo N and stops before the analysis (several processes share a run); ``--analyse-only``
analyses the fields finished so far.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from bsm_ml.atomic import write_text_atomic
from bsm_ml.calibrate import Selection, bias, boost, boost_in_bins
from bsm_ml.catalog import read_catalogue, write_catalogue
from bsm_ml.metadetect.pipeline import exposure_rng
from bsm_ml.metadetect.pipeline import run as metadetect_exposure
from bsm_ml.report.experiment import load_experiment
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.scene import SETUPS, simulate_field

#: The scalar b_sm of a constant PSF of the same set-up, sharp cuts (docs/results.md 9.1 at
#: eps_PSF = 0.05, 11): the value a varying-PSF analysis should reproduce.
CONSTANT_PSF_BSM = {"euclid": (1.134, 0.005), "ground": (1.040, 0.007)}

#: Constant-PSF leakage c_psf1(b = 0) / eps_PSF (docs/results.md 9.1, 11): the centre-only
#: analysis (p = 0) should leave this times the local PSF e1.
LEAKAGE_PER_E1 = {"euclid": 0.308, "ground": 2.06}

EVALUATIONS = ("centre", "local")


def _run_field(field_id, seed, sim_dict, md_config, out_paths) -> float:
    t0 = time.process_time()
    cfg = SimConfig.from_dict(sim_dict)
    exposures = simulate_field(cfg, np.random.default_rng(seed), field_id=field_id, seed=seed)
    cpu_sim = time.process_time() - t0
    for evaluation, path in out_paths.items():
        t1 = time.process_time()
        md = {**md_config, "psf_evaluation": evaluation}
        cats = [metadetect_exposure(e, boost=1.0, config=md, rng=exposure_rng(e, seed))
                for e in exposures]
        # The simulation's CPU time is counted once, with the first evaluation.
        cpu = time.process_time() - t1 + (cpu_sim if evaluation == EVALUATIONS[0] else 0.0)
        write_text_atomic(Path(path).with_suffix(".cpu"), f"{cpu:.3f}\n")
        write_catalogue(pd.concat(cats, ignore_index=True), path)
    return time.process_time() - t0


def column_edges(image_size: int, setup: str, spacing_arcsec: float) -> np.ndarray:
    """x bin edges halfway between the grid columns (one bin per column)."""
    spacing = spacing_arcsec / SETUPS[setup].pixel_scale
    n_side = max(int(image_size // spacing), 1)
    ticks = (image_size - 1) / 2.0 + (np.arange(n_side) - (n_side - 1) / 2.0) * spacing
    inner = 0.5 * (ticks[1:] + ticks[:-1])
    return np.concatenate([[-np.inf], inner, [np.inf]])


def _fixed_b_in_bins(cat, column, edges, b, selection, n_boot, seed):
    """c_psf1 (and its error) at a fixed b in bins of ``column`` (rows binned on their own
    value in every mcal type, as boost_in_bins does)."""
    values = cat[column].to_numpy(float)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sub = cat[(values >= lo) & (values < hi)]
        res = bias(sub, b=b, selection=selection, n_boot=n_boot,
                   rng=np.random.default_rng(seed))
        out.append((res.c_psf1, res.c_psf1_err))
    return np.array(out)


#: The per-bin estimates of :func:`_bin_estimates`, each with an ``_err`` column.
ESTIMATES = ("c_psf1_b0", "c_psf1_b1", "c_psf1_bconst", "b_sm")


def _bin_estimates(cat, column, edges, b_const, selection, n_boot, seed) -> pd.DataFrame:
    """The bin table of ``boost_in_bins`` with c_psf1 at ``b_const`` added (bootstrap errors,
    ``n_boot`` resamples; n_boot = 0 for the estimates alone)."""
    t = boost_in_bins(cat, column, edges, selection=selection, n_boot=n_boot,
                      rng=np.random.default_rng(seed))
    fixed = _fixed_b_in_bins(cat, column, edges, b_const, selection, n_boot, seed)
    return t.assign(c_psf1_bconst=fixed[:, 0], c_psf1_bconst_err=fixed[:, 1])


def _bin_estimate_arrays(cat, *, column, edges, b_const, selection, seed) -> dict:
    """The :data:`ESTIMATES` of :func:`_bin_estimates` without errors, as arrays."""
    t = _bin_estimates(cat, column, edges, b_const, selection, 0, seed)
    return {k: t[k].to_numpy(float) for k in ESTIMATES}


def jackknife_errors(cat, estimate) -> dict:
    """Delete-one-field jackknife errors of ``estimate(cat) -> {name: array}``.

    sigma^2 = (N - 1) / N sum_i (t_i - mean_i t_i)^2 over the N fields (``field_id``), t_i the
    estimate without field i (its matched variants leave with it). NaN with fewer than 3 fields.
    """
    fields = pd.unique(cat["field_id"].astype(str))
    ids = cat["field_id"].astype(str).to_numpy()
    if len(fields) < 3:
        return {k: np.full(np.shape(v), np.nan) for k, v in estimate(cat).items()}
    reps = [estimate(cat[ids != f]) for f in fields]
    n = len(fields)
    out = {}
    for k in reps[0]:
        t = np.array([r[k] for r in reps], dtype=float)
        out[k] = np.sqrt((n - 1) / n * ((t - t.mean(axis=0)) ** 2).sum(axis=0))
    return out


def analyse(exp, dirs, quick: bool, seed: int = 0, errors: str = "bootstrap"):
    selection = Selection.from_dict(exp.selection)
    rows, wholes = [], []
    for (evaluation, label, setup), d in dirs.items():
        cat = read_catalogue(d)
        sim = exp.sim_configs(quick)[label]
        n = sim["image_size"]
        e1_span = sim["psf_variation"]["e1"]["x"]
        b_const, b_const_err = CONSTANT_PSF_BSM[setup]
        whole = boost(cat, selection=selection, n_boot=exp.n_boot,
                      rng=np.random.default_rng(seed))
        wholes.append({"evaluation": evaluation, "setup": setup, "b_sm": whole.b_sm,
                       "b_sm_err": whole.b_sm_err})
        column = "x"
        edges = column_edges(n, setup, sim.get("grid_spacing_arcsec", 9.0))
        if True:
            t = _bin_estimates(cat, column, edges, b_const, selection, exp.n_boot, seed)
            if errors == "jackknife":
                jk = jackknife_errors(cat, functools.partial(
                    _bin_estimate_arrays, column=column, edges=edges, b_const=b_const,
                    selection=selection, seed=seed))
                for k in ESTIMATES:
                    t[k + "_bootstrap_err"] = t[k + "_err"]
                    t[k + "_err"] = jk[k]
            # The bin's PSF e1 from the simulated pattern at the bin's mean x, and the rows'
            # own PSF polarisation (of the +eps variant: psf_sign x psf_chi1; the centre-only
            # analysis has the centre's everywhere). The pattern depends on x alone, so bins
            # of the local PSF ellipticity are these bins.
            e1 = e1_span * (t["mean"].to_numpy() / (n - 1) - 0.5)
            ns = (cat["mcal_type"] == "noshear").to_numpy()
            xs = cat["x"].to_numpy(float)
            plus = (cat["psf_chi1"] * cat["psf_sign"]).to_numpy(float)
            chi_plus = [float(np.mean(plus[ns & (xs >= lo) & (xs < hi)]))
                        for lo, hi in zip(edges[:-1], edges[1:])]
            rows.append(pd.DataFrame({
                "evaluation": evaluation, "setup": setup, "column": column, "bin": t["bin"],
                "mean": t["mean"], "n": t["n"], "psf_e1": e1, "psf_chi1_plus": chi_plus,
                "leakage_expected": LEAKAGE_PER_E1[setup] * e1,
                "c_psf1_b0": t["c_psf1_b0"], "c_psf1_b0_err": t["c_psf1_b0_err"],
                "c_psf1_b1": t["c_psf1_b1"], "c_psf1_b1_err": t["c_psf1_b1_err"],
                "c_psf1_bconst": t["c_psf1_bconst"], "c_psf1_bconst_err": t["c_psf1_bconst_err"],
                "b_const": b_const, "b_const_err": b_const_err,
                "b_sm": t["b_sm"], "b_sm_err": t["b_sm_err"], "n_fields": cat["field_id"].nunique(),
                "errors": errors,
                **{k + "_bootstrap_err": t[k + "_bootstrap_err"] for k in ESTIMATES
                   if k + "_bootstrap_err" in t}}))
    return pd.concat(rows, ignore_index=True), pd.DataFrame(wholes)


def verdicts(table: pd.DataFrame) -> list[dict]:
    """The pass criteria of docs/results.md section 16, per set-up."""
    from scipy import stats

    out = []
    for setup, t in table[table.column == "x"].groupby("setup"):
        a = t[t.evaluation == "centre"]
        b = t[t.evaluation == "local"]
        dev = np.abs(a.c_psf1_b1 - a.leakage_expected)
        a_ok = bool(((dev < 3 * a.c_psf1_b1_err) | (dev < 0.15 * np.abs(a.leakage_expected))
                     ).all())
        chi2_a = float(((a.c_psf1_b1 / a.c_psf1_b1_err) ** 2).sum())
        z = b.c_psf1_bconst / b.c_psf1_bconst_err
        chi2_b = float((z**2).sum())
        p_b = float(stats.chi2.sf(chi2_b, len(b)))
        outer = b[np.abs(b.psf_e1) >= 0.03]
        w = 1 / outer.b_sm_err**2
        b_comb = float((w * outer.b_sm).sum() / w.sum())
        b_comb_err = float(1 / np.sqrt(w.sum()))
        b_const, b_const_err = float(b.b_const.iloc[0]), float(b.b_const_err.iloc[0])
        dz = (b_comb - b_const) / np.hypot(b_comb_err, b_const_err)
        out.append({"setup": setup, "a_follows_leakage": a_ok, "a_chi2_vs_zero": chi2_a,
                    "a_pass": a_ok and chi2_a > 100, "b_max_abs_z": float(np.abs(z).max()),
                    "b_chi2_vs_zero": chi2_b, "b_p_value": p_b,
                    "b_nulls": bool(np.abs(z).max() < 3 and p_b > 0.01),
                    "b_sm_bins_combined": b_comb, "b_sm_bins_combined_err": b_comb_err,
                    "b_sm_constant_psf": b_const, "b_sm_z": float(dz),
                    "b_sm_agrees": bool(abs(dz) < 3)})
    return out


def plot(table: pd.DataFrame, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = table[table.column == "x"]
    setups = list(dict.fromkeys(t.setup))
    fig, axes = plt.subplots(1, len(setups), figsize=(6 * len(setups), 4), squeeze=False)
    for ax, setup in zip(axes[0], setups):
        s = t[t.setup == setup]
        for evaluation, col, label, fmt in (
                ("centre", "c_psf1_b1", "(a) centre PSF, any b", "o"),
                ("local", "c_psf1_b1", "(b) local PSF, b = 1", "s"),
                ("local", "c_psf1_bconst", "(b) local PSF, constant-PSF b_sm", "D")):
            r = s[s.evaluation == evaluation]
            ax.errorbar(r.psf_e1, r[col], r[col + "_err"], fmt=fmt, ms=4, capsize=2,
                        label=label)
        r = s[s.evaluation == "centre"]
        ax.plot(r.psf_e1, r.leakage_expected, "k:", lw=1, label="constant-PSF leakage x e1")
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_xlabel("PSF e1 of the x bin")
        ax.set_ylabel("c$_{psf,1}$")
        ax.set_title(setup)
        ax.legend(fontsize=7)
    fig.suptitle("PSF e1 from -0.06 to +0.06 across x: c_psf1 in bins of x", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", type=Path,
                    default=Path("training") / "experiments" / "varying_psf.yaml")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--run-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("docs") / "figures" / "varying_psf")
    ap.add_argument("--fields", action="append", default=[], metavar="SETUP=N",
                    help="run N fields of SETUP instead of the experiment's n_fields")
    ap.add_argument("--errors", choices=("bootstrap", "jackknife"), default="bootstrap")
    ap.add_argument("--shard", default=None, metavar="I/N",
                    help="run only the fields with index I modulo N; no analysis")
    ap.add_argument("--analyse-only", action="store_true",
                    help="analyse the fields finished so far; run none")
    args = ap.parse_args(argv)
    shard = (0, 1)
    if args.shard is not None:
        i, _, n = args.shard.partition("/")
        if not (i.isdigit() and n.isdigit() and 0 <= int(i) < int(n)):
            ap.error(f"--shard {args.shard!r}: expected I/N with 0 <= I < N")
        shard = (int(i), int(n))
    exp = load_experiment(args.experiment)
    n_fields = {}
    for item in args.fields:
        setup, _, n = item.partition("=")
        if setup not in CONSTANT_PSF_BSM or not n.isdigit() or int(n) < 1:
            ap.error(f"--fields {item!r}: expected SETUP=N with SETUP one of "
                     f"{sorted(CONSTANT_PSF_BSM)} and N a positive integer")
        n_fields[setup] = int(n)
    stem = exp.name + ("_quick" if args.quick else "")
    run_dir = args.run_dir or Path("runs") / stem
    dirs, cpu = {}, 0.0
    sims = exp.sim_configs(args.quick)
    for label, sim in sims.items():
        setup = sim["setup"]
        if setup in n_fields:
            sim["n_fields"] = n_fields[setup]
        for evaluation in EVALUATIONS:
            d = run_dir / evaluation / label.replace("=", "_")
            d.mkdir(parents=True, exist_ok=True)
            dirs[(evaluation, label, setup)] = d
        for index, (field_id, seed, field_cfg) in enumerate(
                SimConfig.from_dict(sim).field_configs()):
            paths = {ev: dirs[(ev, label, setup)] / f"part-{field_id}.parquet"
                     for ev in EVALUATIONS}
            if (args.analyse_only or index % shard[1] != shard[0]
                    or all(p.exists() for p in paths.values())):
                continue
            cpu += _run_field(field_id, seed, field_cfg.to_dict(), exp.metadetect, paths)
            print(f"{label} {field_id}: {cpu:.0f} CPU-s so far", flush=True)
    if args.shard is not None:
        return 0
    recorded = sum(float(p.read_text()) for d in dirs.values() for p in d.glob("part-*.cpu"))
    table, whole = analyse(exp, dirs, args.quick, errors=args.errors)
    result = verdicts(table)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / f"{stem}.csv", index=False)
    meta = {"experiment": exp.name, "quick": args.quick,
            "command": "python -m training.diagnostics.varying_psf"
                       + (" --quick" if args.quick else "")
                       + "".join(f" --fields {f}" for f in args.fields)
                       + f" --errors {args.errors}",
            "cpu_seconds_fields": round(recorded, 1),
            "whole_field_b_sm": json.loads(whole.to_json(orient="records")),
            "verdicts": result, "bins": json.loads(table.to_json(orient="records"))}
    write_text_atomic(args.out / f"{stem}.json", json.dumps(meta, indent=1))
    plot(table, args.out / f"{stem}.png")
    pd.set_option("display.width", 200)
    print(table.drop(columns=["b_const", "b_const_err"]).to_string(float_format="%.4g"))
    print(whole.to_string())
    for r in result:
        print(r)
    print(f"CPU seconds of the fields: {recorded:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
