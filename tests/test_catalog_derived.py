"""Columns derived from a catalogue: the nearest-neighbour distance."""

import numpy as np
import pandas as pd
import pytest

from bsm_ml.catalog import CatalogueError, nearest_neighbour_arcsec, with_derived_columns


def _positions(rng, n_exposures=3, n=40):
    rows = []
    for e in range(n_exposures):
        for t in ("noshear", "1p"):
            k = n if e else 1  # exposure 0 has a single detection per type
            rows.append(pd.DataFrame({"exposure_id": f"e{e}", "mcal_type": t,
                                      "x": rng.uniform(0, 100, k), "y": rng.uniform(0, 100, k),
                                      "pixel_scale": 0.1 * (e + 1)}))
    return pd.concat(rows, ignore_index=True).sample(frac=1, random_state=1)


def test_nearest_neighbour_matches_brute_force_per_exposure_and_type():
    cat = _positions(np.random.default_rng(3))
    got = nearest_neighbour_arcsec(cat)
    for i, (_, row) in enumerate(cat.iterrows()):
        same = cat[(cat.exposure_id == row.exposure_id) & (cat.mcal_type == row.mcal_type)]
        d = np.hypot(same.x - row.x, same.y - row.y).to_numpy()
        d = d[d > 0]
        expected = d.min() * row.pixel_scale if d.size else np.inf
        assert got[i] == pytest.approx(expected, rel=1e-12)
    assert np.isinf(got[cat.exposure_id.to_numpy() == "e0"]).all()


def test_derived_columns_are_added_on_request_and_need_their_inputs():
    cat = _positions(np.random.default_rng(4))
    out = with_derived_columns(cat, ["nn_dist_arcsec", "mag_w"])
    assert "nn_dist_arcsec" in out and "nn_dist_arcsec" not in cat
    assert with_derived_columns(cat, ["mag_w"]) is cat
    with pytest.raises(CatalogueError, match="pixel_scale"):
        with_derived_columns(cat.drop(columns="pixel_scale"), ["nn_dist_arcsec"], "cat.parquet")


def test_t_ratio_is_one_for_the_psf_itself_and_flags_point_sources():
    """A star drawn at the image scale, measured like a detection, against the PSF measured
    from its 5x oversampled effective-PSF image (as MetaDetection does): T_ratio = 1; a galaxy
    (PSF x exponential) is larger; the star candidate follows the documented cut."""
    import galsim

    from bsm_ml.catalog import STAR_T_RATIO_MAX, star_candidate, t_ratio
    from bsm_ml.measure import measure_psf, measure_stamps

    scale = 0.1
    psf = galsim.Airy(lam=800, diam=1.2, obscuration=0.3, scale_unit=galsim.arcsec)
    psf = psf.shear(g1=0.05)
    objects = {"star": psf, "galaxy": galsim.Convolve(psf, galsim.Exponential(
        half_light_radius=0.2))}
    stamps = np.stack([o.withFlux(100.0).drawImage(nx=41, ny=41, scale=scale).array
                       for o in objects.values()])
    shapes = measure_stamps(stamps, pixel_scale=scale, sigma_w_arcsec=0.2)
    eff = galsim.Convolve(psf, galsim.Pixel(scale)).drawImage(
        nx=205, ny=205, scale=scale / 5, method="no_pixel").array
    psf_cols = measure_psf(eff / eff.sum(), psf_pixel_scale=scale / 5, image_pixel_scale=scale,
                           sigma_w_arcsec=0.2)
    cat = pd.DataFrame({"T_pix2": shapes["T_pix2"].to_numpy(),
                        "psf_T_pix2": psf_cols["psf_T_pix2"]})
    ratio = t_ratio(cat)
    assert ratio[0] == pytest.approx(1.0, abs=2e-3)
    assert ratio[1] > 1.5 * STAR_T_RATIO_MAX
    assert star_candidate(cat).tolist() == [True, False]
    nan = pd.DataFrame({"T_pix2": [np.nan], "psf_T_pix2": [1.0]})
    assert not star_candidate(nan)[0]
    assert "T_ratio" in with_derived_columns(cat, ["T_ratio", "star"])


@pytest.mark.parametrize("profile", ["gaussian", "moffat"])
def test_size_excess_of_a_point_source_in_white_noise_is_unit_normal(profile):
    """Stars (the PSF at random sub-pixel positions) in white noise of known sigma, measured like
    detections, against the noise-free PSF: (T_ratio - 1) / sigma(T_ratio) has mean 0 and
    standard deviation 1 (docs/method.md 5.8), each within 4 of its own errors (1/sqrt(N),
    1/sqrt(2N)); a galaxy (the PSF convolved with a Gaussian of the same FWHM) at the same
    S/N is not a point source."""
    import galsim

    from bsm_ml.catalog import point_source, size_excess_sigma
    from bsm_ml.measure import measure_psf, measure_stamps
    from bsm_ml.metadetect.pipeline import fixed_weight_snr

    scale, sigma_w, n, size, noise = 0.2, 0.6, 4000, 33, 1.0
    psf = (galsim.Gaussian(fwhm=0.7) if profile == "gaussian"
           else galsim.Moffat(beta=3.0, fwhm=0.7)).shear(g1=0.03, g2=-0.02)
    rng = np.random.default_rng(16)
    # 40 sub-pixel positions, each with n / 40 noise realisations (drawing is the slow part).
    offsets = np.repeat(rng.uniform(-0.5, 0.5, (40, 2)), n // 40, axis=0)
    # snr_w ~ 100: the statistic's O(1 / snr_w) noise bias (0.05 at snr_w ~ 50) is then below
    # the tolerance.
    flux = 80.0 * noise * np.sqrt(np.pi) * sigma_w / scale / 0.6
    clean = np.stack([psf.withFlux(flux).drawImage(nx=size, ny=size, scale=scale,
                                                   offset=tuple(o)).array
                      for o in offsets[::n // 40]])
    stamps = np.repeat(clean, n // 40, axis=0) + rng.normal(0.0, noise, (n, size, size))
    eff = galsim.Convolve(psf, galsim.Pixel(scale)).drawImage(
        nx=5 * size, ny=5 * size, scale=scale / 5, method="no_pixel").array
    psf_cols = measure_psf(eff / eff.sum(), psf_pixel_scale=scale / 5, image_pixel_scale=scale,
                           sigma_w_arcsec=sigma_w)
    centres = offsets + (size - 1) / 2
    shapes = measure_stamps(stamps, pixel_scale=scale, sigma_w_arcsec=sigma_w, centres=centres)
    assert (shapes["flags"] == 0).all()
    cat = shapes.assign(psf_T_pix2=psf_cols["psf_T_pix2"], sigma_w_arcsec=sigma_w,
                        pixel_scale=scale, T_noise_factor=1.0,    # white noise
                        snr_w=fixed_weight_snr(shapes, noise**2, sigma_w / scale))
    z = size_excess_sigma(cat)
    assert 70 < np.median(cat["snr_w"]) < 130
    assert abs(z.mean()) < 4 / np.sqrt(n)
    assert abs(z.std() - 1) < 4 / np.sqrt(2 * n)
    # The flag: a 3-sigma cut without floor keeps (calls galaxies) ~0.13% of the stars.
    kept = ~point_source(cat, n_sigma=3.0, floor=0.0)
    assert kept.mean() < 0.0013 + 4 * np.sqrt(0.0013 / n)
    galaxy = galsim.Convolve(psf, galsim.Gaussian(fwhm=0.7)).withFlux(flux).drawImage(
        nx=size, ny=size, scale=scale).array + rng.normal(0.0, noise, (size, size))
    g = measure_stamps(galaxy[None], pixel_scale=scale, sigma_w_arcsec=sigma_w)
    g = g.assign(psf_T_pix2=psf_cols["psf_T_pix2"], sigma_w_arcsec=sigma_w, pixel_scale=scale,
                 T_noise_factor=1.0, snr_w=fixed_weight_snr(g, noise**2, sigma_w / scale))
    assert not point_source(g)[0] and size_excess_sigma(g)[0] > 5


def test_t_ratio_error_needs_its_columns_and_is_undefined_without_signal():
    from bsm_ml.catalog import point_source, t_ratio_err

    cat = pd.DataFrame({"T_pix2": [3.0, 3.0], "psf_T_pix2": [3.0, 3.0], "snr_w": [10.0, 0.0],
                        "sigma_w_arcsec": 0.6, "pixel_scale": 0.2, "T_noise_factor": 1.0})
    err = t_ratio_err(cat)
    # s^2 = 9: sqrt(2 81 - 2 3 9 + 9) / (10 3), by hand.
    assert err[0] == pytest.approx(np.sqrt(117.0) / 30.0, rel=1e-12) and np.isnan(err[1])
    assert point_source(cat).tolist() == [True, False]
    for column in ("snr_w", "T_noise_factor"):
        with pytest.raises(CatalogueError, match=f"cat.parquet.*{column}"):
            t_ratio_err(cat.drop(columns=column), "cat.parquet")
    # The cell's correlation factor of the size's noise scales the variance: F = 1.44.
    assert t_ratio_err(cat.assign(T_noise_factor=1.44))[0] == pytest.approx(
        1.2 * np.sqrt(117.0) / 30.0, rel=1e-12)


def test_size_excess_of_a_point_source_in_metacalibration_noise_is_unit_normal():
    """Stars through the ground set-up's MetaCalibration (Moffat beta = 2, FWHM 0.7", 0.2"
    pixels, sigma_w = 0.6"), the noshear image with its rotated noise-fix image, measured
    against the reconvolution PSF: with the cell's ``T_noise_factor`` (docs/method.md 5.8)
    (T_ratio - 1) / sigma(T_ratio) has standard deviation 1 within 4 of its error
    (1/sqrt(2N)); the white-noise error (factor 1) is too small by sqrt(F) ~ 1.14."""
    import galsim

    from bsm_ml.catalog import size_excess_sigma
    from bsm_ml.measure import measure_psf, measure_stamps
    from bsm_ml.metadetect.metacal import MetacalOperator
    from bsm_ml.metadetect.pipeline import fixed_weight_snr, size_noise_factor

    scale, sigma_w, sp, nper, n_images = 0.2, 0.6, 40, 6, 50
    optics = galsim.Moffat(beta=2.0, fwhm=0.7).shear(g1=0.03)
    eff = galsim.Convolve(optics, galsim.Pixel(scale)).drawImage(
        nx=41, ny=41, scale=scale, method="no_pixel").array
    op = MetacalOperator(eff / eff.sum(), scale, scale, pad=8)
    t_psf = measure_psf(op.psf_meta_image, psf_pixel_scale=scale, image_pixel_scale=scale,
                        sigma_w_arcsec=sigma_w)["psf_T_pix2"]
    factor = size_noise_factor(op, sigma_w / scale, t_psf)
    rng = np.random.default_rng(21)
    offsets = rng.uniform(-0.5, 0.5, (nper * nper, 2))
    clean = np.zeros((sp * nper, sp * nper))
    for k, (ox, oy) in enumerate(offsets):      # snr_w ~ 60 in the post-fix noise
        i, j = divmod(k, nper)
        clean[sp * i:sp * (i + 1), sp * j:sp * (j + 1)] = optics.withFlux(700.0).drawImage(
            nx=sp, ny=sp, scale=scale, offset=(ox, oy)).array
    star = op.apply(clean, "noshear")
    stamps, pixel_var = [], []
    for _ in range(n_images):
        science, fix = rng.normal(0.0, 1.0, (2,) + clean.shape)
        noise = op.apply(science, "noshear") + np.rot90(op.apply(np.rot90(fix), "noshear"), -1)
        pixel_var.append(np.var(noise))
        stamps.append((star + noise).reshape(nper, sp, nper, sp).transpose(0, 2, 1, 3)
                      .reshape(-1, sp, sp))
    centres = np.tile(offsets + sp // 2, (n_images, 1))
    shapes = measure_stamps(np.concatenate(stamps), pixel_scale=scale, sigma_w_arcsec=sigma_w,
                            centres=centres)
    assert (shapes["flags"] == 0).all()
    cat = shapes.assign(psf_T_pix2=t_psf, sigma_w_arcsec=sigma_w, pixel_scale=scale,
                        snr_w=fixed_weight_snr(shapes, np.mean(pixel_var), sigma_w / scale),
                        T_noise_factor=factor)
    n = len(cat)
    z = size_excess_sigma(cat)
    assert 40 < np.median(cat["snr_w"]) < 90
    assert abs(z.std() - 1) < 4 / np.sqrt(2 * n), z.std()      # measured 1.005 (n = 1800)
    white = size_excess_sigma(cat.assign(T_noise_factor=1.0))
    assert white.std() - 1 > 6 / np.sqrt(2 * n), white.std()   # measured 1.154 (F = 1.317)
