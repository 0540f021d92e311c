"""The GEMS-like population against the numbers of docs/method.md section 6, typed in independently."""

import numpy as np
import pytest
from scipy import integrate, stats

from bsm_ml.sim.population import Population

SLOPE, INTERCEPT = 0.3742, -8.2493          # log10 N per arcmin^2 per 0.5 mag


def _counts_per_mag(m, faint_slope=SLOPE):
    """Spec counts normalised to 36 / arcmin^2 in 20 < m < 24.5, continuing with faint_slope."""
    raw = lambda x: 2 * 10 ** (SLOPE * x + INTERCEPT)  # noqa: E731  per mag
    norm = 36.0 / integrate.quad(raw, 20, 24.5)[0]
    if m <= 24.5:
        return norm * raw(m)
    return norm * raw(24.5) * 10 ** (faint_slope * (m - 24.5))


@pytest.mark.parametrize("faint_slope", [None, 0.2])
def test_counts_normalisation_and_slopes(faint_slope):
    pop = Population(faint_slope=faint_slope)
    slope = SLOPE if faint_slope is None else faint_slope
    rng = np.random.default_rng(11)
    area = 50.0                                          # arcmin^2
    expected_total = integrate.quad(lambda m: _counts_per_mag(m, slope), 20, 24.5)[0] + \
        integrate.quad(lambda m: _counts_per_mag(m, slope), 24.5, 29)[0]
    assert pop.density() == pytest.approx(expected_total, rel=1e-9)
    mag = pop.draw_magnitudes(rng.poisson(pop.density() * area), rng)
    assert mag.min() >= 20 and mag.max() <= 29
    # Counts in half-magnitude bins against the spec, each within 4 Poisson sigma.
    edges = np.arange(20, 29.01, 0.5)
    hist = np.histogram(mag, edges)[0]
    expect = np.array([integrate.quad(lambda m: _counts_per_mag(m, slope), a, b)[0] * area
                       for a, b in zip(edges[:-1], edges[1:])])
    assert np.all(np.abs(hist - expect) < 4 * np.sqrt(expect) + 1)
    n_sci = np.sum((mag > 20) & (mag < 24.5))
    assert abs(n_sci - 36 * area) < 4 * np.sqrt(36 * area)


def test_ellipticity_distribution():
    rng = np.random.default_rng(3)
    e1, e2 = Population().draw_ellipticity(200_000, rng)
    e = np.hypot(e1, e2)
    assert e.max() <= 0.7
    # Truncated Rayleigh(0.25) mean, computed independently.
    pdf = lambda x: x / 0.25**2 * np.exp(-x**2 / (2 * 0.25**2))  # noqa: E731
    mean = integrate.quad(lambda x: x * pdf(x), 0, 0.7)[0] / integrate.quad(pdf, 0, 0.7)[0]
    err = e.std() / np.sqrt(e.size)
    assert abs(e.mean() - mean) < 4 * err
    assert abs(e.mean() - 0.31) < 0.01
    # Random orientation: no preferred direction.
    assert abs(e1.mean()) < 4 * e1.std() / np.sqrt(e.size)
    assert abs(e2.mean()) < 4 * e2.std() / np.sqrt(e.size)


@pytest.mark.parametrize("m", [20.0, 22.5, 24.0, 26.0, 28.5])
def test_size_magnitude_relation(m):
    rng = np.random.default_rng(int(m * 10))
    n = 20_000
    log_r = np.log10(Population().draw_r_half(np.full(n, m), rng))
    dist = stats.skewnorm(-0.58, loc=-0.10831 * m + 2.07381, scale=-0.021479 * m + 0.69013)
    # The population truncates at 0.01" and 3"; the expected median accounts for that.
    lo, hi = dist.cdf(np.log10(0.01)), dist.cdf(np.log10(3.0))
    median = dist.ppf(lo + 0.5 * (hi - lo))
    err = 1.2533 * dist.std() / np.sqrt(n)
    assert abs(np.median(log_r) - median) < 4 * err
    assert log_r.max() <= np.log10(3.0)


def test_sersic_index_distribution():
    rng = np.random.default_rng(5)
    pop = Population()
    n = pop.draw_sersic_n(50_000, rng)
    assert n.min() >= 0.3 - 1e-12 and n.max() <= 4.5 + 1e-12
    assert len(np.unique(n)) <= pop.n_sersic_grid
    a, b = (np.log(0.3) - np.log(1.2)), (np.log(4.5) - np.log(1.2))
    dist = stats.truncnorm(a, b, loc=np.log(1.2), scale=1.0)
    half_step = np.log(4.5 / 0.3) / (pop.n_sersic_grid - 1) / 2
    err = 1.2533 * dist.std() / np.sqrt(n.size)
    assert abs(np.median(np.log(n)) - dist.median()) < 4 * err + half_step
    assert abs(np.mean(np.log(n)) - dist.mean()) < 4 * dist.std() / np.sqrt(n.size) + half_step


def test_draw_is_reproducible_and_uses_only_the_generator():
    pop = Population()
    a = pop.draw(500, np.random.default_rng(9))
    np.random.seed(0)
    b = pop.draw(500, np.random.default_rng(9))
    assert a.equals(b)
    assert not a.equals(pop.draw(500, np.random.default_rng(10)))
    assert np.allclose(a["flux"], 10 ** (-0.4 * (a["mag"] - 30.0)))


def test_bad_population_parameters():
    with pytest.raises(ValueError, match="faint_mag_limit"):
        Population(faint_mag_limit=33)
    with pytest.raises(ValueError, match="faint_mag_limit"):
        Population(faint_mag_limit=19)


def test_star_counts_follow_the_power_law_and_density():
    from bsm_ml.sim.population import StarPopulation

    stars = StarPopulation(density_arcmin2=30.0, bright_mag_limit=18.0, faint_mag_limit=25.0,
                           slope=0.15)
    area = 200.0
    tab = stars.draw(area, np.random.default_rng(2), zero_point=30.0)
    n_exp = 30.0 * area
    assert abs(len(tab) - n_exp) < 4 * np.sqrt(n_exp)
    np.testing.assert_allclose(tab.flux, 10 ** (-0.4 * (tab.mag - 30.0)), rtol=1e-12)
    # dN/dm proportional to 10**(0.15 m), normalised over 18..25: counts per magnitude bin
    # within 4 Poisson sigma of the integral.
    edges = np.arange(18.0, 25.01, 1.0)
    k = 0.15 * np.log(10)
    norm = len(tab) / (np.exp(k * 25.0) - np.exp(k * 18.0))
    expect = norm * (np.exp(k * edges[1:]) - np.exp(k * edges[:-1]))
    hist = np.histogram(tab.mag, edges)[0]
    assert np.all(np.abs(hist - expect) < 4 * np.sqrt(expect))
    assert hist[-1] > 2 * hist[0]          # 10**(0.15 * 6) = 7.9 times more at the faint end


def test_no_stars_take_no_random_draws():
    from bsm_ml.sim.population import StarPopulation

    rng = np.random.default_rng(5)
    assert len(StarPopulation().draw(100.0, rng)) == 0
    assert rng.random() == np.random.default_rng(5).random()
    with pytest.raises(ValueError, match="density_arcmin2"):
        StarPopulation(density_arcmin2=-1.0)
