"""Masked pixels: noise-consistent interpolation before MetaCalibration and the
MASKED_NEIGHBOUR / CHI_OUT_OF_RANGE flags (metadetect/masks.py, docs/method.md 12)."""

import galsim
import numpy as np

from bsm_ml.catalog import FLAGS
from bsm_ml.exposure import Exposure
from bsm_ml.metadetect.masks import (
    fill_masked,
    interpolate_masked,
    mask_flag_radius,
    masked_neighbour,
)
from bsm_ml.metadetect.pipeline import run

SCALE = 0.1
PSF = galsim.Gaussian(fwhm=0.2)


def _psf_image(n=125, oversampling=5):
    p = galsim.Convolve(PSF, galsim.Pixel(SCALE)).drawImage(
        nx=n, ny=n, scale=SCALE / oversampling, method="no_pixel").array
    return p / p.sum()


def _galaxies(shape, positions, flux=3000.0):
    img = galsim.ImageD(shape[1], shape[0], scale=SCALE)
    for x, y in positions:
        gal = galsim.Exponential(half_light_radius=0.25, flux=flux).shear(g1=0.2, g2=-0.1)
        stamp = galsim.Convolve(gal, PSF).drawImage(nx=64, ny=64, scale=SCALE,
                                                    center=galsim.PositionD(x + 1, y + 1))
        b = stamp.bounds & img.bounds
        img[b] += stamp[b]
    return img.array


def test_interpolation_is_exact_for_a_plane_across_a_bad_column():
    y, x = np.mgrid[0:60, 0:60].astype(float)
    plane = 3.0 + 0.2 * x - 0.1 * y
    bad = np.zeros(plane.shape, bool)
    bad[:, 30] = True
    out = interpolate_masked(np.where(bad, 1e6, plane), bad, sigma_pix=1.5)
    # Rows away from the image edge: the symmetric Gaussian weights reproduce a plane.
    np.testing.assert_allclose(out[10:50, 30], plane[10:50, 30], atol=1e-9)
    np.testing.assert_array_equal(out[~bad], plane[~bad])


def test_filled_pixels_carry_the_noise_of_good_ones():
    rng = np.random.default_rng(1)
    sigma = 2.0
    image = rng.normal(0, sigma, (120, 120))
    bad = np.zeros(image.shape, bool)
    bad[30:90, 30:90] = True
    filled, var = fill_masked(np.where(bad, np.nan, image), sigma**2, bad, 1.0, rng)
    inner = filled[40:80, 40:80]            # far from good pixels: interpolation ~ 0
    n = inner.size
    # Variance within 3 sigma of its estimate's error, sigma^2 sqrt(2 / n).
    assert abs(inner.var() - sigma**2) < 3 * sigma**2 * np.sqrt(2 / n)
    assert abs(inner.mean()) < 3 * sigma / np.sqrt(n)
    assert var == sigma**2 and np.isfinite(filled).all()


def test_flag_radius_counts_pixel_centres():
    bad = np.zeros((61, 61), bool)
    bad[30, 30] = True
    x = np.array([35.0, 36.0, 30.0])
    y = np.array([30.0, 30.0, 24.4])
    np.testing.assert_array_equal(masked_neighbour(bad, x, y, 5.5), [True, False, False])
    # 3 sqrt(s^2 + sigma_PSF^2) for s = 2 px and a FWHM of 2.355 px (sigma 1 px).
    np.testing.assert_allclose(mask_flag_radius(2.0, 2 * np.sqrt(2 * np.log(2)), 3.0),
                               3 * np.sqrt(5.0))


def _masked_exposure(mask, positions, seed=3):
    rng = np.random.default_rng(seed)
    shape = mask.shape
    img = _galaxies(shape, positions) + rng.normal(0, 1.0, shape)
    img[mask != 0] = np.nan
    return Exposure(image=img, psf_image=_psf_image(), psf_pixel_scale=SCALE / 5,
                    pixel_scale=SCALE, zero_point=30.0, variance=1.0, mask=mask,
                    meta={"exposure_id": "m", "sigma_w_arcsec": 0.2})


def test_bad_column_flags_only_its_neighbours_when_interpolated():
    mask = np.zeros((160, 160), np.int32)
    mask[:, 80] = 1
    near, far = (84.0, 40.0), (105.0, 120.0)   # 4 px and 25 px from the column
    exp = _masked_exposure(mask, [near, far, (30.0, 80.0)])
    radii = {}
    for interpolate in (True, False):
        cat = run(exp, rng=np.random.default_rng(2),
                  config={"interpolate_masked": interpolate})
        ns = cat[cat.mcal_type == "noshear"]
        at = {k: ns[np.hypot(ns.x - p[0], ns.y - p[1]) < 2] for k, p in
              (("near", near), ("far", far))}
        assert len(at["far"]) == 1 and at["far"]["flags"].iloc[0] == 0
        # The galaxy next to the column is flagged (or, zero-filled, not even detected).
        assert (at["near"]["flags"] & FLAGS["MASKED_NEIGHBOUR"] != 0).all()
        if interpolate:
            assert len(at["near"]) == 1
        radii[interpolate] = cat.mask_flag_radius_pix.iloc[0]
    np.testing.assert_allclose(radii[True], mask_flag_radius(2.0, 2.2, 3.0), rtol=0.1)
    # Zero-filled, a masked pixel reaches the operator's response radius beyond the weight.
    assert radii[False] > radii[True] + 5


def test_noise_detections_of_a_large_masked_block_do_not_pass():
    # An 80 x 80 mask on a 200 x 200 image: nothing in or next to it may be unflagged.
    mask = np.zeros((200, 200), np.int32)
    mask[60:140, 60:140] = 1
    exp = _masked_exposure(mask, [(25.0, 25.0), (175.0, 170.0), (100.0, 100.0)])
    cat = run(exp, rng=np.random.default_rng(2), config={"detect": {"thresh": 1.0}})
    good = cat[cat["flags"] == 0]
    dist = np.maximum(np.maximum(60 - good.x, good.x - 139), np.maximum(60 - good.y,
                                                                          good.y - 139))
    assert (dist > 0).all()
    ns = good[good.mcal_type == "noshear"]
    assert ((np.hypot(ns.x - 25, ns.y - 25) < 2).sum() == 1
            and (np.hypot(ns.x - 175, ns.y - 170) < 2).sum() == 1)
    assert np.all(np.hypot(good.chi1, good.chi2) <= 1)


def test_polarisations_beyond_one_are_flagged():
    rng = np.random.default_rng(8)
    img = rng.normal(0, 1.0, (100, 100))
    exp = Exposure(image=img, psf_image=_psf_image(), psf_pixel_scale=SCALE / 5,
                   pixel_scale=SCALE, zero_point=30.0, variance=1.0, meta={"exposure_id": "n", "sigma_w_arcsec": 0.2})
    cat = run(exp, rng=np.random.default_rng(1), config={"detect": {"thresh": 0.8}, "cells": "tiles", "cell_size": 50})
    wild = (np.hypot(cat.chi1, cat.chi2) > 1) | (np.hypot(cat.chi_corr1, cat.chi_corr2) > 1)
    assert wild.sum() > 0
    assert (cat["flags"][wild] & FLAGS["CHI_OUT_OF_RANGE"] != 0).all()
    assert (cat["flags"][~wild] & FLAGS["CHI_OUT_OF_RANGE"] == 0).all()
