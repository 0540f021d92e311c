"""Calibration and power of ``bsm_ml.validate.compare`` on synthetic catalogues with a known
b(x) (``bsm_ml.testing``; docs/compare.md, "Calibration and power").

    python training/compare_power.py --part select [--select-pairs 40] [--n 10000]
    python training/compare_power.py --part select-large [--large-pairs 4]   # 3e5 rows
    python training/compare_power.py --part null [--pairs 100] [--n 10000]
    python training/compare_power.py --part power [--power-pairs 20] [--n 10000]
    python training/compare_power.py --part headline     # the 3e5-row case

Plan and criteria (fixed before the runs):

- select (run first; it decides the overall statistic, then null, power and headline are run
  once with it): the candidates of ``CANDIDATES`` on the same pairs, 40 per case, seeds
  50000 + i / 60000 + i (none of the other studies'), ``--n`` rows, the quick trees below.
  Cases: null; shifted null (the data's sizes x1.2, b the same function: the distributions
  differ, the b(x) do not); size (extra 1.5 (r_half - 0.3")); population (sizes x1.2 and
  extra ``bsm_ml.testing.size_term``, amplitude 0.3: not linear); detector (c = 1e-2 along
  the PSF). First selection (2026-12-17 morning): max-T, the smooth test of degree 1 and 2
  and the Bonferroni combinations of max-T with each; the smooth test of degree 1 was chosen.
  Second selection (2026-12-17 afternoon, written before its runs): max-T and the smooth test
  of degree 1 (the current choice) as references; the selected smooth test (Schwarz rule
  over the constant and one feature's Legendre terms, docs/method.md 8.10) with degree 1 and
  with degree <= 2; and 2 min(selected 1, smooth 1), which keeps the full smooth test's
  reach for a difference spread over several features. Amended before any 1e4-row result
  was read, after the first select-large pair (selected test: the constant picked, p set by
  the 2-component models' tails in its union bound): the min-p smooth test of degree 1 (the
  smallest of the constant's, every feature's and the full model's own p, against the same
  minimum on the null draws; Bonferroni over the models beyond them).
  Criteria: a candidate qualifies if its rejection at 0.05 in both null cases is 5% within
  2 binomial sigma (3.4% for 40 pairs); among those, the largest mean rejection at 0.01 over
  the three alternatives; candidates within 1/40 of the best tie. Second selection only: ties
  are broken by the smallest median p over the ``select-large`` pairs, and candidates within
  a factor 2 of that median tie again; a final tie goes to the simpler (one test before a
  combination, lower degree, the current choice before a new one).
- select-large (second selection only, with select): ``--large-pairs`` pairs of 3e5 rows of
  the 3e5-row case below (size term 0.6 (r_half - 0.3"), r_half 0.1-0.7", the default trees)
  with seeds 80000 + i / 90000 + i, other than the reported pairs; every candidate's p, and
  where the power goes: the Wald statistic of every model of the family, the full test's W,
  K and Satterthwaite degrees of freedom, and the ideal test that knows the shape with the
  clustered errors (the projection of both sides' residuals on f = r_half - 0.3" alone).
  With ``--exposures 1000`` (a diagnostic, not part of the choice): the same with ten times
  more fields of a tenth of the rows each.
- null: ``--pairs`` independent (data, simulation) pairs from the same generator (data seed
  10000 + i, simulation seed 20000 + i), ``--n`` rows each. The rejection rate of p_value and
  of p_global at 0.05 must be 5% within 2 binomial sigma (sqrt(0.05 0.95 / pairs)), and the
  p-values uniform (KS p > 0.01).
- power: the data's b has an extra size term A (r_half - 0.3") (the issue's mismatch is
  A = 0.6) for A in ``AMPLITUDES``, 20 pairs each; the rejection rate at alpha = 0.01 against
  A, beside the oracle: the power of the best test that knows the shape of the difference
  (a matched filter on the data rows, z = A sqrt(sum (f s)^2) / sigma_t with f = r - 0.3",
  its variance doubled for two equally large catalogues), at the same alpha.
- headline: two catalogues of 3e5 rows, the size term 0.6 (r_half - 0.3") with r_half uniform
  in 0.1-0.7" (the issue's setting), seeds 10000 / 20000; the same with A = 0 (null); and
  the slow test's pair (seeds 70 / 71); the default trees (the quick ones below fit b = 19
  where s is tiny and the trees refuse such a model); with the ideal test of select-large.

Models: trees on the features b_true depends on (mag_w, r_half_arcsec, psf_r2_arcsec2,
abs_chi_perp), 30 iterations, so that a pair costs about a CPU-second (the comparison's
statistics do not depend on the model class).
Writes select.csv + select.json, select_large.csv + select_large.json, null.csv +
null.json, power.csv + power.json + power.png, headline.json to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats
from threadpoolctl import threadpool_limits

from bsm_ml.surrogate import GBTBoost
from bsm_ml.surrogate.features import null_target, training_rows
from bsm_ml.testing import boost_catalogue, observed_catalogue
from bsm_ml.testing import size_term as testing_size_term
from bsm_ml.validate import compare, compare_models

ROOT = Path(__file__).resolve().parents[1]
AMPLITUDES = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
FEATURES = ("mag_w", "r_half_arcsec", "psf_r2_arcsec2", "abs_chi_perp")


def quick_gbt():
    return GBTBoost(mode="data", features=FEATURES, max_iter=30, learning_rate=0.3,
                    n_iter_no_change=5, min_samples_leaf=500)


def size_term(amplitude):
    return (lambda r: amplitude * (np.asarray(r) - 0.3)) if amplitude else None


def pair(i, n, amplitude, model, **kw):
    data = observed_catalogue(np.random.default_rng(10_000 + i), n,
                              extra_b=size_term(amplitude), **kw)
    sim = boost_catalogue(np.random.default_rng(20_000 + i), n, **kw)[0]
    # the test uses the noshear rows; without the sheared ones the additive bias is skipped
    data = data[data["mcal_type"] == "noshear"]
    return compare(data, sim, model=model, seed=i, alpha=0.01)


def oracle_z(n, amplitude, **kw):
    """z of the matched filter for the size term (module docstring), on one large draw."""
    cat, b = boost_catalogue(np.random.default_rng(1), n, **kw)
    rows = training_rows(cat)
    t, s, _ = null_target(cat[rows])
    fs = (cat["r_half_arcsec"].to_numpy()[rows] - 0.3) * s
    sigma = np.std(t - b[rows] * s)
    return amplitude * np.sqrt(np.sum(fs**2)) / sigma / np.sqrt(2.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=100, help="null pairs")
    ap.add_argument("--power-pairs", type=int, default=20, help="pairs per amplitude")
    ap.add_argument("--n", type=int, default=10_000, help="rows per catalogue")
    ap.add_argument("--select-pairs", type=int, default=40, help="pairs per selection case")
    ap.add_argument("--large-pairs", type=int, default=4, help="pairs of select-large")
    ap.add_argument("--exposures", type=int, default=100,
                    help="exposures (fields) per catalogue in select-large")
    ap.add_argument("--part", choices=("select", "select-large", "null", "power", "headline"),
                    required=True,
                    help="which study (module docstring); each writes its own files")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "compare_power")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    words = sys.argv[1:] if argv is None else argv
    summary = {"command": "python training/compare_power.py " + " ".join(words)}

    if args.part == "headline":
        out = {}
        kw = dict(r_half_range=(0.1, 0.7))
        # (name, data seed, simulation seed, compare seed, amplitude): the pair reported
        # since 2026-12-16, its null twin, and the slow test's pair (seeds 70 / 71)
        cases = (("0.6", 10_000, 20_000, 0, 0.6), ("0.0", 10_000, 20_000, 0, 0.0),
                 ("0.6, seeds 70/71", 70, 71, 7, 0.6))
        for name, seed_d, seed_s, seed, amplitude in cases:
            t0 = time.process_time()
            data = observed_catalogue(np.random.default_rng(seed_d), 300_000,
                                      extra_b=size_term(amplitude), **kw)
            data = data[data["mcal_type"] == "noshear"]
            sim = boost_catalogue(np.random.default_rng(seed_s), 300_000, **kw)[0]
            rep = compare(data, sim, model=GBTBoost(mode="data"), seed=seed, alpha=0.01)
            r = rep.table[rep.table["feature"] == "r_half_arcsec"]
            shape = size_term(1.0)
            bd, psd = ideal_clustered(data, rep.model_sim, shape, as_data=True)
            bs, pss = ideal_clustered(sim, rep.model_sim, shape, as_data=False)
            sd = float(np.sqrt(psd.T @ psd + pss.T @ pss)[0, 0])
            out[name] = {
                "ideal_z_expected": amplitude / sd, "ideal_z": float((bd - bs)[0] / sd),
                "p_value": rep.p_value, "p_global": rep.p_global, "p_bins": rep.p_bins,
                "p_smooth": rep.p_smooth, "W": rep.smooth_chi2, "K": rep.smooth_dof,
                "p_selected": rep.p_selected, "selected_model": rep.selected_model,
                "p_min": rep.p_min, "min_p_model": rep.min_p_model,
                "T": rep.statistic,
                "features_driving": rep.features_driving,
                "r_half_bins": r[["mean", "delta", "delta_err", "significance"]].round(4)
                .to_dict(orient="list"),
                "min_detectable": rep.min_detectable, "cpu_s": time.process_time() - t0,
                "oracle_z": oracle_z(300_000, amplitude, **kw)}
            print(name, json.dumps(out[name], indent=1), flush=True)
            print(rep.summary(), flush=True)
        (args.out / "headline.json").write_text(json.dumps({**summary, **out}, indent=1))
        return 0

    if args.part == "select":
        return select_study(args, summary)
    if args.part == "select-large":
        return select_large_study(args, summary)
    if args.part == "null":
        return null_study(args, summary)
    return power_study(args, summary)


#: The selection study's cases (module docstring): name -> observed-catalogue keywords.
SELECT_CASES = {
    "null": {},
    "shifted null": {"size_scale": 1.2},
    "size": {"extra_b": size_term(1.5)},
    "population": {"size_scale": 1.2, "extra_b": lambda r: testing_size_term(r, 0.3)},
    "detector": {"c_detector": 1e-2},
}

#: The candidate overall p-values of the (second) selection study, from the p-values of
#: (max-T, smooth 1, selected 1, selected 2, min-p 1).
CANDIDATES = {
    "max-T (bins)": lambda b, s1, l1, l2, m1: b,
    "smooth, degree 1": lambda b, s1, l1, l2, m1: s1,
    "selected, degree 1": lambda b, s1, l1, l2, m1: l1,
    "selected, degree <= 2": lambda b, s1, l1, l2, m1: l2,
    "2 min(selected 1, smooth 1)": lambda b, s1, l1, l2, m1: min(1.0, 2 * min(l1, s1)),
    "min-p, degree 1": lambda b, s1, l1, l2, m1: m1,
}


def candidate_p(data, sim, model, seed):
    """(report, p of every input of CANDIDATES, the degree-2 report) for one pair."""
    rep = compare(data, sim, model=model, seed=seed, alpha=0.01, smooth_degree=1)
    rep2 = compare_models(rep.model_data, rep.model_sim, data, sim_catalogue=sim, seed=seed,
                          alpha=0.01, smooth_degree=2)
    return rep, (rep.p_bins, rep.p_smooth, rep.p_selected, rep2.p_selected, rep.p_min), rep2


def select_study(args, summary) -> int:
    """Every candidate statistic on the same pairs, seeds 50000 + i (data) and 60000 + i
    (simulations), apart from the other studies' (module docstring)."""
    t0 = time.process_time()
    rows = []
    for case, kw in SELECT_CASES.items():
        for i in range(args.select_pairs):
            data = observed_catalogue(np.random.default_rng(50_000 + i), args.n, **kw)
            data = data[data["mcal_type"] == "noshear"]
            sim = boost_catalogue(np.random.default_rng(60_000 + i), args.n)[0]
            rep, p, rep2 = candidate_p(data, sim, quick_gbt(), i)
            rows.append({"case": case, "pair": i, "p_bins": p[0], "p_smooth1": p[1],
                         "p_selected1": p[2], "p_selected2": p[3], "p_min1": p[4],
                         "selected1": rep.selected_model, "selected2": rep2.selected_model,
                         "min_p_model": rep.min_p_model,
                         **{k: f(*p) for k, f in CANDIDATES.items()}})
        print(case, flush=True)
    sel = pd.DataFrame(rows)
    sel.to_csv(args.out / "select.csv", index=False)
    table = []
    for name in CANDIDATES:
        r = {"statistic": name}
        for case in SELECT_CASES:
            ps = sel.loc[sel["case"] == case, name]
            level = 0.05 if "null" in case else 0.01
            r[f"{case} ({level})"] = float(np.mean(ps < level))
        r["mean power"] = float(np.mean([r[f"{c} (0.01)"] for c in SELECT_CASES
                                         if "null" not in c]))
        table.append(r)
    table = pd.DataFrame(table)
    summary["select"] = {"pairs_per_case": args.select_pairs, "n": args.n,
                         "cpu_s": round(time.process_time() - t0, 1),
                         "binomial_sigma_at_0.05": float(np.sqrt(0.05 * 0.95 / args.select_pairs)),
                         "table": table.round(4).to_dict(orient="records")}
    print(table.to_string(index=False), flush=True)
    (args.out / "select.json").write_text(json.dumps(summary, indent=1))
    return 0


def ideal_clustered(cat, model_sim, amplitude_shape, as_data, by="field"):
    """(beta, psi): the projection of the simulation model's residual per unit s on the one
    known shape f(r_half) (no constant), with its field-clustered influences (``by="row"``:
    rows as units): one side of the ideal test that knows the shape, with the comparison's
    own error model."""
    from bsm_ml.surrogate.features import TRUTH_COLUMNS, feature_table
    from bsm_ml.validate.comparison import projection_estimate
    sub = cat[training_rows(cat)]
    if as_data:
        sub = sub.drop(columns=[c for c in TRUTH_COLUMNS if c in sub.columns])
    t, s, _ = null_target(sub)
    b = model_sim.predict(feature_table(sub, model_sim.features_))
    ok = np.isfinite(t) & (s > 0) & np.isfinite(b)
    f = amplitude_shape(sub["r_half_arcsec"].to_numpy()[ok])
    unit, units = pd.factorize(sub["field_id"].to_numpy()[ok])
    if by == "row":
        unit, units = np.arange(int(ok.sum())), np.arange(int(ok.sum()))
    return projection_estimate(f[:, None], (t - b * s)[ok], s[ok], unit, len(units))


def select_large_study(args, summary) -> int:
    """The 3e5-row case on pairs of seeds 80000 + i / 90000 + i (module docstring): every
    candidate's p and where the power goes."""
    t0 = time.process_time()
    rows = []
    kw = dict(r_half_range=(0.1, 0.7), n_exposures=args.exposures)
    z_rows = oracle_z(300_000, 0.6, **kw)
    for i in range(args.large_pairs):
        data = observed_catalogue(np.random.default_rng(80_000 + i), 300_000,
                                  extra_b=size_term(0.6), **kw)
        data = data[data["mcal_type"] == "noshear"]
        sim = boost_catalogue(np.random.default_rng(90_000 + i), 300_000, **kw)[0]
        rep, p, rep2 = candidate_p(data, sim, GBTBoost(mode="data"), i)
        shape = size_term(1.0)
        bd, psd = ideal_clustered(data, rep.model_sim, shape, as_data=True)
        bs, pss = ideal_clustered(sim, rep.model_sim, shape, as_data=False)
        sd = float(np.sqrt(psd.T @ psd + pss.T @ pss)[0, 0])
        psd_r = ideal_clustered(data, rep.model_sim, shape, as_data=True, by="row")[1]
        pss_r = ideal_clustered(sim, rep.model_sim, shape, as_data=False, by="row")[1]
        sd_rows = float(np.sqrt(psd_r.T @ psd_r + pss_r.T @ pss_r)[0, 0])
        row = {"pair": i, "p_bins": p[0], "p_smooth1": p[1], "p_selected1": p[2],
               "p_selected2": p[3], **{k: f(*p) for k, f in CANDIDATES.items()},
               "W_full": rep.smooth_chi2, "K_full": rep.smooth_dof,
               "selected1": rep.selected_model, "W_selected1": rep.selected_chi2,
               "selected2": rep2.selected_model, "W_selected2": rep2.selected_chi2,
               "p_min1": p[4], "min_p_model": rep.min_p_model,
               "ideal_z_expected": 0.6 / sd, "ideal_z": float((bd - bs)[0] / sd),
               "ideal_z_expected_rows": 0.6 / sd_rows,
               "oracle_z_rows": z_rows,
               "cpu_s": time.process_time() - t0}
        print(json.dumps(row), flush=True)
        print(rep.summary(), flush=True)
        rows.append(row)
    large = pd.DataFrame(rows)
    stem = "select_large" + ("" if args.exposures == 100 else f"_{args.exposures}_exposures")
    large.to_csv(args.out / f"{stem}.csv", index=False)
    summary["select_large"] = {"pairs": args.large_pairs, "cpu_s": round(time.process_time()
                                                                        - t0, 1),
                               "median_p": {k: float(large[k].median()) for k in CANDIDATES}}
    print(json.dumps(summary["select_large"], indent=1), flush=True)
    (args.out / f"{stem}.json").write_text(json.dumps(summary, indent=1))
    return 0


#: The p-values whose calibration the null study reports.
NULL_P = ("p_value", "p_global", "p_bins", "p_smooth", "p_selected", "p_min")


def null_study(args, summary) -> int:
    t0 = time.process_time()
    rows = []
    for i in range(args.pairs):
        rep = pair(i, args.n, 0.0, quick_gbt())
        rows.append({"pair": i, "p_value": rep.p_value, "p_global": rep.p_global,
                     "p_bins": rep.p_bins, "p_smooth": rep.p_smooth,
                     "p_selected": rep.p_selected, "p_min": rep.p_min, "T": rep.statistic,
                     "W": rep.smooth_chi2, "K": rep.smooth_dof})
    null = pd.DataFrame(rows)
    null.to_csv(args.out / "null.csv", index=False)
    cpu_null = time.process_time() - t0
    sigma = np.sqrt(0.05 * 0.95 / args.pairs)
    summary["null"] = {
        "pairs": args.pairs, "n": args.n, "cpu_s": round(cpu_null, 1),
        "binomial_sigma_at_0.05": sigma,
        **{f"rejection_{k}_0.05": float(np.mean(null[k] < 0.05)) for k in NULL_P},
        **{f"rejection_{k}_0.01": float(np.mean(null[k] < 0.01)) for k in NULL_P},
        **{f"ks_{k}": float(stats.kstest(null[k], "uniform").pvalue) for k in NULL_P}}
    print(json.dumps(summary["null"], indent=1), flush=True)
    (args.out / "null.json").write_text(json.dumps(summary, indent=1))
    return 0


def power_study(args, summary) -> int:
    t0 = time.process_time()
    rows = []
    for amplitude in AMPLITUDES:
        for i in range(args.power_pairs):
            rep = pair(1000 + i, args.n, amplitude, quick_gbt())
            rows.append({"amplitude": amplitude, "pair": i, "p_value": rep.p_value,
                         "p_global": rep.p_global, "p_bins": rep.p_bins,
                         "p_smooth": rep.p_smooth, "p_selected": rep.p_selected,
                         "p_min": rep.p_min, "T": rep.statistic})
        print(amplitude, flush=True)
    power = pd.DataFrame(rows)
    power.to_csv(args.out / "power.csv", index=False)
    table = power.groupby("amplitude").agg(
        power=("p_value", lambda p: float(np.mean(p < 0.01))),
        power_global=("p_global", lambda p: float(np.mean(p < 0.01))),
        power_bins=("p_bins", lambda p: float(np.mean(p < 0.01))),
        power_smooth=("p_smooth", lambda p: float(np.mean(p < 0.01))),
        power_selected=("p_selected", lambda p: float(np.mean(p < 0.01))),
        power_min=("p_min", lambda p: float(np.mean(p < 0.01))),
        median_p=("p_value", "median")).reset_index()
    z = np.array([oracle_z(args.n, a) for a in table["amplitude"]])
    zc = stats.norm.ppf(1 - 0.01 / 2)
    table["oracle_z"] = z
    table["oracle_power"] = stats.norm.sf(zc - z) + stats.norm.cdf(-zc - z)
    summary["power"] = {"pairs_per_amplitude": args.power_pairs, "n": args.n,
                        "cpu_s": round(time.process_time() - t0, 1),
                        "table": table.round(4).to_dict(orient="records")}
    print(table.to_string(index=False), flush=True)
    (args.out / "power.json").write_text(json.dumps(summary, indent=1))

    power_figure(power, table, args.power_pairs, args.n, args.out / "power.png")
    return 0


def power_figure(power, table, m, n, path):
    """The power curve (docs/compare.md) from the power study's rows and table."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    k = power.groupby("amplitude")["p_value"].apply(lambda p: np.sum(p < 0.01)).to_numpy()
    lo, hi = stats.beta.ppf(0.16, k, m - k + 1), stats.beta.ppf(0.84, k + 1, m - k)
    frac = k / m
    ax.errorbar(table["amplitude"], frac, [frac - np.nan_to_num(lo), np.nan_to_num(hi, nan=1) - frac],
                fmt="o-", capsize=3, label="compare, overall p < 0.01 (min-p smooth test)")
    ax.plot(table["amplitude"], table["power_smooth"], "v--", ms=4, label="all features' smooth "
            "test (the overall p until 2026-12-17 pm)")
    ax.plot(table["amplitude"], table["power_bins"], "^--", ms=4, label="max-T over the bins")
    ax.plot(table["amplitude"], table["power_global"], "s--", ms=4, label="p_global < 0.01")
    ax.plot(table["amplitude"], table["oracle_power"], "k:", label="oracle (shape known)")
    ax.axhline(0.01, color="0.6", lw=0.8)
    ax.set_xlabel("A: extra b = A (r_half - 0.3\")")
    ax.set_ylabel("rejection rate at alpha = 0.01")
    ax.set_title(f"{n} rows per catalogue, {m} pairs per point", fontsize=9)
    ax.legend(fontsize=6.5, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    # one BLAS/OpenMP thread, as in the pipeline's work units: on a shared machine the
    # trees' idle OpenMP threads otherwise cost several times the CPU of the work
    with threadpool_limits(limits=1):
        raise SystemExit(main())
