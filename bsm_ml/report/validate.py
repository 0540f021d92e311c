"""Figures and Markdown of the validation stage (bsm_ml.validate): the held-out evaluation
of boosts (``plot_evaluation``, ``plot_truth``) and the data-vs-simulation comparison
(``plot_b``, ``plot_significance``, ``write_compare_report``)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ..atomic import save_figure_atomic, write_csv_atomic, write_text_atomic  # noqa: E402
from ..validate.comparison import CompareReport, fmt  # noqa: E402

__all__ = ["plot_evaluation", "plot_truth", "plot_b", "plot_significance",
           "compare_markdown", "write_compare_report"]


def plot_evaluation(binned: pd.DataFrame, overall: pd.DataFrame, path, *,
                    allocation: float = 5.2e-5, title: str | None = None) -> None:
    """c_par and c_perp (along and across the PSF) per bin of every column for each boost
    (1-sigma error bars), the shape-measurement allocation |c| < ``allocation`` shaded;
    chi^2 / dof of c_par in the legend."""
    columns = list(dict.fromkeys(binned["column"]))
    fig, axes = plt.subplots(2, len(columns), figsize=(3.3 * len(columns), 5.2),
                             squeeze=False, sharey="row")
    names = list(overall["b"])
    for k, column in enumerate(columns):
        t = binned[binned["column"] == column]
        for row, est in enumerate(("c_par", "c_perp")):
            ax = axes[row, k]
            ax.axhspan(-allocation, allocation, color="0.85", lw=0)
            ax.axhline(0, color="0.5", lw=0.6)
            for i, name in enumerate(names):
                u = t[t["b"] == name]
                shift = (i - (len(names) - 1) / 2) * 0.03 * (u["mean"].max() - u["mean"].min())
                ax.errorbar(u["mean"] + shift, u[est], u[est + "_err"], fmt="o-", ms=3,
                            capsize=2, color=f"C{i}",
                            label=f"{name}: chi2 {u['chi2'].iloc[0]:.1f}/{u['dof'].iloc[0]}")
            ax.set_xlabel(column)
            if k == 0:
                ax.set_ylabel(est)
            if row == 0:
                ax.legend(fontsize=6)
    ref = names[0]
    d = "; ".join(f"{n} - {ref}: dm = {r['d_m']:.1e} +- {r['d_m_err']:.1e}"
                  for n, r in overall.set_index("b").iloc[1:].iterrows())
    fig.suptitle((title or "held-out residual PSF leakage") + (f"\n{d}" if d else ""),
                 fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def plot_truth(binned: pd.DataFrame, path, *, allocation: float = 5.2e-5,
               title: str | None = None) -> None:
    """The per-galaxy residual with the PSF-sign truth (``truth_residuals``) per bin of every
    column for each boost, field-clustered 1-sigma errors, the allocation shaded."""
    columns = list(dict.fromkeys(binned["column"]))
    fig, axes = plt.subplots(1, len(columns), figsize=(3.3 * len(columns), 3.2), squeeze=False,
                             sharey=True)
    for ax, column in zip(axes[0], columns):
        t = binned[binned["column"] == column]
        ax.axhspan(-allocation, allocation, color="0.85", lw=0)
        ax.axhline(0, color="0.5", lw=0.6)
        for i, (name, u) in enumerate(t.groupby("b", sort=False)):
            x = 0.5 * (u["lo"] + u["hi"])
            ax.errorbar(x, u["c"], u["sigma"], fmt="o-", ms=3, capsize=2, color=f"C{i}",
                        label=f"{name}: chi2 {u['chi2'].iloc[0]:.1f}/{u['ndof'].iloc[0]}")
        ax.set_xlabel(column)
        ax.legend(fontsize=6)
    axes[0, 0].set_ylabel("<t - b s> / R (truth)")
    fig.suptitle(title or "held-out per-galaxy residual PSF leakage (PSF-sign truth)",
                 fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def plot_b(rep: CompareReport, path, title: str | None = None) -> None:
    """b_data and b_sim of every bin (1-sigma bands) against every feature, the two models'
    own s-weighted means over the data rows as thin lines; significant bins starred."""
    feats = [f for f in rep.table["feature"].unique() if f != "all"]
    ncol = min(4, len(feats))
    nrow = -(-len(feats) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 2.8 * nrow), squeeze=False)
    for ax, f in zip(axes.flat, feats):
        t = rep.table[rep.table["feature"] == f]
        x = t["mean"].to_numpy()
        for col, label, color in (("b_data", "data (null condition per bin)", "C0"),
                                  ("b_sim", "simulations", "C1")):
            y, e = t[col].to_numpy(), t[col + "_err"].to_numpy()
            ax.plot(x, y, "o-", color=color, ms=3, label=label)
            ax.fill_between(x, y - e, y + e, color=color, alpha=0.25, lw=0)
            model = t[col + "_model"].to_numpy()
            if np.isfinite(model).any():
                ax.plot(x, model, ":", color=color, lw=1, label=label.split(" ")[0] + " model")
        sig = t["significant"].to_numpy()
        if sig.any():
            top = np.maximum(t["b_data"], t["b_sim"]).to_numpy() + t["delta_err"].to_numpy()
            ax.plot(x[sig], top[sig], "k*", ms=7, label=f"p_adj < {rep.alpha}")
        ax.set_xlabel(f)
        ax.set_ylabel("b, s-weighted mean over data")
    for ax in axes.flat[len(feats):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title or f"b(x) on the data: overall p = {rep.p_value:.3g} "
                 f"({rep.error_method} errors)", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def plot_significance(rep: CompareReport, path, title: str | None = None) -> None:
    """Map of (b_data - b_sim) / sigma, feature x quantile bin (the first row: all rows)."""
    feats = list(rep.table["feature"].unique())
    n_bins = int(rep.table["bin"].max()) + 1
    grid = np.full((len(feats), n_bins), np.nan)
    star = np.zeros_like(grid, bool)
    for i, f in enumerate(feats):
        t = rep.table[rep.table["feature"] == f]
        grid[i, t["bin"]] = t["significance"]
        star[i, t["bin"]] = t["significant"]
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * n_bins, 0.9 + 0.42 * len(feats)))
    im = ax.imshow(grid, cmap="RdBu_r", vmin=-5, vmax=5, aspect="auto")
    for i, j in zip(*np.nonzero(np.isfinite(grid))):
        ax.text(j, i, f"{grid[i, j]:+.1f}{'*' if star[i, j] else ''}", ha="center",
                va="center", fontsize=7)
    ax.set_yticks(range(len(feats)), feats, fontsize=8)
    ax.set_xticks(range(n_bins), [f"q{k + 1}" for k in range(n_bins)], fontsize=8)
    ax.set_xlabel("quantile bin of the data (low to high)")
    fig.colorbar(im, ax=ax, label="(b_data - b_sim) / sigma")
    ax.set_title(title or f"* : p_adj < {rep.alpha}; overall p = {rep.p_value:.3g}",
                 fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def _md_table(df: pd.DataFrame) -> str:
    def cell(v):
        if isinstance(v, (float, np.floating)):
            return fmt(v, ".4g")
        return str(v)
    head = "| " + " | ".join(df.columns) + " |"
    rule = "|" + "---|" * len(df.columns)
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, rule] + body)


def compare_markdown(rep: CompareReport) -> str:
    """The Markdown report of a comparison (summary, method, figures, tables)."""
    parts = ["# The data's b_sm(x) against the simulation-trained one", "",
             "```", rep.summary(), "```", "",
             "Method: in every quantile bin of each feature (of the data's selected noshear "
             "rows), b_data solves the null condition on the data rows (sum t / sum s) and "
             "b_sim is the simulation model's s-weighted mean over the same rows plus its "
             "residual on its simulations in the bin; errors clustered by field "
             + ("of both catalogues" if rep.error_method == "catalogues" else
                "of the data catalogue only (no simulation catalogue given): the simulation "
                "model's own error is NOT included, the p-value is too small unless the "
                "simulations are far larger than the data")
             + "; the overall p-value is the min-p smooth test (the difference projected onto "
             "the constant, onto each feature's low-order polynomials of its rank, and onto "
             "all of them, a Wald test each; the smallest p against its own null), the "
             "bins' one the single-step max-|t| test, both with a simulated null and an "
             "analytic tail (bsm_ml/validate/comparison.py).", "",
             "![b of both models against each feature](compare_b.png)", "",
             "![delta / sigma per feature bin](compare_significance.png)", ""]
    if rep.additive_bias is not None:
        parts += ["## Additive bias left on the data catalogue", "",
                  _md_table(rep.additive_bias), ""]
    cols = ["feature", "bin", "lo", "hi", "n", "b_data", "b_data_err", "b_sim", "b_sim_err",
            "b_data_model", "b_sim_model", "delta", "delta_err", "delta_chi", "significance",
            "p_adj", "significant", "mde"]
    parts += ["## Per bin", "", _md_table(rep.table[cols]), ""]
    return "\n".join(parts)


def write_compare_report(rep: CompareReport, directory) -> Path:
    """Write ``compare_report.md``, ``compare_table.csv``, ``compare_b.png`` (b of both
    models against every feature with error bands) and ``compare_significance.png``
    (delta / delta_err, feature x bin) into ``directory``; returns the Markdown path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    write_csv_atomic(d / "compare_table.csv", rep.table, index=False)
    plot_b(rep, d / "compare_b.png")
    plot_significance(rep, d / "compare_significance.png")
    md = d / "compare_report.md"
    write_text_atomic(md, compare_markdown(rep))
    return md
