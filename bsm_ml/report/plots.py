"""Figures of the experiments: m, c and b_sm against a scanned parameter or in bins.

Every point carries its bootstrap error bar. The requirement bands of docs/method.md section 9
(|m| < 2e-3, |c| < 5.2e-5) are shaded so a reader sees at once where they are met.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ..atomic import save_figure_atomic  # noqa: E402

M_REQUIREMENT = 2e-3
C_REQUIREMENT = 5.2e-5
#: Limits on the changes a perturbation may cause (PSF-model errors, docs/method.md 9).
DELTA_M_TOLERANCE = 3e-4
C_TOLERANCE = 7.6e-5
_B_STYLES = (("b0", "b = 0 (no correction)", "C3"), ("b1", "b = 1 (KSB)", "C0"),
             ("bsm", "b = b_sm", "C2"))


def _errorbar(ax, x, table, col, **kw):
    err = table[f"{col}_err"] if f"{col}_err" in table else None
    ax.errorbar(x, table[col], yerr=err, marker="o", capsize=3, **kw)


def plot_scan(table, key: str, path, title: str = "") -> Path:
    """m, the PSF-induced c_psf1 (or c1 without PSF-sign variants) and b_sm against ``key``.

    With changes against a reference point (columns ``d_<b>_<est>``, experiment.py), a second
    row shows Delta m, Delta c1 and Delta c_psf1 at the fixed boosts with their paired errors,
    the requirement bands on the changes (|Delta m| < 3e-4, |c| < 7.6e-5) shaded.
    """
    paired = "d_b0_m" in table
    fig, grid = plt.subplots(2 if paired else 1, 3, figsize=(13, 7.4 if paired else 3.8),
                             squeeze=False)
    axes = grid[0]
    x = table[key].astype(float)
    c_kind = "c_psf1" if "b0_c_psf1" in table and table["b0_c_psf1"].notna().any() else "c1"
    for prefix, label, colour in _B_STYLES:
        if f"{prefix}_m" not in table:
            continue
        _errorbar(axes[0], x, table, f"{prefix}_m", label=label, color=colour)
        _errorbar(axes[1], x, table, f"{prefix}_{c_kind}", label=label, color=colour)
    _errorbar(axes[2], x, table, "b_sm", color="C2", label="b_sm")
    axes[0].axhspan(-M_REQUIREMENT, M_REQUIREMENT, color="0.9")
    axes[1].axhspan(-C_REQUIREMENT, C_REQUIREMENT, color="0.9")
    axes[2].axhline(1.0, color="C0", ls=":", label="KSB (b = 1)")
    ylabel_c = "c$_{psf,1}$" if c_kind == "c_psf1" else "c$_1$"
    if paired:
        styles = _B_STYLES[:2] + (("bbase", "b = baseline b_sm", "C2"),)
        for ax, est, band in zip(grid[1], ("m", "c1", "c_psf1"),
                                 (DELTA_M_TOLERANCE, C_TOLERANCE, C_TOLERANCE)):
            for prefix, label, colour in styles:
                if f"d_{prefix}_{est}" in table:
                    _errorbar(ax, x, table, f"d_{prefix}_{est}", label=label, color=colour)
            ax.axhspan(-band, band, color="0.9")
        for ax, ylabel in zip(grid[1], (r"$\Delta$m", r"$\Delta$c$_1$",
                                        r"$\Delta$c$_{psf,1}$")):
            ax.set_xlabel(key + " (paired changes)")
            ax.set_ylabel(ylabel)
            ax.legend(fontsize=7)
    if table[key].dtype == bool:   # a switch (e.g. lens_positions): two labelled points
        for ax in grid.ravel():
            ax.set_xticks([0, 1], ["false", "true"])
            ax.set_xlim(-0.5, 1.5)
    return _finish(fig, axes, key, ("m", ylabel_c, "b$_{sm}$"), title, path)


def plot_binned(table, column: str, path, title: str = "") -> Path:
    """b_sm, the residual PSF-induced c1 and m in bins of ``column``.

    The c panel shows c_psf1 (half the +eps/-eps difference) when the catalogue has PSF-sign
    variants, else c1, for b = 1 and for the scalar b_sm. Bins marked unreliable (column
    ``reliable`` of ``bsm_ml.calibrate.boost_in_bins``: response below the floor, or b_sm
    undetermined) are drawn as open markers in the m panel, clipped to the range of the
    reliable bins (a triangle where clipped), and named in the legend; they are never dropped.
    """
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    c_kind = "c_psf1" if table.get("c_psf1_b1") is not None and \
        table["c_psf1_b1"].notna().any() else "c1"
    reliable_all = table["reliable"].astype(bool) if "reliable" in table else \
        table["m_bsm_err"] < 0.5          # tables written before the reliability column
    for label, t in table.groupby("label", sort=False):
        suffix = "" if label == "all" else f" ({label})"
        _errorbar(axes[0], t["mean"], t, "b_sm", label=f"b_sm{suffix}")
        for col, name in ((f"{c_kind}_b0", "b = 0"), (f"{c_kind}_b1", "b = 1"),
                          (f"{c_kind}_bscalar", "scalar b_sm")):
            _errorbar(axes[1], t["mean"], t, col, label=name + suffix)
        ok = reliable_all.loc[t.index]
        line = axes[2].errorbar(t["mean"][ok], t["m_bsm"][ok], yerr=t["m_bsm_err"][ok],
                                marker="o", capsize=3, label=f"m (b_sm){suffix}")
        if (~ok).any():
            _mark_unreliable(axes[2], t["mean"][~ok], t["m_bsm"][~ok],
                             t["m_bsm"][ok], line[0].get_color(), suffix)
    axes[0].axhline(1.0, color="0.5", ls=":")
    axes[1].axhspan(-C_REQUIREMENT, C_REQUIREMENT, color="0.9")
    axes[2].axhspan(-M_REQUIREMENT, M_REQUIREMENT, color="0.9")
    ylabel_c = "c$_{psf,1}$" if c_kind == "c_psf1" else "c$_1$"
    return _finish(fig, axes, column, ("b$_{sm}$", ylabel_c, "m"), title, path)


def _mark_unreliable(ax, x, y, y_reliable, colour, suffix: str) -> None:
    """Open markers for unreliable bins, clipped to the reliable bins' range (triangles)."""
    finite = y_reliable[y_reliable.notna()]
    lo, hi = (finite.min(), finite.max()) if len(finite) else (-1.0, 1.0)
    pad = 0.2 * (hi - lo) + 1e-3
    lo, hi = lo - pad, hi + pad
    x, y = x[y.notna()], y[y.notna()]
    clipped = y.clip(lo, hi)
    for marker, sel in (("o", clipped == y), ("^", y > hi), ("v", y < lo)):
        if sel.any():
            ax.plot(x[sel], clipped[sel], marker, mfc="none", color=colour)
    ax.plot([], [], "o", mfc="none", color=colour,
            label=f"unreliable bin{suffix} (see CSV; clipped: triangle)")
    ax.set_ylim(lo - pad, hi + pad)


def _finish(fig, axes, xlabel: str, ylabels, title: str, path) -> Path:
    for ax, ylabel in zip(axes, ylabels):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)
    return Path(path)
