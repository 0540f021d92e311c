"""MetaDetection on whole exposures: the ring test, cells, empty and masked images."""

import galsim
import numpy as np
import pytest

from bsm_ml.catalog import COLUMNS, FLAGS, MCAL_TYPES, TRUTH_COLUMNS
from bsm_ml.exposure import Exposure
from bsm_ml.measure import measure_stamps
from bsm_ml.metadetect.metacal import metacalibrate
from bsm_ml.metadetect.pipeline import MetadetectConfig, cell_layout, cells, run

SCALE = 0.1


def _psf_image(psf, n=125, oversampling=5):
    p = galsim.Convolve(psf, galsim.Pixel(SCALE)).drawImage(
        nx=n, ny=n, scale=SCALE / oversampling, method="no_pixel").array
    return p / p.sum()


def _draw(objects, shape, psf):
    """Sum of PSF-convolved objects [(gsobject, x, y)] on an image of ``shape``."""
    img = galsim.ImageD(shape[1], shape[0], scale=SCALE)
    for obj, x, y in objects:
        stamp = galsim.Convolve(obj, psf).drawImage(
            nx=64, ny=64, scale=SCALE, center=galsim.PositionD(x + 1, y + 1))
        b = stamp.bounds & img.bounds
        img[b] += stamp[b]
    return img.array


def test_noise_free_ring_test_m_below_1e3():
    """Exponential galaxy, round Gaussian PSF, four orientations, g = 0.02 (noise-free ring test)."""
    psf = galsim.Gaussian(fwhm=0.2)
    g_true = 0.02
    gammas = []
    for angle in (0, 45, 90, 135):
        gal = (galsim.Exponential(half_light_radius=0.3).shear(e=0.3, beta=angle * galsim.degrees)
               .shear(g1=g_true))
        n = 64
        img = _draw([(gal, (n - 1) / 2, (n - 1) / 2)], (n, n), psf)
        exp = Exposure(image=img, psf_image=_psf_image(psf), psf_pixel_scale=SCALE / 5,
                       pixel_scale=SCALE, zero_point=30.0, variance=1e-12)
        mc = metacalibrate(exp, fixnoise=False)
        stamps = np.stack([mc.images[t] for t in MCAL_TYPES])
        shapes = measure_stamps(stamps, pixel_scale=SCALE, sigma_w_arcsec=0.2)
        chi = dict(zip(MCAL_TYPES, shapes[["chi1", "chi2"]].to_numpy()))
        r11 = (chi["1p"][0] - chi["1m"][0]) / 0.02
        gammas.append((chi["noshear"][0], r11))
    e = np.array(gammas)
    m = e[:, 0].mean() / e[:, 1].mean() / g_true - 1
    print(f"ring test m = {m:.2e}")
    assert abs(m) < 1e-3, m


def _field(rng, n=300, n_gal=30, positions=None):
    psf = galsim.Airy(lam_over_diam=800e-9 * 206265 / 1.2, obscuration=0.3).shear(g1=0.05)
    if positions is None:
        positions = rng.uniform(25, n - 25, size=(n_gal, 2))
    objects = [(galsim.Exponential(half_light_radius=0.25, flux=3000), x, y) for x, y in positions]
    img = _draw(objects, (n, n), psf)
    return img, _psf_image(psf)


def test_detection_on_cell_boundary_is_kept_exactly_once():
    rng = np.random.default_rng(4)
    # Galaxies straddling the core boundaries at 100 and 200 pixels (cell_size 100).
    positions = np.array([[100.0, 50.0], [50.0, 199.7], [200.2, 200.4], [150.0, 150.0]])
    img, psf = _field(rng, positions=positions)
    img += rng.normal(0, 1.0, img.shape)
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=1.0, meta={"exposure_id": "b", "sigma_w_arcsec": 0.2})
    for cells_mode in ("tiles", "objects"):
        cat = run(exp, config={"cells": cells_mode, "cell_size": 100, "cell_buffer": 40},
                  rng=np.random.default_rng(1))
        _assert_each_found_once(cat, positions)


def test_close_pair_each_kept_once_in_object_cells():
    """Two galaxies 1.2" apart: each is the seed of its own cell and kept once per type."""
    rng = np.random.default_rng(8)
    positions = np.array([[90.0, 100.0], [102.0, 100.0], [150.0, 40.0]])
    img, psf = _field(rng, n=200, positions=positions)
    img += rng.normal(0, 1.0, img.shape)
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=1.0, meta={"exposure_id": "pair", "sigma_w_arcsec": 0.2})
    _assert_each_found_once(run(exp, rng=np.random.default_rng(1)), positions)


def test_object_cell_ownership_is_the_nearest_seed_of_all():
    """Each object cell tests ownership against the seeds near it only; for points anywhere
    in its cell (and a pixel beyond) that gives the nearest seed of the whole exposure, also
    for cells shifted inwards at the edges."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(12)
    positions = rng.uniform(2, 248, size=(40, 2))
    img, psf = _field(rng, n=250, positions=positions)
    img += rng.normal(0, 1.0, img.shape)
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=1.0, meta={"exposure_id": "dense", "sigma_w_arcsec": 0.2})
    layout = cell_layout(exp, MetadetectConfig(), 0.2)
    seeds = np.array([cell.owns.args[0][cell.owns.args[1]] for cell in layout])
    assert len(seeds) > 20
    tree = cKDTree(seeds)
    for i, cell in enumerate(layout):
        y0, y1, x0, x1 = cell.extent
        ux, uy = rng.uniform(x0 - 1.5, x1 + 0.5, 400), rng.uniform(y0 - 1.5, y1 + 0.5, 400)
        np.testing.assert_array_equal(cell.owns(ux, uy), tree.query(np.column_stack([ux, uy]))[1] == i)


def _assert_each_found_once(cat, positions):
    for t in MCAL_TYPES:
        sub = cat[(cat.mcal_type == t) & (cat.snr > 20)]
        d = np.hypot(sub.x.to_numpy()[:, None] - positions[:, 0],
                     sub.y.to_numpy()[:, None] - positions[:, 1])
        counts = (d < 3).sum(axis=0)
        np.testing.assert_array_equal(counts, 1, err_msg=t)


def test_cells_tile_the_image():
    cover = np.zeros((250, 310), int)
    for (y0, y1, x0, x1), (ey0, ey1, ex0, ex1) in cells(cover.shape, 100, 20):
        cover[y0:y1, x0:x1] += 1
        assert ey0 <= y0 and ey1 >= y1 and ex0 <= x0 and ex1 >= x1
    assert (cover == 1).all()


def test_empty_image_gives_empty_catalogue_with_full_schema():
    rng = np.random.default_rng(0)
    img = rng.normal(0, 1e-3, (120, 120)) * 0
    psf = _psf_image(galsim.Gaussian(fwhm=0.2))
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=1.0, meta={"exposure_id": "empty", "sigma_w_arcsec": 0.2})
    cat = run(exp, rng=np.random.default_rng(1), config={"fixnoise": False})
    assert len(cat) == 0
    assert set(COLUMNS) | set(TRUTH_COLUMNS) <= set(cat.columns)


def test_psf_stamp_too_small_for_the_weight_is_named_before_any_cell():
    """A 25-pixel PSF stamp at 0.05" reaches 0.6" from its centre, 4 sigma_w for sigma_w =
    0.15"; a wider weight is refused naming the PSF and the largest sigma_w that fits, instead
    of failing later inside the PSF measurement."""
    from bsm_ml.exposure import ExposureError
    from bsm_ml.psfmodel import ConstantPSF

    psf = _psf_image(galsim.Gaussian(fwhm=0.2), n=25, oversampling=2)
    exp = Exposure(image=np.zeros((120, 120)), psf_image=psf, psf_pixel_scale=SCALE / 2,
                   pixel_scale=SCALE, zero_point=30.0, variance=1.0,
                   psf_model=ConstantPSF(psf, SCALE / 2, source="small.psf"),
                   meta={"exposure_id": "small"})
    with pytest.raises(ExposureError, match=r"small: the PSF stamp of small.psf \(25 x 25 pixels "
                       r"of 0.05 arcsec\) is too small .* sigma_w <= 0.15 arcsec"):
        run(exp, config={"sigma_w_arcsec": 0.2, "fixnoise": False})
    # The largest width it names passes the check (an empty image: no rows).
    assert len(run(exp, config={"sigma_w_arcsec": 0.15, "fixnoise": False})) == 0


def test_masked_nan_pixels_flag_nearby_objects_and_keep_others():
    rng = np.random.default_rng(5)
    positions = np.array([[60.0, 60.0], [150.0, 150.0]])
    img, psf = _field(rng, n=200, positions=positions)
    img += rng.normal(0, 1.0, img.shape)
    mask = np.zeros(img.shape, int)
    img[58:62, 63:66] = np.nan
    mask[58:62, 63:66] = 1
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=1.0, mask=mask, meta={"exposure_id": "m", "sigma_w_arcsec": 0.2})
    cat = run(exp, rng=np.random.default_rng(1))
    ns = cat[cat.mcal_type == "noshear"]
    near = np.hypot(ns.x - 60, ns.y - 60) < 3
    far = np.hypot(ns.x - 150, ns.y - 150) < 3
    assert near.sum() <= 1 and (ns["flags"][near] != 0).all()
    assert far.sum() == 1 and (ns["flags"][far] == 0).all()
    assert np.isfinite(ns.chi1[far]).all()


def test_scalar_and_model_boost_agree_and_correction_is_applied():
    rng = np.random.default_rng(6)
    img, psf = _field(rng, n=200, n_gal=8)
    img += rng.normal(0, 1.0, img.shape)
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=1.0, meta={"exposure_id": "k", "sigma_w_arcsec": 0.2})

    class Constant:
        def predict(self, cat):
            return np.full(len(cat), 0.7)

    a = run(exp, boost=0.7, rng=np.random.default_rng(1))
    b = run(exp, boost=Constant(), rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a.chi_corr1.to_numpy(), b.chi_corr1.to_numpy())
    good = a["flags"] == 0
    expected = a.chi1[good] - 0.7 * a.psm11[good] * a.p1[good]
    np.testing.assert_allclose(a.chi_corr1[good], expected, rtol=1e-12)
    assert (a.p1 > 0).all()  # PSF sheared by +g1


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="unknown key"):
        MetadetectConfig.from_dict({"cel_size": 3})


def test_public_entry_point_is_the_function():
    import bsm_ml.metadetect as md
    assert callable(md.run) and md.run is run


def test_fixed_weight_snr_uses_the_variance_at_the_galaxy():
    """With a variance map, snr_w is S[W I] over the post-fix noise at the galaxy's own pixel
    (pair-averaged over the sheared types)
    (docs/method.md 11): the left and right halves differ in variance by 4x, and each galaxy
    sits closer to the step than its stamp half-width plus cell buffer."""
    from bsm_ml.metadetect.pipeline import metacal_operator
    rng = np.random.default_rng(12)
    positions = np.array([[138.0, 100.0], [162.0, 100.0]])  # 1.2" either side of the step
    img, psf = _field(rng, n=300, positions=positions)
    variance = np.where(np.arange(300)[None, :] < 150, 1.0, 4.0) * np.ones((300, 1))
    img += rng.normal(0, 1.0, img.shape) * np.sqrt(variance)
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=variance, meta={"exposure_id": "v", "sigma_w_arcsec": 0.2})
    cat = run(exp, rng=np.random.default_rng(1))
    op = metacal_operator(exp, MetadetectConfig())
    s_pix = 0.2 / SCALE
    for (x, y), var in zip(positions, (1.0, 4.0)):
        rows = cat[np.hypot(cat.x - x, cat.y - y) < 3]
        assert len(rows) == 5
        for _, r in rows.iterrows():
            # The pair mean (run.measurement_variance): the PSF is anisotropic, so 1p and 1m
            # differ in noise by ~0.9% and a per-type variance fails this at rtol 1e-10.
            pair = {"1p": ("1p", "1m"), "1m": ("1p", "1m"), "2p": ("2p", "2m"),
                    "2m": ("2p", "2m")}.get(r.mcal_type, (r.mcal_type,))
            post_fix = 2 * np.mean([op.noise_gain(t) for t in pair]) * var
            sum_wi = r.flux_w * (1 - r.T_pix2 / (2 * s_pix**2))
            np.testing.assert_allclose(r.snr_w, sum_wi / (np.sqrt(post_fix * np.pi) * s_pix),
                                       rtol=1e-10)


def test_stamps_leave_room_for_the_allowed_centroid_shift():
    """A start 2.4 pixels from the light centroid (sep's position of a blend can be that far
    off) gives the same shape as a centred start and no STAMP_EDGE: the stamp keeps 5 s
    around every centroid the measurement accepts (the 21-pixel stamp of 5 s around the start
    flagged it)."""
    from bsm_ml.catalog import FLAGS
    from bsm_ml.metadetect.detection import cut_stamps
    from bsm_ml.metadetect.pipeline import _stamp_pixels
    gal = galsim.Exponential(half_light_radius=0.3).shear(e1=0.2, e2=-0.1)
    image = _draw([(gal, 40.3, 39.6)], (80, 80), galsim.Gaussian(fwhm=0.2))
    size = _stamp_pixels(MetadetectConfig(), 0.2, SCALE)
    assert size == 27
    starts = np.array([[40.3, 39.6], [42.7, 39.6]])
    shapes = {}
    for n in (size, 21):
        stamps, _, origins = cut_stamps(image, starts, n)
        shapes[n] = measure_stamps(stamps, pixel_scale=SCALE, sigma_w_arcsec=0.2,
                                   centres=starts - origins)
    ok = shapes[size]
    assert (ok["flags"] == 0).all()
    # Both centroids converge to within the 0.01-pixel tolerance: chi agrees to ~1e-5.
    assert ok["chi1"][1] == pytest.approx(ok["chi1"][0], abs=1e-5)
    assert ok["chi2"][1] == pytest.approx(ok["chi2"][0], abs=1e-5)
    assert shapes[21]["flags"][1] & FLAGS["STAMP_EDGE"]


def test_quality_flags_mark_unusable_rows_and_keep_one_of_a_duplicate():
    import pandas as pd

    from bsm_ml.catalog import FLAGS
    from bsm_ml.metadetect.pipeline import quality_flags

    cat = pd.DataFrame({
        "mcal_type": ["noshear"] * 5 + ["1p"] * 2,
        "x": [10.0, 10.3, 50.0, 80.0, 120.0, 10.0, 10.3],
        "y": [10.0, 10.0, 50.0, 80.0, 120.0, 10.0, 10.0],
        "flux_w": [5.0, 9.0, 3.0, 3.0, 3.0, 9.0, 5.0],
        "snr": [20.0, 30.0, -1.0, 15.0, 15.0, 20.0, 20.0],
        "snr_w": [20.0, 30.0, 12.0, 15.0, np.nan, 20.0, 20.0],
        "r_half_arcsec": [0.3, 0.3, 0.3, 0.0, 0.3, 0.3, 0.3],
    })
    flags = quality_flags(cat, duplicate_dist_pix=1.0)
    dup, snr, rh = (FLAGS[k] for k in ("DUPLICATE_CENTROID", "NONPOSITIVE_SNR",
                                       "NONPOSITIVE_RHALF"))
    # The fainter of the pair at (10, 10) in each type; 1p's pair is not noshear's.
    assert flags.tolist() == [dup, 0, snr, rh, snr, 0, dup]


def test_unflagged_rows_of_a_run_are_usable():
    rng = np.random.default_rng(6)
    img, psf = _field(rng, n=200, n_gal=8)
    img += rng.normal(0, 1.0, img.shape)
    exp = Exposure(image=img, psf_image=psf, psf_pixel_scale=SCALE / 5, pixel_scale=SCALE,
                   zero_point=30.0, variance=1.0, meta={"exposure_id": "q", "sigma_w_arcsec": 0.2})
    cat = run(exp, rng=np.random.default_rng(1))
    good = cat[cat["flags"] == 0]
    assert len(good) and (good.snr > 0).all() and (good.r_half_arcsec > 0).all()
    # The size's noise factor of the exposure's one operator on every row (docs/method.md 5.8).
    from bsm_ml.metadetect.pipeline import metacal_operator, size_noise_factor
    want = size_noise_factor(metacal_operator(exp, MetadetectConfig()), 0.2 / SCALE,
                             cat.psf_T_pix2.iloc[0])
    np.testing.assert_array_equal(cat.T_noise_factor, want)
    for _, t in good.groupby("mcal_type"):
        d = np.hypot(t.x.to_numpy()[:, None] - t.x.to_numpy(), t.y.to_numpy()[:, None]
                     - t.y.to_numpy())
        assert (d + np.eye(len(t)) * 1e9 > 1.0).all()


# -- a PSF varying with position (docs/method.md 12) ----------------------------------------

VSCALE = 0.2          # arcsec per pixel of the varying-PSF exposure
VN = 160              # its width, pixels


def _varying_gaussian_model(e1_span=0.12, box=None):
    """PSFEx model of a Gaussian PSF (FWHM 0.6") whose e1 runs linearly from -e1_span/2 at
    x = 0 to +e1_span/2 at x = VN - 1, effective PSF (pixel included) at the image scale."""
    from bsm_ml.psfmodel import PSFExModel, ValidityBox, fit_psfex_basis, psfex_hdu

    def psf_at(x, y):
        e1 = e1_span * (x / (VN - 1) - 0.5)
        return galsim.Convolve(galsim.Gaussian(fwhm=0.6).shear(g1=e1), galsim.Pixel(VSCALE)) \
            .drawImage(nx=25, ny=25, scale=VSCALE, method="no_pixel").array

    box = box or ValidityBox(0, VN - 1, 0, VN - 1)
    basis, zero, scale = fit_psfex_basis(psf_at, box, degree=3)
    model = PSFExModel(psfex_hdu(basis, poly_zero=zero, poly_scale=scale, psf_samp=1.0,
                                 degree=3), image_pixel_scale=VSCALE)
    return model, psf_at


def _varying_exposure(model, psf_at, positions, noise=0.3, seed=3):
    img = galsim.ImageD(VN, VN, scale=VSCALE)
    for x, y in positions:
        e1 = 0.12 * (x / (VN - 1) - 0.5)
        psf = galsim.Gaussian(fwhm=0.6).shear(g1=e1)
        gal = galsim.Exponential(half_light_radius=0.3, flux=2000.0)
        stamp = galsim.Convolve(gal, psf).drawImage(nx=48, ny=48, scale=VSCALE,
                                                    center=galsim.PositionD(x + 1, y + 1))
        b = stamp.bounds & img.bounds
        img[b] += stamp[b]
    rng = np.random.default_rng(seed)
    centre = model.image_at((VN - 1) / 2, (VN - 1) / 2)
    return Exposure(image=img.array + rng.normal(0, noise, (VN, VN)), psf_image=centre,
                    psf_pixel_scale=VSCALE, pixel_scale=VSCALE, zero_point=30.0, variance=noise**2,
                    meta={"exposure_id": "v", "sigma_w_arcsec": 0.4}, psf_model=model)


_V_POSITIONS = [(20.3, 30.1), (80.0, 80.4), (139.6, 50.2), (50.2, 130.7)]
_V_CONFIG = {"seed_snr_min": 30.0}    # cells for the galaxies only (one operator per cell)


def test_local_psf_columns_per_row_are_the_psf_at_the_row():
    """Each row's PSF columns are those of its position's PSF dilated by 1 + 2 step (measured
    here on GalSim's dilation of the model PSF), not the centre's."""
    from bsm_ml.measure import measure_psf

    model, psf_at = _varying_gaussian_model()
    exp = _varying_exposure(model, psf_at, _V_POSITIONS)
    cat = run(exp, config=_V_CONFIG, rng=np.random.default_rng(1))
    centre = run(exp, config={**_V_CONFIG, "psf_evaluation": "centre"},
                 rng=np.random.default_rng(1))
    truth = np.array(_V_POSITIONS)
    near = np.hypot(cat.x.to_numpy()[:, None] - truth[:, 0],
                    cat.y.to_numpy()[:, None] - truth[:, 1]).min(axis=1) < 2
    noshear = cat[(cat.mcal_type == "noshear") & near]
    assert len(noshear) == len(_V_POSITIONS)      # the galaxies (noise peaks aside)

    def expected(x, y):
        psf = galsim.InterpolatedImage(galsim.Image(model.image_at(x, y), scale=VSCALE),
                                       x_interpolant="lanczos15").dilate(1.02)
        img = psf.drawImage(nx=25, ny=25, scale=VSCALE, method="no_pixel").array
        return measure_psf(img, psf_pixel_scale=VSCALE, image_pixel_scale=VSCALE,
                           sigma_w_arcsec=0.4)

    for _, row in noshear.iterrows():
        want = expected(round(row.x), round(row.y))
        for key in ("psf_chi1", "psf_chi2", "p1", "psf_T_pix2"):
            assert row[key] == pytest.approx(want[key], abs=2e-6 * max(1, abs(want[key]))), key
    # The PSF chi1 follows x (about 2 x 0.12 x (x / VN - 1/2)); the centre-only run has one value.
    assert np.ptp(noshear.psf_chi1) > 0.1
    assert np.ptp(centre.psf_chi1) == 0
    inside = (cat.x >= 0) & (cat.x <= VN - 1) & (cat.y >= 0) & (cat.y <= VN - 1)
    np.testing.assert_array_equal(cat["flags"] & FLAGS["PSF_EXTRAPOLATED"] == 0, inside)


def test_rows_outside_the_psf_validity_are_flagged():
    from bsm_ml.psfmodel import ValidityBox

    model, psf_at = _varying_gaussian_model(box=ValidityBox(0, 100, 0, VN - 1))
    exp = _varying_exposure(model, psf_at, _V_POSITIONS)
    with pytest.warns(UserWarning, match="outside the model's validity box"):
        cat = run(exp, config=_V_CONFIG, rng=np.random.default_rng(1))
    flagged = (cat["flags"] & FLAGS["PSF_EXTRAPOLATED"]) != 0
    assert flagged.any()
    np.testing.assert_array_equal(flagged, (cat.x > 100) | (cat.y < 0) | (cat.y > VN - 1)
                                  | (cat.x < 0))


def test_psf_evaluation_is_validated():
    with pytest.raises(ValueError, match="psf_evaluation must be one of"):
        MetadetectConfig.from_dict({"psf_evaluation": "everywhere"})


def test_local_psf_operators_from_the_basis_equal_those_from_the_image():
    """A PSFEx cell's operator, whose PSF transforms are the basis images' transforms weighted
    by the cell's coefficients, gives the MetaCalibration images and noise gains of an
    operator built from the evaluated PSF image: to 1e-10 of the images' peak (the transform
    series' truncation; measured 3e-12 of the kernels' peak) and 1e-12 relative."""
    import bsm_ml.metadetect.pipeline as pipeline
    from bsm_ml.metadetect.metacal import MetacalOperator

    model, psf_at = _varying_gaussian_model()
    exp = _varying_exposure(model, psf_at, _V_POSITIONS)
    cfg = MetadetectConfig.from_dict(_V_CONFIG)
    image = np.random.default_rng(2).normal(size=(67, 67))
    pipeline._local_cell_psf.cache_clear()
    pipeline._basis_psf_transforms.cache_clear()
    for xy in [(20.3, 30.1), (139.6, 50.2)]:
        cell = pipeline.Cell(owns=None, extent=(0, 67, 0, 67), psf_xy=xy)
        basis_op = pipeline.cell_psf(exp, cfg, 0.2, cell).operator
        image_op = MetacalOperator(model.image_at(*xy), model.pixel_scale, exp.pixel_scale,
                                   pad=8, psf_transform="direct", gain_shape=(67, 67))
        got, want = basis_op.apply_all([image])[0], image_op.apply_all([image])[0]
        for t in MCAL_TYPES:
            peak = np.abs(want[t]).max()
            np.testing.assert_allclose(got[t], want[t], rtol=0, atol=1e-10 * peak, err_msg=t)
            assert abs(basis_op.noise_gain(t) / image_op.noise_gain(t) - 1) < 1e-12
    assert pipeline._basis_psf_transforms.cache_info().misses == 1     # the basis way, once
    pipeline._local_cell_psf.cache_clear()


def test_local_psf_operators_give_the_catalogue_of_table_built_operators(monkeypatch):
    """The cells' operators without a PSF k-table (and with the cell's noise gains) give the
    rows of operators built as the exposure's is: same detections and flags, polarisations to
    1e-6, centroids to 5e-4 pixel, S/N to 1e-3 relative (the images differ by the k-table's
    interpolation error, ~1e-6 of their peak; the noise gains, summed over the cell's FFT
    period, by up to 1.5e-3 for this well-sampled PSF: measured S/N 8e-5)."""
    import bsm_ml.metadetect.pipeline as pipeline

    model, psf_at = _varying_gaussian_model()
    exp = _varying_exposure(model, psf_at, _V_POSITIONS)
    pipeline._local_cell_psf.cache_clear()
    fast = run(exp, config=_V_CONFIG, rng=np.random.default_rng(1))

    class TableOperator(pipeline.MetacalOperator):
        def __init__(self, *args, psf_transform="table", gain_shape=None, **kwargs):
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(pipeline, "MetacalOperator", TableOperator)
    pipeline._local_cell_psf.cache_clear()
    table = run(exp, config=_V_CONFIG, rng=np.random.default_rng(1))
    pipeline._local_cell_psf.cache_clear()
    assert len(fast) == len(table) > 0
    np.testing.assert_array_equal(fast.mcal_type, table.mcal_type)
    np.testing.assert_array_equal(np.asarray(fast.flags), np.asarray(table.flags))
    for key in ("x", "y"):                 # sep's centroids (pixels); measured 4e-5
        np.testing.assert_allclose(fast[key], table[key], rtol=0, atol=5e-4, err_msg=key)
    for key in ("chi1", "chi2", "chi_corr1", "chi_corr2", "psm11", "p1", "psf_chi1"):
        np.testing.assert_allclose(fast[key], table[key], rtol=0, atol=1e-6, err_msg=key)
    np.testing.assert_allclose(fast.snr_w, table.snr_w, rtol=1e-3)
    # The size's noise factor from the cell-shaped kernels and from the default shape.
    np.testing.assert_allclose(fast.T_noise_factor, table.T_noise_factor, rtol=1e-3)


def test_a_higher_seed_threshold_leaves_the_rows_of_the_remaining_cells_unchanged():
    """Raising seed_snr_min only removes the cells of faint seeds: the cells that remain see
    the same pixels, noise-fix field and operator, so the rows of the galaxies that keep their
    cells (here every galaxy far above both thresholds) are identical to the last bit, while the
    faint galaxies lose their cells (fewer cells, other rows among the faint ones)."""
    rng = np.random.default_rng(21)
    n = 300
    bright = rng.uniform(30, n - 30, size=(12, 2))
    faint = rng.uniform(30, n - 30, size=(25, 2))
    psf = galsim.Airy(lam_over_diam=800e-9 * 206265 / 1.2, obscuration=0.3).shear(g1=0.05)
    objects = ([(galsim.Exponential(half_light_radius=0.25, flux=3000), x, y) for x, y in bright]
               + [(galsim.Exponential(half_light_radius=0.25, flux=f), x, y)
                  for (x, y), f in zip(faint, rng.uniform(40, 120, len(faint)))])
    img = _draw(objects, (n, n), psf) + rng.normal(0, 1.0, (n, n))
    exp = Exposure(image=img, psf_image=_psf_image(psf), psf_pixel_scale=SCALE / 5,
                   pixel_scale=SCALE, zero_point=30.0, variance=1.0,
                   meta={"exposure_id": "seeds", "sigma_w_arcsec": 0.2})
    low, high = MetadetectConfig(seed_snr_min=5.0), MetadetectConfig(seed_snr_min=10.0)
    n_low, n_high = len(cell_layout(exp, low, 0.2)), len(cell_layout(exp, high, 0.2))
    assert 12 <= n_high < n_low - 5, (n_low, n_high)
    cats = [run(exp, config=cfg, rng=np.random.default_rng(1)) for cfg in (low, high)]
    d = np.hypot(*(cats[0][c].to_numpy()[:, None] - p for c, p in (("x", bright[:, 0]),
                                                                    ("y", bright[:, 1]))))
    rows = d.min(axis=1) < 2.0
    assert rows.sum() >= 5 * 11, rows.sum()     # (nearly) every bright galaxy in every type
    key = ["mcal_type", "x", "y"]
    merged = cats[0][rows].merge(cats[1], on=key, how="left", suffixes=("", "_high"),
                                 indicator=True)
    assert (merged["_merge"] == "both").all()
    for c in ("chi1", "chi2", "chi_corr1", "chi_corr2", "flux_w", "snr_w", "flags", "snr",
              "r_half_arcsec", "T_pix2", "psm11", "p1"):
        np.testing.assert_array_equal(merged[f"{c}_high"].to_numpy(), merged[c].to_numpy(),
                                      err_msg=c)
