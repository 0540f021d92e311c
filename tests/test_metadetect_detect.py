"""sep detection, photometry and stamps (docs/method.md section 5)."""

import importlib

import galsim
import numpy as np
import pytest

from bsm_ml.catalog import FLAGS
from bsm_ml.metadetect.detection import (
    DETECT_COLUMNS,
    cut_stamps,
    detect,
    detect_arrays,
    stamp_size,
)

# The module itself (for its module-level names).
detect_mod = importlib.import_module("bsm_ml.metadetect.detection")

SIGMA = 0.5
GALS = [(50.3, 60.7, 400.0), (150.2, 40.1, 300.0), (100.0, 150.4, 600.0)]


def _scene(rng, gals=GALS, shape=(200, 200)):
    ny, nx = shape
    image = rng.normal(0, SIGMA, size=shape)
    for x, y, flux in gals:
        image += galsim.Gaussian(sigma=1.5, flux=flux).drawImage(
            nx=nx, ny=ny, scale=1.0, offset=(x - (nx - 1) / 2, y - (ny - 1) / 2),
            method="no_pixel").array
    return image


def _match(table, x, y):
    d = np.hypot(table["x"] - x, table["y"] - y)
    return table.iloc[int(np.argmin(d))], float(d.min())


def test_gaussian_galaxies_found_with_right_positions_and_fluxes():
    rng = np.random.default_rng(5)
    table = detect(_scene(rng), SIGMA, pixel_scale=0.1, zero_point=30.0)
    assert list(table.columns) == list(DETECT_COLUMNS)
    for x, y, flux in GALS:
        row, dist = _match(table, x, y)
        assert dist < 0.2                                   # S/N ~ 100: centroid to ~0.05 px
        # Kron flux captures ~>94% of a Gaussian's light at 2.5 Kron radii.
        assert abs(row.flux - 0.96 * flux) < 0.03 * flux + 4 * row.flux_err
        assert row["flags"] == 0
        assert row.snr == pytest.approx(row.flux / row.flux_err)
        assert row.mag == pytest.approx(30.0 - 2.5 * np.log10(row.flux))
        # Gaussian sigma 1.5 px: r_half = 1.1774 sigma = 1.77 px = 0.177".
        assert row.r_half_arcsec == pytest.approx(0.1766, rel=0.1)


def test_flux_error_matches_the_scatter():
    # flux_err (from the noise map) against the scatter of fluxes over noise realisations.
    fluxes, errs = [], []
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        t = detect(_scene(rng, gals=[(100.0, 100.0, 100.0)], shape=(120, 200)), SIGMA,
                   pixel_scale=0.1, zero_point=30.0)
        row, _ = _match(t, 100.0, 100.0)
        fluxes.append(row.flux)
        errs.append(row.flux_err)
    # 8 realisations: the sample std is known to ~25%; allow a factor 2.
    assert 0.5 < np.std(fluxes, ddof=1) / np.mean(errs) < 2.0


def test_noise_map_sets_threshold():
    rng = np.random.default_rng(6)
    image = _scene(rng)
    low = detect(image, SIGMA, pixel_scale=0.1, zero_point=30.0)
    high = detect(image, 100 * SIGMA, pixel_scale=0.1, zero_point=30.0)
    assert len(high) < len(low)
    noise_map = np.full(image.shape, SIGMA)
    same = detect(image, noise_map, pixel_scale=0.1, zero_point=30.0)
    assert len(same) == len(low)


def test_edge_and_degenerate_objects_are_flagged_not_fatal(monkeypatch):
    rng = np.random.default_rng(7)
    image = _scene(rng, gals=GALS + [(0.2, 100.0, 500.0)])   # a galaxy on the very edge
    table = detect(image, SIGMA, pixel_scale=0.1, zero_point=30.0)
    row, dist = _match(table, 0.5, 100.0)
    assert dist < 2 and int(row["flags"]) & FLAGS["IMAGE_EDGE"]
    # sep rejecting the vectorised photometry (e.g. 'invalid aperture parameters'): the
    # per-object fallback keeps the good objects and flags the bad one.
    real = detect_mod._photometry

    def fragile(data, err, mask, x, y, *args):
        if np.any(np.abs(x - 150.2) < 1):
            raise ValueError("invalid aperture parameters")
        return real(data, err, mask, x, y, *args)

    monkeypatch.setattr(detect_mod, "_photometry", fragile)
    table = detect(_scene(rng), SIGMA, pixel_scale=0.1, zero_point=30.0)
    bad, _ = _match(table, 150.2, 40.1)
    good, _ = _match(table, 50.3, 60.7)
    assert int(bad["flags"]) & FLAGS["SEP_PHOTOMETRY"] and np.isnan(bad.flux)
    assert good["flags"] == 0 and np.isfinite(good.flux)


def test_deblended_duplicates_are_flagged():
    x = np.array([10.0, 10.3, 50.0])
    y = np.array([10.0, 10.2, 50.0])
    flux = np.array([5.0, 9.0, 1.0])
    assert list(detect_mod._duplicates(x, y, flux, 1.0)) == [True, False, False]


def test_empty_image_gives_empty_table_with_all_columns():
    table = detect(np.zeros((64, 64)), 1.0, pixel_scale=0.1, zero_point=30.0)
    assert len(table) == 0 and list(table.columns) == list(DETECT_COLUMNS)
    assert dict(table.dtypes.astype(str)) == DETECT_COLUMNS
    arrays = detect_arrays(np.zeros((64, 64)), 1.0, pixel_scale=0.1, zero_point=30.0)
    assert {c: str(v.dtype) for c, v in arrays.items()} == DETECT_COLUMNS
    assert all(v.shape == (0,) for v in arrays.values())


def test_bad_noise_is_an_error():
    with pytest.raises(ValueError, match="noise"):
        detect(np.zeros((16, 16)), 0.0, pixel_scale=0.1, zero_point=30.0)
    with pytest.raises(ValueError, match="shape"):
        detect(np.zeros((16, 16)), np.ones((8, 8)), pixel_scale=0.1, zero_point=30.0)


def test_stamps_round_trip_positions_and_mask_edges():
    rng = np.random.default_rng(8)
    image = rng.normal(size=(40, 50))
    mask = np.zeros(image.shape, bool)
    mask[20, 30] = True
    pos = np.array([[10.2, 5.7], [30.0, 20.0], [0.4, 39.4], [49.0, 0.0]])
    size = stamp_size(0.2, 0.1)                    # 5 sigma_w of 2 px -> 21 px
    assert size == 21
    stamps, masks, origins = cut_stamps(image, pos, size, mask=mask)
    assert stamps.shape == masks.shape == (4, size, size) and origins.shape == (4, 2)
    c = size // 2
    for k, (x, y) in enumerate(pos):
        ix, iy = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
        assert tuple(origins[k] + c) == (ix, iy)              # central pixel = nearest pixel
        assert stamps[k, c, c] == image[iy, ix]
        ys, xs = np.nonzero(~masks[k])
        assert np.array_equal(stamps[k][ys, xs], image[ys + origins[k, 1], xs + origins[k, 0]])
    assert masks[1, c, c]                                      # the masked pixel
    assert masks[2, -1, :].all() and masks[2, :, 0].any()      # beyond the edges


def test_stamps_from_an_image_stack_equal_stamps_from_each_image():
    rng = np.random.default_rng(9)
    images = rng.normal(size=(3, 40, 50))
    mask = rng.random((40, 50)) < 0.05
    pos = np.array([[10.2, 5.7], [30.0, 20.0], [0.4, 39.4], [49.0, 0.0], [25.5, 12.5]])
    index = np.array([2, 0, 1, 2, 0])
    stamps, masks, origins = cut_stamps(images, pos, 21, mask=mask, image_index=index)
    for k in range(len(pos)):
        one = cut_stamps(images[index[k]], pos[k:k + 1], 21, mask=mask)
        assert np.array_equal(stamps[k], one[0][0]) and np.array_equal(masks[k], one[1][0])
        assert np.array_equal(origins[k], one[2][0])
    with pytest.raises(ValueError, match="image_index"):
        cut_stamps(images[0], pos, 21, image_index=index)


def test_duplicate_pairs_equal_a_kd_tree_search():
    """The all-pairs search of small tables and the k-d tree of large ones find the same
    pairs as scipy's query_pairs."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(10)
    for n in (2, 30, 300):
        x, y = rng.uniform(0, np.sqrt(n) * 2, (2, n))
        flux = rng.uniform(0, 1, n)
        expected = np.zeros(n, bool)
        pairs = cKDTree(np.column_stack([x, y])).query_pairs(1.0, output_type="ndarray")
        if len(pairs):
            i, j = pairs[:, 0], pairs[:, 1]
            expected[np.where(flux[i] >= flux[j], j, i)] = True
        assert np.array_equal(detect_mod._duplicates(x, y, flux, 1.0), expected)
        assert n < 30 or expected.any()
