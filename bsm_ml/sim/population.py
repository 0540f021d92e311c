"""The GEMS-like galaxy population of docs/method.md section 6.

Stand-in fits to the GEMS catalogue (the catalogue itself is not available):

- number counts, in log10 per arcmin^2 per 0.5 mag: ``log10 N = 0.3742 m - 8.2493``, rescaled so
  that there are 36 galaxies per arcmin^2 with 20 < m < 24.5; fainter than 24.5 the counts go on
  with a configurable slope (default: the same slope) down to a faint limit (29);
- half-light radius: ``log10 r_h [arcsec]`` skew-normal (``scipy.stats.skewnorm``) with shape
  a = -0.58, location -0.10831 m + 2.07381 and scale -0.021479 m + 0.69013 (the scale shrinks with
  magnitude and reaches zero at m = 32.13, so magnitudes must stay fainter-limited below that);
- Sersic index n: lognormal with sigma 1 and scale (median) 1.2, truncated to 0.3 <= n <= 4.5;
- intrinsic ellipticity |eps| = (a - b)/(a + b): Rayleigh with sigma 0.25 truncated at 0.7, random
  orientation; eps is shear-like (a galaxy is a round Sersic sheared by g = eps).

Every draw takes an explicit ``rng: np.random.Generator``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
from scipy import special, stats

__all__ = ["Population", "GalaxyTable", "StarPopulation"]

#: Columns of a drawn galaxy table (intrinsic, unlensed, unrotated properties).
GalaxyTable = pd.DataFrame


@dataclasses.dataclass(frozen=True)
class Population:
    """GEMS-like galaxy population (docs/method.md section 6).

    Parameters
    ----------
    count_slope, count_intercept : float
        log10 N per arcmin^2 per 0.5 mag = count_slope * m + count_intercept (before rescaling).
    norm_density : float
        Galaxies per arcmin^2 in ``norm_mag_range`` after rescaling (36).
    norm_mag_range : (float, float)
        Magnitude range of the normalisation (20, 24.5); its faint end is also where the
        faint-end slope takes over.
    bright_mag_limit, faint_mag_limit : float
        Magnitude range drawn from (20, 29).
    faint_slope : float or None
        d log10 N / dm fainter than ``norm_mag_range[1]``; None means ``count_slope``.
    size_shape : float
        Skew-normal shape a of log10 r_h (-0.58).
    size_loc, size_scale : (float, float)
        (slope, intercept) of the skew-normal location and scale as linear functions of m.
    r_half_range_arcsec : (float, float)
        Sizes outside this range are redrawn (a truncation, not a clip): the skew-normal's tail
        otherwise gives a few unrealistically large bright galaxies whose stamps dominate the
        drawing time.
    sersic_median, sersic_sigma, sersic_range : float, float, (float, float)
        Lognormal Sersic index: ln n ~ Normal(ln median, sigma) truncated to ``sersic_range``.
    n_sersic_grid : int
        Drawn indices are rounded to this many values evenly spaced in ln n over
        ``sersic_range``. GalSim builds an expensive lookup table for every distinct n and caches
        about 100 of them; the rounding (3.4% steps for 80 values) keeps them cached. The truth
        table records the rounded value, which is what is drawn.
    e_sigma, e_max : float
        Rayleigh sigma of |eps| and its truncation (0.25, 0.7).
    """

    count_slope: float = 0.3742
    count_intercept: float = -8.2493
    norm_density: float = 36.0
    norm_mag_range: tuple = (20.0, 24.5)
    bright_mag_limit: float = 20.0
    faint_mag_limit: float = 29.0
    faint_slope: float | None = None
    size_shape: float = -0.58
    size_loc: tuple = (-0.10831, 2.07381)
    size_scale: tuple = (-0.021479, 0.69013)
    r_half_range_arcsec: tuple = (0.01, 3.0)
    sersic_median: float = 1.2
    sersic_sigma: float = 1.0
    sersic_range: tuple = (0.3, 4.5)
    n_sersic_grid: int = 80
    e_sigma: float = 0.25
    e_max: float = 0.7

    def __post_init__(self):
        if not self.bright_mag_limit < self.faint_mag_limit:
            raise ValueError(f"faint_mag_limit ({self.faint_mag_limit}) must be fainter than "
                             f"bright_mag_limit ({self.bright_mag_limit})")
        m_zero = -self.size_scale[1] / self.size_scale[0]
        if self.faint_mag_limit >= m_zero:
            raise ValueError(f"faint_mag_limit = {self.faint_mag_limit} is beyond m = "
                             f"{m_zero:.2f}, where the size distribution's scale reaches zero")
        lo, hi = self.sersic_range
        if not (0.3 <= lo < hi <= 6.2):
            raise ValueError(f"sersic_range {self.sersic_range} must lie within GalSim's "
                             f"0.3 <= n <= 6.2")

    # -- number counts ------------------------------------------------------------------
    @property
    def _faint_slope(self) -> float:
        return self.count_slope if self.faint_slope is None else float(self.faint_slope)

    def _segments(self):
        """Piecewise power laws [(m0, m1, slope, dN/dm at m0 per arcmin^2 per mag)]."""
        m_lo, m_hi = self.norm_mag_range
        a = self.count_slope
        # Unnormalised differential counts per mag: 2 * 10**(a m + b) (the fit is per 0.5 mag).
        raw = _powerlaw_integral(m_lo, m_hi, a, 2 * 10 ** (a * m_lo + self.count_intercept))
        amp = self.norm_density / raw          # rescaling to 36 per arcmin^2 in m_lo..m_hi
        dndm = lambda m: amp * 2 * 10 ** (a * m + self.count_intercept)  # noqa: E731
        knot = m_hi
        segs = []
        if self.bright_mag_limit < knot:
            segs.append((self.bright_mag_limit, min(knot, self.faint_mag_limit), a,
                         dndm(self.bright_mag_limit)))
        if self.faint_mag_limit > knot:
            s = self._faint_slope
            start = max(knot, self.bright_mag_limit)
            segs.append((start, self.faint_mag_limit, s,
                         dndm(knot) * 10 ** (s * (start - knot))))
        return segs

    def density(self, mag_range=None) -> float:
        """Galaxies per arcmin^2 with magnitude in ``mag_range`` (default: the drawn range)."""
        lo, hi = mag_range if mag_range is not None else (self.bright_mag_limit,
                                                           self.faint_mag_limit)
        total = 0.0
        for m0, m1, s, d0 in self._segments():
            a, b = max(m0, lo), min(m1, hi)
            if b > a:
                total += _powerlaw_integral(a, b, s, d0 * 10 ** (s * (a - m0)))
        return total

    def draw_magnitudes(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` magnitudes from the normalised counts between the bright and faint limits."""
        segs = self._segments()
        weights = np.array([_powerlaw_integral(m0, m1, s, d0) for m0, m1, s, d0 in segs])
        which = rng.choice(len(segs), size=n, p=weights / weights.sum())
        u = rng.random(n)
        mag = np.empty(n)
        for i, (m0, m1, s, _) in enumerate(segs):
            sel = which == i
            mag[sel] = _powerlaw_inverse_cdf(u[sel], m0, m1, s)
        return mag

    # -- sizes, profiles, shapes --------------------------------------------------------
    def size_distribution(self, mag):
        """The frozen scipy skew-normal of log10 r_h [arcsec] at magnitude(s) ``mag``."""
        mag = np.asarray(mag, dtype=float)
        loc = self.size_loc[0] * mag + self.size_loc[1]
        scale = self.size_scale[0] * mag + self.size_scale[1]
        return stats.skewnorm(self.size_shape, loc=loc, scale=scale)

    def draw_r_half(self, mag, rng: np.random.Generator) -> np.ndarray:
        """Half-light radii in arcsec for magnitudes ``mag`` (truncated to the allowed range)."""
        mag = np.atleast_1d(np.asarray(mag, dtype=float))
        lo, hi = np.log10(self.r_half_range_arcsec)
        log_r = np.empty(mag.shape)
        todo = np.arange(mag.size)
        while todo.size:
            draw = self.size_distribution(mag[todo]).rvs(random_state=rng)
            draw = np.atleast_1d(draw)
            ok = (draw >= lo) & (draw <= hi)
            log_r[todo[ok]] = draw[ok]
            todo = todo[~ok]
        return 10 ** log_r

    def sersic_grid(self) -> np.ndarray:
        """The allowed (rounded) Sersic indices, evenly spaced in ln n."""
        return np.exp(np.linspace(*np.log(self.sersic_range), self.n_sersic_grid))

    def draw_sersic_n(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Sersic indices: truncated lognormal, rounded to ``sersic_grid`` (see the class doc)."""
        mu = np.log(self.sersic_median)
        a, b = (np.log(self.sersic_range) - mu) / self.sersic_sigma
        # Inverse-CDF sampling of the truncated normal in ln n.
        u = special.ndtr(a) + rng.random(n) * (special.ndtr(b) - special.ndtr(a))
        ln_n = mu + self.sersic_sigma * special.ndtri(u)
        grid = np.log(self.sersic_grid())
        step = grid[1] - grid[0]
        idx = np.clip(np.rint((ln_n - grid[0]) / step).astype(int), 0, grid.size - 1)
        return np.exp(grid[idx])

    def draw_ellipticity(self, n: int, rng: np.random.Generator):
        """Intrinsic (e1, e2): |eps| truncated Rayleigh, orientation uniform (shear-like eps)."""
        s2 = 2 * self.e_sigma**2
        u_max = -np.expm1(-self.e_max**2 / s2)           # Rayleigh CDF at e_max
        e = np.sqrt(-s2 * np.log1p(-rng.random(n) * u_max))
        theta = rng.random(n) * np.pi                  # position angle; eps turns by 2 theta
        return e * np.cos(2 * theta), e * np.sin(2 * theta)

    def draw(self, n: int, rng: np.random.Generator, zero_point: float = 30.0,
             faint_mag_limit: float | None = None) -> GalaxyTable:
        """Draw ``n`` galaxies: columns mag, flux, r_half_arcsec, sersic_n, e1_int, e2_int.

        ``faint_mag_limit`` overrides the population's faint limit for this draw (grid layouts
        stop near the science cut). Flux is in counts for ``zero_point``: 10**(-0.4 (m - ZP)).
        """
        pop = self if faint_mag_limit is None else dataclasses.replace(
            self, faint_mag_limit=faint_mag_limit)
        mag = pop.draw_magnitudes(n, rng)
        r_half = pop.draw_r_half(mag, rng) if n else np.empty(0)
        sersic_n = pop.draw_sersic_n(n, rng)
        e1, e2 = pop.draw_ellipticity(n, rng)
        return pd.DataFrame({"mag": mag, "flux": 10 ** (-0.4 * (mag - zero_point)),
                             "r_half_arcsec": r_half, "sersic_n": sersic_n,
                             "e1_int": e1, "e2_int": e2})


@dataclasses.dataclass(frozen=True)
class StarPopulation:
    """Stars: point sources with power-law number counts (docs/method.md 12).

    Parameters
    ----------
    density_arcmin2 : float
        Stars per arcmin^2 between ``bright_mag_limit`` and ``faint_mag_limit``; 0 (the
        simulation's default) gives none.
    bright_mag_limit, faint_mag_limit : float
        Magnitude range.
    slope : float
        d log10 N / dm (counts per magnitude proportional to 10**(slope m)). Star counts at high
        Galactic latitude rise far more slowly with magnitude than galaxy counts (0.37 here);
        the default 0.15 gives about 1.4x more stars per magnitude at m = 24 than at m = 23.
    """

    density_arcmin2: float = 0.0
    bright_mag_limit: float = 18.0
    faint_mag_limit: float = 25.0
    slope: float = 0.15

    def __post_init__(self):
        if not self.density_arcmin2 >= 0:
            raise ValueError(f"StarPopulation: density_arcmin2 must be >= 0, got "
                             f"{self.density_arcmin2!r}")
        if not self.bright_mag_limit < self.faint_mag_limit:
            raise ValueError(f"StarPopulation: bright_mag_limit ({self.bright_mag_limit}) must "
                             f"be < faint_mag_limit ({self.faint_mag_limit})")

    def draw(self, area_arcmin2: float, rng: np.random.Generator,
             zero_point: float = 30.0) -> pd.DataFrame:
        """A Poisson number (mean density x area) of stars: columns mag, flux (counts for
        ``zero_point``). No draw at all from ``rng`` when the density is 0, so a simulation
        without stars is the same whether or not this is called."""
        if self.density_arcmin2 == 0:
            return pd.DataFrame({"mag": np.empty(0), "flux": np.empty(0)})
        n = int(rng.poisson(self.density_arcmin2 * area_arcmin2))
        mag = _powerlaw_inverse_cdf(rng.random(n), self.bright_mag_limit, self.faint_mag_limit,
                                    self.slope)
        return pd.DataFrame({"mag": mag, "flux": 10 ** (-0.4 * (mag - zero_point))})


def _powerlaw_integral(m0, m1, slope, d0):
    """Integral over [m0, m1] of d0 * 10**(slope (m - m0))."""
    if slope == 0:
        return d0 * (m1 - m0)
    k = slope * np.log(10)
    return d0 * np.expm1(k * (m1 - m0)) / k


def _powerlaw_inverse_cdf(u, m0, m1, slope):
    """Magnitudes on [m0, m1] with density proportional to 10**(slope m), from uniforms u."""
    if slope == 0:
        return m0 + u * (m1 - m0)
    k = slope * np.log(10)
    return m0 + np.log1p(u * np.expm1(k * (m1 - m0))) / k
