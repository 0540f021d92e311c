"""The science selection (docs/method.md sections 5 and 11).

The paper's sample is 20 < m < 24.5, S/N > 10, no flags. The magnitude cut uses the continuous
fixed-weight magnitude ``mag_w`` by default: sep's Kron magnitude ``mag`` jumps between the
sheared copies of a faint galaxy and made sigma_m 4.6x larger in the reference tests (docs/method.md
section 11); ``mag`` stays a column and can be chosen with ``mag_column="mag"``.

The cut is evaluated row by row on each row's own values, so it is applied to every
MetaCalibration catalogue separately (never with the noshear decision carried over to the
sheared copies): the response then includes the selection response.

A sharp cut makes a galaxy near it count fully in one sheared copy and not at all in the
other; those jumps are a large part of sigma_m (docs/method.md 11). ``mag_ramp`` and ``snr_ramp``
replace the steps by linear ramps centred on the cuts (weight 1/2 at the cut value; docs/method.md
5.5). The
weights are again evaluated on each row's own values, so MetaCalibration measures their
response like that of the sharp cut; the calibrate reductions (m, c, b_sm) weight every row.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from bsm_ml.catalog import (
    MCAL_TYPES,
    STAR_N_SIGMA,
    STAR_SIZE_FLOOR,
    STAR_T_RATIO_MAX,
    CatalogueError,
    point_source,
    require_columns,
    star_candidate,
)

#: The star cuts of ``Selection.star_cut``: a fixed size cut, or one in units of the noise.
STAR_CUTS = ("t_ratio", "size_sigma")

__all__ = ["Selection", "select", "selection_weight", "require_selected", "STAR_CUTS"]


@dataclasses.dataclass(frozen=True)
class Selection:
    """A catalogue cut: ``mag_min < mag_column < mag_max``, ``snr_column > snr_min``, no flags.

    Parameters
    ----------
    mag_min, mag_max : float
        Magnitude range (exclusive), in the catalogue's magnitude system (zero point per setup).
    snr_min : float
        Detection S/N threshold (exclusive).
    flags : int
        Flag bits that are *tolerated* (see ``bsm_ml.catalog.FLAGS``); 0 keeps only rows with
        ``flags == 0``.
    mag_column : str
        Column the magnitude cut uses: ``"mag_w"`` (continuous fixed-weight magnitude, the
        default) or ``"mag"`` (Kron).
    snr_column : str
        Column the S/N cut uses: ``"snr_w"`` (S/N of the fixed-weight flux, continuous, the
        default) or ``"snr"`` (sep's Kron S/N, which jumps between sheared copies of a faint
        galaxy and so adds selection noise to the response; docs/method.md 11).
    mag_ramp : float
        Full width (magnitudes) of the linear ramps replacing the two magnitude cuts; 0 (the
        default) keeps them sharp.
    snr_ramp : float
        Full width, in ln(S/N), of the ramp replacing the S/N cut (0.2: S/N from 0.905 to
        1.105 times ``snr_min``); 0 keeps it sharp.
    reject_stars : bool
        Also reject point sources (stars), by ``star_cut``. Off by default.
    star_cut : str
        ``"t_ratio"``: T_ratio = T_pix2 / psf_T_pix2 < ``star_t_ratio_max``
        (``bsm_ml.catalog.star_candidate``; docs/method.md 12), for set-ups whose weight
        resolves galaxies against the PSF; ``"size_sigma"``: T_ratio < 1 + ``star_size_floor``
        + ``star_n_sigma`` sigma(T_ratio), the size excess in units of its noise error
        (``bsm_ml.catalog.point_source``; docs/method.md 5.8).
    star_t_ratio_max : float
        The size cut of ``star_cut="t_ratio"`` (default ``bsm_ml.catalog.STAR_T_RATIO_MAX``).
    star_n_sigma, star_size_floor : float
        Threshold (sigma) and floor of ``star_cut="size_sigma"`` (defaults
        ``bsm_ml.catalog.STAR_N_SIGMA``, ``STAR_SIZE_FLOOR``).
    """

    mag_min: float = 20.0
    mag_max: float = 24.5
    snr_min: float = 10.0
    flags: int = 0
    mag_column: str = "mag_w"
    snr_column: str = "snr_w"
    mag_ramp: float = 0.0
    snr_ramp: float = 0.0
    reject_stars: bool = False
    star_cut: str = "t_ratio"
    star_t_ratio_max: float = STAR_T_RATIO_MAX
    star_n_sigma: float = STAR_N_SIGMA
    star_size_floor: float = STAR_SIZE_FLOOR

    def __post_init__(self):
        # A YAML selection is typed by hand: "false" (quoted) or "3" must not pass as a
        # truthy string or fail later as an unnamed TypeError.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in ("mag_column", "snr_column", "star_cut"):
                kind, ok = "string", isinstance(value, str)
            elif f.name == "reject_stars":
                kind, ok = "boolean (true or false)", isinstance(value, (bool, np.bool_))
            else:
                kind = "number"
                ok = (isinstance(value, (int, float, np.integer, np.floating))
                      and not isinstance(value, (bool, np.bool_)))
            if not ok:
                raise ValueError(f"Selection: {f.name} must be a {kind}, got {value!r}")
        if not self.mag_min < self.mag_max:
            raise ValueError(f"Selection: mag_min ({self.mag_min}) must be < mag_max "
                             f"({self.mag_max})")
        for name in ("mag_ramp", "snr_ramp"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Selection: {name} must be >= 0, got {getattr(self, name)!r}")
        if not self.star_t_ratio_max > 0:
            raise ValueError(f"Selection: star_t_ratio_max must be > 0, got "
                             f"{self.star_t_ratio_max!r}")
        if self.star_cut not in STAR_CUTS:
            raise ValueError(f"Selection: star_cut must be one of {list(STAR_CUTS)}, got "
                             f"{self.star_cut!r}")
        for name in ("star_n_sigma", "star_size_floor"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Selection: {name} must be >= 0, got {getattr(self, name)!r}")
        if int(self.flags) != self.flags or self.flags < 0:
            raise ValueError(f"Selection: flags must be a non-negative integer bit mask, "
                             f"got {self.flags!r}")

    @property
    def is_soft(self) -> bool:
        """True if a ramp replaces a sharp cut (rows then carry weights between 0 and 1)."""
        return self.mag_ramp > 0 or self.snr_ramp > 0

    @property
    def columns(self) -> tuple[str, ...]:
        """Catalogue columns the cut reads."""
        stars = {"t_ratio": ("T_pix2", "psf_T_pix2"),
                 "size_sigma": ("T_pix2", "psf_T_pix2", "snr_w", "sigma_w_arcsec",
                                "pixel_scale")}[self.star_cut]
        return (self.mag_column, self.snr_column, "flags") + (stars if self.reject_stars
                                                               else ())

    @classmethod
    def from_dict(cls, d: dict | None) -> "Selection":
        """Build from a mapping (e.g. the ``selection:`` block of a YAML config)."""
        d = dict(d or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"Selection: unknown parameter(s) {unknown}; known: {sorted(known)}")
        return cls(**d)

    @classmethod
    def from_yaml(cls, path) -> "Selection":
        """Read a YAML file holding the parameters, at top level or under ``selection:``."""
        path = Path(path)
        with open(path) as f:
            d = yaml.safe_load(f) or {}
        if not isinstance(d, dict):
            raise ValueError(f"{path}: expected a mapping of selection parameters")
        if "selection" in d:
            d = d["selection"]
        try:
            return cls.from_dict(d)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: {err}") from err

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _ramp(distance: np.ndarray, width: float) -> np.ndarray:
    """1 inside the cut, 0 outside; with ``width`` > 0 linear over [-width/2, width/2]."""
    if width == 0:
        return (distance > 0).astype(float)
    return np.clip(distance / width + 0.5, 0.0, 1.0)


def selection_weight(cat: pd.DataFrame, selection: Selection = Selection()) -> np.ndarray:
    """Weight (0..1) of every row of ``cat`` under ``selection``; 0 or 1 for sharp cuts.

    Each row is judged on its own values, so for a catalogue holding all five mcal_types every
    type is selected on its own measurements. Rows with NaN magnitude or S/N, or flags that
    are not tolerated, get 0.
    """
    require_columns(cat, selection.columns)
    mag = cat[selection.mag_column].to_numpy(dtype=float, na_value=np.nan)
    snr = cat[selection.snr_column].to_numpy(dtype=float, na_value=np.nan)
    flags = cat["flags"].to_numpy(dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_snr = np.log(snr / selection.snr_min) if selection.snr_ramp > 0 \
            else snr - selection.snr_min
    weight = (_ramp(mag - selection.mag_min, selection.mag_ramp)
              * _ramp(selection.mag_max - mag, selection.mag_ramp)
              * _ramp(log_snr, selection.snr_ramp))
    good = np.isfinite(mag) & np.isfinite(snr) & ((flags & ~np.int64(selection.flags)) == 0)
    if selection.reject_stars and selection.star_cut == "t_ratio":
        good &= ~star_candidate(cat, t_ratio_max=selection.star_t_ratio_max)
    elif selection.reject_stars:
        good &= ~point_source(cat, n_sigma=selection.star_n_sigma,
                              floor=selection.star_size_floor)
    return np.where(good, weight, 0.0)


def select(cat: pd.DataFrame, selection: Selection = Selection()) -> np.ndarray:
    """Boolean mask of the rows of ``cat`` with a selection weight above 0 (for sharp cuts:
    the rows that pass; see :func:`selection_weight`)."""
    return selection_weight(cat, selection) > 0


def require_selected(cat: pd.DataFrame, mask: np.ndarray, selection: Selection,
                     source: str = "catalogue") -> None:
    """Raise CatalogueError if ``mask`` keeps no row of some mcal_type."""
    n_all = cat["mcal_type"].value_counts()
    n_kept = cat["mcal_type"][mask].value_counts()
    for t in MCAL_TYPES:
        if n_kept.get(t, 0) == 0:
            raise CatalogueError(f"{source}: the selection {selection.to_dict()} keeps no "
                                 f"{t!r} row (of {int(n_all.get(t, 0))})")
