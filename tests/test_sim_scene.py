"""Simulated fields: matched variants, geometry, shear, noise, against independent drawings."""

import galsim
import numpy as np
import pytest

from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.population import Population
from bsm_ml.sim.scene import SETUPS, field_layout, simulate_field

ALL = ["shear_sign", "rotation", "psf_sign"]


def _field(noise=True, seed=4, **kw):
    d = dict(setup="euclid", image_size=180, n_fields=1, variants=ALL, shear=0.02,
             shear_angle_deg=0.0, psf_e1=0.06, psf_e2=-0.02, grid_faint_mag_limit=23.0, seed=seed)
    d.update(kw)
    fid, fseed, cfg = SimConfig.from_dict(d).field_configs()[0]
    return simulate_field(cfg, np.random.default_rng(fseed), fid, seed=fseed, noise=noise), cfg


@pytest.fixture(scope="module")
def grid_field():
    return _field(noise=True)[0], _field(noise=False)[0]


def _key(e):
    m = e.meta
    return (int(np.sign(m["true_g1"] + m["true_g2"])), m["rotated"], m["psf_sign"])


def test_variant_product_and_metadata(grid_field):
    noisy, _ = grid_field
    assert len(noisy) == 8 and len({e.exposure_id for e in noisy}) == 8
    assert {_key(e) for e in noisy} == {(s, r, p) for s in (1, -1) for r in (False, True)
                                         for p in (1, -1)}
    for e in noisy:
        m = e.meta
        s, _, p = _key(e)
        assert m["true_g1"] == pytest.approx(0.02 * s) and m["true_g2"] == pytest.approx(0.0)
        assert (m["true_psf_e1"], m["true_psf_e2"]) == pytest.approx((0.06 * p, -0.02 * p))
        assert m["field_id"] == "f000000" and m["setup"] == "euclid"
        assert m["sigma_w_arcsec"] == 0.2 and e.pixel_scale == 0.1
        assert e.psf_pixel_scale == pytest.approx(0.1 / 5)


def test_variants_share_noise_and_galaxies(grid_field):
    noisy, clean = grid_field
    noise0 = noisy[0].image - clean[0].image
    for a, b in zip(noisy, clean):
        # Pixel noise identical in every variant (up to float rounding of the subtraction).
        assert np.abs((a.image - b.image) - noise0).max() < 1e-12
        assert a.exposure_id == b.exposure_id
    base = noisy[0].truth
    for e in noisy[1:]:
        t = e.truth
        for c in ("mag", "flux", "r_half_arcsec", "sersic_n", "x", "y"):
            np.testing.assert_array_equal(t[c], base[c])       # positions not lensed (default)
        sign = -1 if e.meta["rotated"] else 1                  # rotation flips polarisations
        np.testing.assert_array_equal(t["e1_int"], sign * base["e1_int"])
        np.testing.assert_array_equal(t["e2_int"], sign * base["e2_int"])


def test_noise_level(grid_field):
    noisy, clean = grid_field
    noise = (noisy[0].image - clean[0].image).ravel()
    sigma = 0.1 * 10 ** (-0.4 * (27.7 - 30.0))      # docs/method.md section 2, Euclid mu = 27.7
    assert noisy[0].noise_sigma == pytest.approx(sigma)
    assert abs(noise.std() - sigma) < 4 * sigma / np.sqrt(2 * noise.size)
    assert abs(noise.mean()) < 4 * sigma / np.sqrt(noise.size)


def test_images_match_an_independent_galsim_drawing(grid_field):
    """Each isolated galaxy equals GalSim's standard drawing of the truth with the variant's
    shear and PSF: checks positions (x = column, 0-based), shear, rotation and PSF sign."""
    _, clean = grid_field
    for e in clean[::3]:
        m = e.meta
        psf = galsim.Airy(lam=800, diam=1.2, obscuration=0.3, scale_unit=galsim.arcsec)
        psf = psf.shear(g1=m["true_psf_e1"], g2=m["true_psf_e2"])
        model = np.zeros_like(e.image)
        img = galsim.ImageD(e.image.shape[1], e.image.shape[0], xmin=0, ymin=0, scale=0.1)
        for _, g in e.truth.iterrows():
            gal = galsim.Sersic(g.sersic_n, half_light_radius=g.r_half_arcsec,
                                trunc=4.5 * g.r_half_arcsec, flux=g.flux)
            gal = gal.shear(g1=g.e1_int, g2=g.e2_int).shear(g1=m["true_g1"], g2=m["true_g2"])
            galsim.Convolve(gal, psf).drawImage(image=img, center=galsim.PositionD(g.x, g.y),
                                                add_to_image=True, method="auto")
        model = img.array
        sigma = e.noise_sigma
        assert np.abs(e.image - model).max() < 5e-3 * sigma   # the reference has default gsparams
        # A wrong convention (e.g. x and y swapped, or unrotated) would differ by far more.
        assert np.abs(e.image - model.T).max() > 1.0 * sigma


def test_psf_sign_stored_psf(grid_field):
    noisy, _ = grid_field
    by_key = {_key(e): e for e in noisy}
    plus, minus = by_key[(1, False, 1)].psf_image, by_key[(1, False, -1)].psf_image
    assert np.abs(np.rot90(plus) - minus).max() < 1e-6 * plus.max()
    np.testing.assert_array_equal(by_key[(1, False, 1)].psf_image, by_key[(-1, True, 1)].psf_image)


def test_psf_model_error_only_changes_the_stored_psf():
    clean, _ = _field(noise=False, variants=["psf_sign"], psf_model_delta_e1=0.02)
    clean0, _ = _field(noise=False, variants=["psf_sign"])
    for a, b in zip(clean, clean0):
        np.testing.assert_array_equal(a.image, b.image)         # drawn with the true PSF
        assert not np.allclose(a.psf_image, b.psf_image)
        assert a.meta["model_psf_e1"] == pytest.approx(a.meta["true_psf_e1"] + 0.02)


def test_lensed_positions_follow_the_shear_matrix():
    lensed, _ = _field(noise=False, variants=["shear_sign"], lens_positions=True, layout="random",
                       density_factor=0.05, shear=0.05, shear_angle_deg=30.0, image_size=120)
    plain, _ = _field(noise=False, variants=["shear_sign"], layout="random",
                      density_factor=0.05, shear=0.05, shear_angle_deg=30.0, image_size=120)
    c = (120 - 1) / 2
    for e, e0 in zip(lensed, plain):
        g1, g2 = e.meta["true_g1"], e.meta["true_g2"]
        a = np.array([[1 + g1, g2], [g2, 1 - g1]]) / np.sqrt(1 - g1**2 - g2**2)
        src = np.stack([e0.truth["x"] - c, e0.truth["y"] - c])
        np.testing.assert_allclose(np.stack([e.truth["x"], e.truth["y"]]), a @ src + c,
                                   atol=1e-9)


def test_layouts():
    setup, pop = SETUPS["euclid"], Population()
    base = SimConfig.from_dict({"image_size": 900, "n_fields": 1}).field_configs()[0][2]
    rng = np.random.default_rng(2)
    grid = field_layout(base, setup, pop, rng)
    assert len(grid) == 100                                  # 90" / 9" = 10 per side
    dx = np.diff(np.sort(np.unique(np.rint(grid["x"] / 90))))
    assert np.all(dx == 1)
    # A grid of 10 x 10 centred on the image centre (899 / 2): first point at 449.5 - 4.5 * 90.
    for c in ("x", "y"):
        ideal = 44.5 + 90 * np.rint((grid[c] - 44.5) / 90)
        assert np.all(np.abs(grid[c] - ideal) <= 0.5) and grid[c].std() > 250
    assert grid["mag"].max() <= 25.5
    import dataclasses
    for n_fac in (0.1, 0.2):
        cfg = dataclasses.replace(base, layout="random", density_factor=n_fac)
        gals = field_layout(cfg, setup, pop, rng)
        side = (900 + 2 * 30) * 0.1 / 60                    # arcmin, 3" margins
        mean = n_fac * pop.density() * side**2
        assert abs(len(gals) - mean) < 4 * np.sqrt(mean)
        # Galaxies just outside the image are kept so that their light enters.
        assert ((gals["x"] < 0) | (gals["x"] > 899)).any()
    zero = field_layout(dataclasses.replace(base, layout="random", density_factor=0), setup,
                        pop, rng)
    assert len(zero) == 100                                  # n_fac = 0 is the grid case


@pytest.mark.parametrize("setup", ["ground", "ground_gradient", "gaussian"])
def test_other_setups(setup):
    exps, _ = _field(setup=setup, variants=["psf_sign"], image_size=64)
    s = SETUPS[setup]
    for e in exps:
        assert e.pixel_scale == s.pixel_scale
        assert e.noise_sigma == pytest.approx(s.pixel_scale * 10 ** (-0.4 * (s.noise_mu - 30)))
        assert e.meta["sigma_w_arcsec"] == s.sigma_w_arcsec
        assert e.psf_image.shape[0] % 2 == 1
    assert SETUPS["ground"].noise_mu == 28.1 and SETUPS["ground"].sigma_w_arcsec == 0.6


def test_45_degree_shear_has_exactly_zero_g1():
    exposures, _ = _field(noise=False, shear_angle_deg=45.0, image_size=64,
                          variants=["shear_sign"])
    for e in exposures:
        assert e.meta["true_g1"] == 0.0 and abs(e.meta["true_g2"]) == 0.02


def test_varying_psf_each_galaxy_drawn_with_the_psf_at_its_position():
    """Ground Moffat with e1 from -0.06 (x = 0) to +0.06 (x = n - 1): every isolated galaxy
    is GalSim's drawing with the Moffat sheared by e1(x) at its own x (psf_sign -1 flips the
    pattern), to the set-up's drawing accuracy; with the centre's PSF instead it is 100x worse.
    The exposure carries the PSFEx model of the field."""
    from bsm_ml.psfmodel import PSFExModel

    exps, cfg = _field(noise=False, setup="ground", image_size=100, psf_e1=0.0, psf_e2=0.0,
                       variants=["psf_sign"], psf_variation={"e1": {"x": 0.12}},
                       psf_model_degree=2, grid_faint_mag_limit=21.0)
    n = cfg.image_size

    def reference(e, local):
        img = galsim.ImageD(n, n, xmin=0, ymin=0, scale=0.2)
        for _, g in e.truth.iterrows():
            e1 = e.meta["psf_sign"] * 0.12 * (g.x - (n - 1) / 2) / (n - 1) if local else 0.0
            psf = galsim.Moffat(beta=2.0, fwhm=0.7).shear(g1=e1)
            gal = galsim.Sersic(g.sersic_n, half_light_radius=g.r_half_arcsec,
                                trunc=4.5 * g.r_half_arcsec, flux=g.flux)
            gal = gal.shear(g1=g.e1_int, g2=g.e2_int).shear(g1=e.meta["true_g1"],
                                                           g2=e.meta["true_g2"])
            galsim.Convolve(gal, psf).drawImage(image=img, center=galsim.PositionD(g.x, g.y),
                                                add_to_image=True, method="auto")
        return img.array

    for e in exps:
        assert isinstance(e.psf_model, PSFExModel) and e.meta["psf_varying"]
        local = np.abs(e.image - reference(e, True)).max() / e.noise_sigma
        centre = np.abs(e.image - reference(e, False)).max() / e.noise_sigma
        assert local < 0.05 and local < 0.01 * centre, (local, centre)


def test_psf_variation_config_errors_name_the_key():
    with pytest.raises(ValueError, match="psf_variation: unknown quantity"):
        SimConfig.from_dict({"psf_variation": {"e3": {"x": 0.1}}})
    with pytest.raises(ValueError, match="psf_variation: e1 must map terms"):
        SimConfig.from_dict({"psf_variation": {"e1": {"z": 0.1}}})
    with pytest.raises(ValueError, match=r"psf_variation: e1.x must be a finite number"):
        SimConfig.from_dict({"psf_variation": {"e1": {"x": "a"}}})


def test_stars_are_psf_images_added_to_an_unchanged_field():
    """Stars on: every variant is the star-free field (same galaxies, noise) plus point sources
    at the truth positions, each the variant's PSF (pixel included) with the truth flux."""
    (plain, _), (starry, _) = _field(noise=True), _field(noise=True, star_density_arcmin2=60.0)
    for a, b in zip(plain, starry):
        stars = b.truth[b.truth["star"]]
        assert len(stars) == b.meta["n_stars"] > 3
        assert (b.truth[~b.truth["star"]].drop(columns="star").reset_index(drop=True)
                .equals(a.truth))
        m = b.meta
        psf = galsim.Airy(lam=800, diam=1.2, obscuration=0.3, scale_unit=galsim.arcsec)
        psf = psf.shear(g1=m["true_psf_e1"], g2=m["true_psf_e2"])
        img = galsim.ImageD(b.image.shape[1], b.image.shape[0], xmin=0, ymin=0, scale=0.1)
        for _, s in stars.iterrows():
            psf.withFlux(s.flux).drawImage(image=img, center=galsim.PositionD(s.x, s.y),
                                           add_to_image=True, method="auto")
        assert np.abs(b.image - a.image - img.array).max() < 5e-3 * b.noise_sigma
        assert not b.truth["star"].iloc[:len(a.truth)].any()


def test_stars_take_the_psf_at_their_position():
    """Under a PSF varying across the field, each star is the local PSF (e1 from -0.06 to
    +0.06 in x, ground Moffat), to the drawing accuracy of the galaxies' test (stars as faint
    as its galaxies: m > 21); with the centre's PSF instead it is 10x worse."""
    kw = dict(noise=False, setup="ground", image_size=100, psf_e1=0.0, psf_e2=0.0,
              variants=["psf_sign"], psf_variation={"e1": {"x": 0.12}}, grid_faint_mag_limit=21.0)
    (plain, cfg), (starry, _) = _field(**kw), _field(star_density_arcmin2=150.0,
                                                      star_bright_mag=21.0, **kw)
    n = cfg.image_size

    def residual(a, b, stars, local):
        img = galsim.ImageD(n, n, xmin=0, ymin=0, scale=0.2)
        for _, s in stars.iterrows():
            e1 = b.meta["psf_sign"] * 0.12 * (s.x - (n - 1) / 2) / (n - 1) if local else 0.0
            galsim.Moffat(beta=2.0, fwhm=0.7, flux=s.flux).shear(g1=e1).drawImage(
                image=img, center=galsim.PositionD(s.x, s.y), add_to_image=True, method="auto")
        return np.abs(b.image - a.image - img.array).max() / b.noise_sigma

    for a, b in zip(plain, starry):
        stars = b.truth[b.truth["star"]]
        assert len(stars) > 3
        local, centre = residual(a, b, stars, True), residual(a, b, stars, False)
        assert local < 0.1 and local < 0.1 * centre, (local, centre)


def _stamp_galaxies():
    """A few galaxies for the stamp tests: faint and bright (all three GSParams tiers), one at
    an exact pixel centre (no sub-pixel offset), one partly off the image."""
    gals = Population().draw(7, np.random.default_rng(11))
    gals.loc[0, "flux"] = 4000.0                # tier 2 (> 1500 sigma)
    gals.loc[1, "flux"] = 500.0                 # tier 1
    gals.insert(0, "y", [30.3, 20.0, 55.7, 70.1, 12.9, 44.4, 78.6])
    gals.insert(0, "x", [31.6, 40.0, 12.2, 66.5, 50.5, 2.1, 25.3])
    return gals


def _galsim_stamps(gals, half, psfs, shape, sigma, shear, fft_sizes=None):
    """The same galaxies drawn with GalSim's public drawImage, one stamp each."""
    from bsm_ml.sim.scene import GSPARAMS_TIERS, gsparams_index, unit_sersic

    image = galsim.ImageD(shape[1], shape[0], xmin=0, ymin=0, scale=0.1)
    tiers = gsparams_index(gals["flux"].to_numpy() / sigma)
    for i, g in enumerate(gals.itertuples()):
        gs = GSPARAMS_TIERS[tiers[i]][1]
        if fft_sizes is not None:
            gs = gs.withParams(minimum_fft_size=galsim.Image.good_fft_size(int(fft_sizes[i])))
        gal = unit_sersic(g.sersic_n, GSPARAMS_TIERS[tiers[i]][1]).withGSParams(gs)
        gal = gal.dilate(g.r_half_arcsec).withFlux(g.flux).shear(g1=g.e1_int, g2=g.e2_int)
        gal = gal.shear(g1=shear[0], g2=shear[1])
        ix, iy = int(np.floor(g.x + 0.5)), int(np.floor(g.y + 0.5))
        h = int(half[i])
        stamp = galsim.ImageD(galsim.BoundsI(ix - h, ix + h, iy - h, iy + h), scale=0.1)
        galsim.Convolve(gal, psfs[i].withGSParams(gs), gsparams=gs).drawImage(
            image=stamp, center=galsim.PositionD(g.x, g.y), method="auto")
        overlap = stamp.bounds & image.bounds
        image[overlap] += stamp[overlap]
    return image.array


def test_stamps_are_galsims_drawing_bit_for_bit():
    """draw_galaxies (PSF and pixel k-images computed once per FFT grid, GalSim's drawing
    steps called directly) gives GalSim's drawImage pixels exactly: constant and per-galaxy
    PSFs, GalSim's own FFT box and a given one (as GalSim's minimum_fft_size)."""
    from bsm_ml.sim.psf import PSFSpec
    from bsm_ml.sim.scene import draw_galaxies, stamp_half_widths

    gals, sigma, shape, shear = _stamp_galaxies(), 0.8318, (90, 80), (0.01, -0.02)
    spec = PSFSpec("airy", e1=0.05, e2=-0.01)
    half = np.minimum(stamp_half_widths(gals, spec, 0.1, sigma, 12.8, 0.02), 40)
    psf = spec.galsim()
    own = [PSFSpec("airy", e1=0.01 * i).galsim() for i in range(len(gals))]
    boxes = 2 * half + np.arange(len(gals)) * 9
    for psfs, boxes_i in ((psf, None), (own, None), (psf, boxes), (own, boxes)):
        new = draw_galaxies(shape, gals, half, psfs, 0.1, sigma, shear=shear, fft_sizes=boxes_i)
        ref = _galsim_stamps(gals, half, [psf] * len(gals) if psfs is psf else own, shape,
                             sigma, shear, boxes_i)
        assert new.max() > 100 * sigma
        assert np.array_equal(new, ref), np.abs(new - ref).max() / sigma


def test_another_galsim_draws_through_its_public_drawing(monkeypatch):
    """With a GalSim whose internals are not the pinned ones, draw_galaxies uses drawImage
    itself: the same pixels as the pinned steps, constant PSF, GalSim's box and a given one."""
    from bsm_ml.sim import scene
    from bsm_ml.sim.psf import PSFSpec

    gals, sigma, shape = _stamp_galaxies(), 0.8318, (90, 80)
    spec = PSFSpec("airy", e1=0.05, e2=-0.01)
    half = np.minimum(scene.stamp_half_widths(gals, spec, 0.1, sigma, 12.8, 0.02), 40)
    boxes = 2 * half + np.arange(len(gals)) * 9
    for boxes_i in (None, boxes):
        args = (shape, gals, half, spec.galsim(), 0.1, sigma)
        pinned = scene.draw_galaxies(*args, shear=(0.01, -0.02), fft_sizes=boxes_i)
        with monkeypatch.context() as m:
            m.setattr(scene, "GALSIM_DRAWING_STEPS_PINNED", False)
            public = scene.draw_galaxies(*args, shear=(0.01, -0.02), fft_sizes=boxes_i)
        assert np.array_equal(pinned, public), np.abs(pinned - public).max() / sigma


def test_fft_box_keeps_the_wrapped_light_below_its_tolerance():
    """Each faint galaxy drawn on its box from fft_box_sizes against a 512-pixel box (copies
    40" away): every pixel differs by less than the tolerance (the bound is per copy; the
    nearest dominates). The tighter tolerance needs larger boxes than stamp + stamp."""
    from bsm_ml.sim.psf import PSFSpec
    from bsm_ml.sim.scene import draw_galaxies, fft_box_sizes, stamp_half_widths

    gals, sigma, shape = _stamp_galaxies().iloc[2:], 0.8318, (90, 80)
    spec = PSFSpec("airy", e1=0.05)
    half = stamp_half_widths(gals, spec, 0.1, sigma, 12.8, 0.01)
    for tol in (2.5e-5, 1e-5):
        boxes = fft_box_sizes(half, gals, spec, 0.1, sigma, 12.8, 0.01, tol)
        assert (boxes > 2 * half + 1).all() and (boxes < 512).all()
        for i in range(len(gals)):
            one = dict(shape=shape, gals=gals.iloc[i:i + 1], half_widths=half[i:i + 1],
                       psf=spec.galsim(), pixel_scale=0.1, noise_sigma=sigma)
            small = draw_galaxies(**one, fft_sizes=boxes[i:i + 1])
            large = draw_galaxies(**one, fft_sizes=[512])
            assert 0 < np.abs(small - large).max() < tol * sigma


def test_fft_wrap_tolerance_is_checked():
    with pytest.raises(ValueError, match="fft_wrap_tolerance"):
        SimConfig.from_dict({"fft_wrap_tolerance": 0.0})
    with pytest.raises(ValueError, match="fft_wrap_tolerance"):
        SimConfig.from_dict({"fft_wrap_tolerance": "small"})
