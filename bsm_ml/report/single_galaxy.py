"""Experiment 1: the boost b of single noise-free Sersic galaxies against the Sersic index.

For a galaxy (Sersic index n, half-light radius r_eff, intrinsic ellipticity (e1, e2)) drawn
once with the anisotropic PSF and once with the same PSF made round, both noise-free at the image
pixel scale, the per-galaxy boost b solves (docs/method.md sections 3 and 7)

    chi_aniso - b P^sm_aniso p = chi_round,

with chi and P^sm measured on the anisotropic drawing with the fixed weight and p = chi* / P^sm*
from the (oversampled) effective-PSF image of the anisotropic PSF. The quantity the data-driven
b_sm measures is the ensemble value

    b = sum_i u . (chi_aniso - chi_round)_i / sum_i u . (P^sm_diag p)_i,

summed over galaxies whose ellipticities fill a symmetric grid (cell centres) uniform in
-e_max..e_max per component.
u = p / |p| projects on the PSF anisotropy direction (the PSF frame of docs/method.md 8): for a PSF
sheared along e1 it is component 1, and component 2, where p2 = 0, carries no information. The
round drawing makes the intrinsic shape cancel galaxy by galaxy; the symmetric grid in addition
cancels the isotropic (second-order in eps_PSF) change of chi, which is odd in the galaxy's chi.

There is no MetaCalibration here, so the correction uses the PSF quantities of the observed PSF
(the anisotropic PSF the galaxy was drawn with), not of a reconvolution PSF.

A YAML with ``kind: single_galaxy`` selects this experiment in ``bsm-ml experiment``::

    kind: single_galaxy
    name: sersic_single
    description: ...
    setups: [gaussian, euclid]        # bsm_ml.sim.scene.SETUPS: PSF, pixel, PSF-image sampling
    sersic_n: [0.5, 1, 1.5, 2, 3, 4]
    r_eff_arcsec: 0.3
    sigma_w_arcsec: [0.2, 0.3]
    eps_psf: 0.05                     # PSF shear along +e1 (psf_angle_deg rotates it)
    eps_psf_check: [0.1]              # extra eps values, nominal PSF size only
    size_scales: [0.9, 1.1]           # the PSF-size band (both drawings and p use the scale)
    e_max: 0.5
    n_e: 9                            # grid points per ellipticity component (odd: includes 0)
    quick: {sersic_n: [0.5, 1, 4], n_e: 3}
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import galsim
import numpy as np
import pandas as pd

from bsm_ml.atomic import save_figure_atomic, write_csv_atomic, write_text_atomic
from bsm_ml.measure import measure_psf, measure_stamps
from bsm_ml.sim.psf import effective_psf_image
from bsm_ml.sim.scene import SERSIC_TRUNC, SETUPS

__all__ = ["SingleGalaxyConfig", "ellipticity_grid", "psf_spec", "draw_stamps", "psf_quantities",
           "galaxy_boost", "ensemble_boost", "run_single_galaxy", "summary_table",
           "plot_single_galaxy", "write_single_galaxy", "DRAW_GSPARAMS"]

#: Noise-free drawing settings. folding_threshold 5e-3 (instead of 1e-3) cuts the Airy FFT box
#: 3x; it changes chi and P^sm by < 3e-6 against 2e-4 (1e-4 of the PSF-induced dchi at
#: eps_PSF = 0.05), and the error is shared by the anisotropic and round drawings.
DRAW_GSPARAMS = galsim.GSParams(folding_threshold=5e-3, maxk_threshold=1e-5,
                                kvalue_accuracy=1e-6, maximum_fft_size=16384)

#: Galaxy stamps extend this many weight widths from the centre (docs/method.md 3: at least 4-5).
STAMP_NSIGMA = 6.0

_LABELS = {"gaussian": "Gaussian", "euclid": "Airy"}


@dataclasses.dataclass
class SingleGalaxyConfig:
    """Settings of the single-galaxy experiment (module doc for the YAML keys)."""

    name: str
    kind: str = "single_galaxy"
    description: str = ""
    setups: list = dataclasses.field(default_factory=lambda: ["gaussian", "euclid"])
    sersic_n: list = dataclasses.field(default_factory=lambda: [0.5, 1.0, 1.5, 2.0, 3.0, 4.0])
    r_eff_arcsec: float = 0.3
    sigma_w_arcsec: list = dataclasses.field(default_factory=lambda: [0.2, 0.3])
    eps_psf: float = 0.05
    psf_angle_deg: float = 0.0
    eps_psf_check: list = dataclasses.field(default_factory=lambda: [0.1])
    size_scales: list = dataclasses.field(default_factory=lambda: [0.9, 1.1])
    e_max: float = 0.5
    n_e: int = 9
    quick: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict, source: str = "experiment") -> "SingleGalaxyConfig":
        """Validate a YAML mapping; errors name ``source`` and the offending key."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {sorted(unknown)}")
        if "name" not in d:
            raise ValueError(f"{source}: needs 'name'")
        bad_quick = set(d.get("quick") or {}) - (fields - {"name", "kind", "quick"})
        if bad_quick:
            raise ValueError(f"{source}: unknown key(s) in quick: {sorted(bad_quick)}")
        cfg = cls(**d)
        for quick in (False, True):
            cfg.resolved(quick)._check(source)
        return cfg

    def resolved(self, quick: bool) -> "SingleGalaxyConfig":
        """The config of the run: the quick overrides applied when ``quick``."""
        return dataclasses.replace(self, **(self.quick if quick else {}))

    def _check(self, source: str) -> None:
        if self.kind != "single_galaxy":
            raise ValueError(f"{source}: kind must be 'single_galaxy', got {self.kind!r}")
        unknown = set(self.setups) - set(SETUPS)
        if unknown or not self.setups:
            raise ValueError(f"{source}: setups {sorted(unknown)} unknown; choose from "
                             f"{sorted(SETUPS)}")
        for key in ("sersic_n", "sigma_w_arcsec", "size_scales", "eps_psf_check"):
            values = np.asarray(getattr(self, key), dtype=float)
            if values.ndim != 1 or (key != "eps_psf_check" and values.size == 0):
                raise ValueError(f"{source}: {key} must be a non-empty list")
            if not np.all(np.isfinite(values) & (values > 0)):
                raise ValueError(f"{source}: {key} must be positive numbers, got {list(values)}")
        if not all(0.3 <= n <= 6.2 for n in self.sersic_n):       # GalSim's Sersic range
            raise ValueError(f"{source}: sersic_n must lie in 0.3..6.2, got {self.sersic_n}")
        if not self.r_eff_arcsec > 0:
            raise ValueError(f"{source}: r_eff_arcsec must be positive")
        if not all(0 < e < 1 for e in [self.eps_psf, *self.eps_psf_check]):
            raise ValueError(f"{source}: eps_psf and eps_psf_check must lie in (0, 1)")
        if not (0 <= self.e_max and np.sqrt(2) * self.e_max < 1):
            raise ValueError(f"{source}: e_max must satisfy 0 <= e_max < 1/sqrt(2) (|e| < 1 at "
                             f"the grid corners), got {self.e_max}")
        if int(self.n_e) != self.n_e or self.n_e < 1:
            raise ValueError(f"{source}: n_e must be a positive integer, got {self.n_e}")


def ellipticity_grid(e_max: float, n_e: int) -> np.ndarray:
    """(n_e^2, 2) intrinsic ellipticities (e1, e2): the centres of n_e equal cells of
    -e_max..e_max per component, i.e. the midpoint rule for a distribution uniform there.

    The grid is symmetric under e -> -e per component, so the terms odd in the galaxy shape
    cancel in ensemble sums; an odd n_e contains the round galaxy, and n_e = 1 is that alone.
    """
    ticks = -e_max + (np.arange(int(n_e)) + 0.5) * (2 * e_max / int(n_e))
    e1, e2 = np.meshgrid(ticks, ticks, indexing="ij")
    return np.column_stack([e1.ravel(), e2.ravel()])


def psf_spec(setup: str, eps: float, angle_deg: float = 0.0, size_scale: float = 1.0):
    """The set-up's PSF sheared by eps along angle_deg (0 = +e1) and dilated by size_scale."""
    phi = np.deg2rad(2 * angle_deg)
    return dataclasses.replace(SETUPS[setup].psf, e1=eps * np.cos(phi), e2=eps * np.sin(phi),
                               size_scale=size_scale)


def draw_stamps(sersic_n: float, r_eff_arcsec: float, ellipticities, psf: galsim.GSObject,
                pixel_scale: float, stamp_size: int, gsparams=DRAW_GSPARAMS) -> np.ndarray:
    """Noise-free unit-flux Sersic galaxies convolved with ``psf``, one odd stamp each.

    The galaxy is the truncated Sersic of the simulations (truncated at SERSIC_TRUNC r_eff,
    r_eff that of the truncated profile) sheared by each (e1, e2), centred on the central pixel
    and drawn with the pixel response (``method='auto'``) at ``pixel_scale`` arcsec.

    Returns an (N, stamp_size, stamp_size) float64 stack.
    """
    if int(stamp_size) != stamp_size or stamp_size % 2 == 0:
        raise ValueError(f"stamp_size must be an odd integer, got {stamp_size}")
    gal = galsim.Sersic(sersic_n, half_light_radius=r_eff_arcsec,
                        trunc=SERSIC_TRUNC * r_eff_arcsec, gsparams=gsparams)
    psf = psf.withGSParams(gsparams)
    out = np.empty((len(ellipticities), stamp_size, stamp_size))
    for i, (e1, e2) in enumerate(np.asarray(ellipticities, dtype=float)):
        conv = galsim.Convolve(gal.shear(g1=e1, g2=e2), psf, gsparams=gsparams)
        out[i] = conv.drawImage(nx=stamp_size, ny=stamp_size, scale=pixel_scale,
                                method="auto", dtype=np.float64).array
    return out


def psf_quantities(spec, pixel_scale: float, oversampling: int, psf_stamp_size: int,
                   sigma_w_arcsec: float) -> dict:
    """measure_psf of the effective (pixel-included, oversampled) PSF image of ``spec``."""
    img = effective_psf_image(spec.galsim(), pixel_scale, oversampling, psf_stamp_size)
    return measure_psf(img, psf_pixel_scale=pixel_scale / oversampling,
                       image_pixel_scale=pixel_scale, sigma_w_arcsec=sigma_w_arcsec)


def _projections(aniso: pd.DataFrame, round_: pd.DataFrame, psf: dict):
    """u . dchi and u . (P^sm_diag p) per galaxy, u = p / |p| (module doc)."""
    p = np.array([psf["p1"], psf["p2"]])
    u = p / np.hypot(*p)
    dchi = (u[0] * (aniso["chi1"] - round_["chi1"]).to_numpy()
            + u[1] * (aniso["chi2"] - round_["chi2"]).to_numpy())
    shift = (u[0] * aniso["psm11"].to_numpy() * p[0] + u[1] * aniso["psm22"].to_numpy() * p[1])
    return dchi, shift


def galaxy_boost(aniso: pd.DataFrame, round_: pd.DataFrame, psf: dict) -> np.ndarray:
    """Per-galaxy b: u . (chi_aniso - chi_round) / u . (P^sm_diag,aniso p) (module doc).

    ``aniso`` and ``round_`` are measure_stamps tables of the same galaxies (same order) drawn
    with the anisotropic and the round PSF; ``psf`` is measure_psf of the anisotropic PSF.
    Flagged galaxies (in either table) give NaN.
    """
    dchi, shift = _projections(aniso, round_, psf)
    with np.errstate(invalid="ignore", divide="ignore"):
        return dchi / shift


def ensemble_boost(aniso: pd.DataFrame, round_: pd.DataFrame, psf: dict) -> tuple[float, int]:
    """Ensemble b = sum u . dchi / sum u . (P^sm_diag p) over unflagged pairs (module doc).

    Returns (b, number of galaxies left out because a drawing was flagged).
    """
    dchi, shift = _projections(aniso, round_, psf)
    good = np.isfinite(dchi) & np.isfinite(shift)
    if not good.any():
        raise ValueError("ensemble_boost: every galaxy is flagged")
    return float(dchi[good].sum() / shift[good].sum()), int((~good).sum())


def _stamp_size(cfg: SingleGalaxyConfig, pixel_scale: float) -> int:
    return 2 * int(np.ceil(STAMP_NSIGMA * max(cfg.sigma_w_arcsec) / pixel_scale)) + 1


def run_single_galaxy(cfg: SingleGalaxyConfig) -> pd.DataFrame:
    """b for every set-up, Sersic n, PSF size scale, eps_PSF and weight width.

    Each (set-up, n, PSF) stack of galaxies is drawn once and measured for every sigma_w
    (``measure_stamps`` on the whole stack). Rows: ``setup``, ``psf``, ``sersic_n``,
    ``size_scale``, ``eps_psf``, ``sigma_w_arcsec``, ``b`` (ensemble), ``b_round`` (per-galaxy
    b of the round galaxy, NaN if the grid lacks e = 0), ``b_gal_min``, ``b_gal_max`` (range of
    the per-galaxy b), ``n_gal``, ``n_flagged``, ``p_par`` (|p|, image pixel^2).
    """
    shapes = ellipticity_grid(cfg.e_max, cfg.n_e)
    round_idx = np.flatnonzero(np.all(shapes == 0, axis=1))
    cases = [(s, eps) for s in [1.0, *cfg.size_scales] for eps in [cfg.eps_psf]]
    cases += [(1.0, eps) for eps in cfg.eps_psf_check]
    rows = []
    for setup_name in cfg.setups:
        setup = SETUPS[setup_name]
        ps = setup.pixel_scale
        size = _stamp_size(cfg, ps)
        for size_scale, eps in dict.fromkeys(cases):       # ordered, without duplicates
            aniso_spec = psf_spec(setup_name, eps, cfg.psf_angle_deg, size_scale)
            round_spec = psf_spec(setup_name, 0.0, 0.0, size_scale)
            psfs = {sw: psf_quantities(aniso_spec, ps, setup.oversampling, setup.psf_stamp_size,
                                       sw) for sw in cfg.sigma_w_arcsec}
            for n in cfg.sersic_n:
                stamps = [draw_stamps(n, cfg.r_eff_arcsec, shapes, spec.galsim(), ps, size)
                          for spec in (aniso_spec, round_spec)]
                for sw in cfg.sigma_w_arcsec:
                    aniso, round_ = (measure_stamps(st, pixel_scale=ps, sigma_w_arcsec=sw)
                                     for st in stamps)
                    b, n_flagged = ensemble_boost(aniso, round_, psfs[sw])
                    b_gal = galaxy_boost(aniso, round_, psfs[sw])
                    rows.append({
                        "setup": setup_name, "psf": _LABELS.get(setup_name, setup_name),
                        "sersic_n": float(n), "size_scale": float(size_scale),
                        "eps_psf": float(eps), "sigma_w_arcsec": float(sw), "b": b,
                        "b_round": float(b_gal[round_idx[0]]) if round_idx.size else np.nan,
                        "b_gal_min": float(np.nanmin(b_gal)),
                        "b_gal_max": float(np.nanmax(b_gal)),
                        "n_gal": len(shapes), "n_flagged": n_flagged,
                        "p_par": float(np.hypot(psfs[sw]["p1"], psfs[sw]["p2"]))})
    return pd.DataFrame(rows)


def summary_table(df: pd.DataFrame, eps_psf: float) -> pd.DataFrame:
    """One row per (psf, sigma_w, n): b at eps_psf and nominal size, the +-10% size band
    (``b_size_<scale>`` columns) and b at the check eps values (``b_eps_<eps>``)."""
    keys = ["psf", "sigma_w_arcsec", "sersic_n"]
    main = df[df.eps_psf == eps_psf]
    out = main[main.size_scale == 1.0].set_index(keys)[["b", "b_round"]]
    for scale, t in main[main.size_scale != 1.0].groupby("size_scale"):
        out[f"b_size_{scale:g}"] = t.set_index(keys)["b"]
    for eps, t in df[(df.eps_psf != eps_psf) & (df.size_scale == 1.0)].groupby("eps_psf"):
        out[f"b_eps_{eps:g}"] = t.set_index(keys)["b"]
    return out.reset_index()


def plot_single_galaxy(df: pd.DataFrame, eps_psf: float, path, title: str = "") -> Path:
    """b against Sersic n, one panel per PSF (own y range: the Gaussian's b - 1 is ~1e-3), one
    curve per sigma_w with the PSF-size band shaded and the larger-eps_PSF check as crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = summary_table(df, eps_psf)
    band = sorted(c for c in table if c.startswith("b_size_"))
    psfs = list(dict.fromkeys(table.psf))
    fig, axes = plt.subplots(1, len(psfs), figsize=(5.2 * len(psfs), 4.2), squeeze=False)
    scales = sorted(df.size_scale.unique())
    for ax, psf in zip(axes[0], psfs):
        for k, (sw, t) in enumerate(table[table.psf == psf].groupby("sigma_w_arcsec")):
            t = t.sort_values("sersic_n")
            colour, tag = f"C{k}", f"$\\sigma_w$ = {sw:g}\": "
            ax.plot(t.sersic_n, t.b, marker="o", color=colour,
                    label=f"{tag}eps$_{{PSF}}$ = {eps_psf:g}")
            if band:
                ax.fill_between(t.sersic_n, t[band].min(axis=1), t[band].max(axis=1),
                                color=colour, alpha=0.25, lw=0,
                                label=f"{tag}PSF size x{scales[0]:g}..x{scales[-1]:g}")
            for col in (c for c in t if c.startswith("b_eps_")):
                ax.plot(t.sersic_n, t[col], ls="none", marker="x", color=colour,
                        label=f"{tag}eps$_{{PSF}}$ = {col.removeprefix('b_eps_')}")
        ax.axhline(1.0, color="0.4", ls=":", lw=1)
        ax.set_title(f"{psf} PSF", fontsize=10)
        ax.set_xlabel("Sersic index n")
        ax.set_ylabel("ensemble b")
    # The panels share their curve labels: one legend under them keeps the points visible.
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)
    return Path(path)


def write_single_galaxy(cfg: SingleGalaxyConfig, df: pd.DataFrame, out_dir, *, quick: bool,
                        cpu_s: float, command: str) -> list[Path]:
    """<name>[_quick].csv (all rows), .json (command, CPU time, config, rows) and .png."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = cfg.name + ("_quick" if quick else "")
    files = [out_dir / f"{stem}.csv", out_dir / f"{stem}.json", out_dir / f"{stem}.png"]
    write_csv_atomic(files[0], df, index=False)
    run_cfg = dataclasses.asdict(cfg.resolved(quick))
    run_cfg.pop("quick")
    meta = {"experiment": cfg.name, "kind": cfg.kind, "description": cfg.description,
            "quick": quick, "command": command, "cpu_seconds": round(cpu_s, 1),
            "config": run_cfg, "results": json.loads(df.to_json(orient="records"))}
    write_text_atomic(files[1], json.dumps(meta, indent=1))
    plot_single_galaxy(df, cfg.eps_psf, files[2], title=cfg.description or cfg.name)
    return files
