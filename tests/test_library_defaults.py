"""No silent defaults on the library path for foreign data (docs/survey.md 'No silent
defaults'): ``metadetect.run`` needs a weight width (a number, ``auto`` with its logged rule, or
the exposure's own), an Exposure needs a zero point, and an image that is not sky-subtracted is
warned about."""

import logging

import numpy as np
import pytest

from bsm_ml.exposure import SKY_LEVEL_WARN_SIGMA, Exposure, ExposureError
from bsm_ml.metadetect.pipeline import MetadetectConfig, run, weight_width

SCALE = 0.1
PSF_SIGMA_PIX = 1.0      # a Gaussian PSF of sigma 1 image pixel: FWHM 0.235"
OVERSAMPLING = 5         # finely sampled, so the FWHM from the area above half peak is close


def _psf(n=101):
    y, x = np.mgrid[0:n, 0:n] - (n - 1) / 2
    p = np.exp(-(x**2 + y**2) / (2 * (PSF_SIGMA_PIX * OVERSAMPLING) ** 2))
    return p / p.sum()


def _exposure(meta=None, sky=0.0, shape=(48, 48), **kw):
    rng = np.random.default_rng(5)
    img = rng.normal(0.0, 1.0, shape) + sky
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    img += 400.0 * np.exp(-((x - 24) ** 2 + (y - 24) ** 2) / (2 * 3.0**2))
    args = dict(image=img, psf_image=_psf(), psf_pixel_scale=SCALE / OVERSAMPLING, pixel_scale=SCALE,
                variance=1.0, zero_point=30.0, meta={"exposure_id": "obs", **(meta or {})})
    return Exposure(**{**args, **kw})


def test_run_without_a_weight_width_is_an_error_naming_the_ways_to_give_one():
    # Before: 0.2" (the Euclid-like value) was taken silently.
    with pytest.raises(ExposureError, match=r"obs: no weight width .*sigma_w_arcsec.*'auto'"):
        run(_exposure(), rng=np.random.default_rng(0))


def test_weight_width_sources_in_order():
    exp = _exposure(meta={"sigma_w_arcsec": 0.25})
    assert weight_width(exp, 0.3) == (0.3, None)               # given: used as is
    assert weight_width(exp, None) == (0.25, None)             # the exposure's own
    # auto: 1.0 x the FWHM; Gaussian FWHM = 2 sqrt(2 ln 2) sigma (the area estimate is coarse).
    value, note = weight_width(exp, "auto")
    assert value == pytest.approx(2 * np.sqrt(2 * np.log(2)) * PSF_SIGMA_PIX * SCALE, rel=0.02)
    assert "1.0 x the effective PSF FWHM" in note and f"{value:.4g}" in note


def test_auto_weight_width_is_logged_and_recorded(caplog):
    with caplog.at_level(logging.INFO, logger="bsm_ml.metadetect.pipeline"):
        cat = run(_exposure(), config={"sigma_w_arcsec": "auto", "cells": "tiles",
                                       "cell_size": 48, "cell_buffer": 0},
                  rng=np.random.default_rng(0))
    assert "effective PSF FWHM" in caplog.text
    assert len(cat) and cat.sigma_w_arcsec.iloc[0] == pytest.approx(
        2 * np.sqrt(2 * np.log(2)) * PSF_SIGMA_PIX * SCALE, rel=0.02)


@pytest.mark.parametrize("value", ["wide", 0, -0.2, float("nan"), float("inf"), True])
def test_bad_config_weight_width_is_named(value):
    # Before: 0 (and NaN through `or`) fell back to 0.2" silently.
    with pytest.raises(ValueError, match="sigma_w_arcsec"):
        MetadetectConfig.from_dict({"sigma_w_arcsec": value})


def test_exposure_needs_a_zero_point():
    # Before: 30 was assumed, and the magnitude cut then selected other galaxies.
    with pytest.raises(TypeError, match="zero_point"):
        Exposure(image=np.zeros((8, 8)), psf_image=_psf(), psf_pixel_scale=SCALE / OVERSAMPLING,
                 pixel_scale=SCALE, variance=1.0)
    for bad in (None, float("nan"), "30"):
        with pytest.raises(ExposureError, match="zero point"):
            _exposure(zero_point=bad)


def test_image_that_is_not_sky_subtracted_is_warned_about():
    # sky = 50 counts at sigma 1: the median is 50 sigma (the bright galaxy of this small
    # image adds 0.3).
    exp = _exposure(meta={"sigma_w_arcsec": 0.25}, sky=50.0)
    assert exp.sky_level_sigma() == pytest.approx(50.0, abs=0.5)
    with pytest.warns(UserWarning, match="does not look sky-subtracted"):
        run(exp, config={"cells": "tiles", "cell_size": 48, "cell_buffer": 0},
            rng=np.random.default_rng(0))
    assert abs(_exposure().sky_level_sigma()) < SKY_LEVEL_WARN_SIGMA / 2  # sky-subtracted


def test_variance_that_does_not_match_the_pixels_is_warned_about():
    """Pixels of unit noise with the stated variance: no warning; with a variance 25 times too
    small (a weight given as --variance, or a weight in other units) the pixels scatter by 5
    times the stated noise, and the run warns (the noise fix and snr_w would use it)."""
    import warnings

    from bsm_ml.metadetect.pipeline import check_noise_level

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_noise_level(_exposure(shape=(96, 96)))
        check_noise_level(_exposure(shape=(96, 96), variance=np.full((96, 96), 1.0)))
    with pytest.warns(UserWarning, match=r"obs: the unmasked pixels scatter by [56]\.\d+ times the "
                      r"noise the weight or variance map states"):
        run(_exposure(meta={"sigma_w_arcsec": 0.25}, variance=1 / 25.0),
            config={"cells": "tiles", "cell_size": 48, "cell_buffer": 0},
            rng=np.random.default_rng(0))


def test_infinite_weight_width_is_an_error_not_a_traceback():
    # Before: an infinite width from the exposure (or --sigma-w inf) passed every check and
    # ended in an OverflowError inside the cell layout.
    from bsm_ml.metadetect.catalogues import resolve_sigma_w

    with pytest.raises(ExposureError, match="obs: weight width sigma_w inf .*not a finite"):
        run(_exposure(meta={"sigma_w_arcsec": float("inf")}), rng=np.random.default_rng(0))
    for option in ("inf", "nan", "-1"):
        with pytest.raises(ValueError, match="--sigma-w must be a positive finite number"):
            resolve_sigma_w(_exposure(), option, None)


def _stars(psf_pixel_scale):
    """9 bright point sources (the PSF itself) on unit noise, with a PSF model of the given
    pixel scale (the true one is SCALE / OVERSAMPLING)."""
    rng = np.random.default_rng(7)
    n = 120
    img = rng.normal(0.0, 1.0, (n, n))
    y, x = np.mgrid[0:n, 0:n]
    for cx in (25, 60, 95):
        for cy in (25, 60, 95):
            img += 300.0 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * PSF_SIGMA_PIX**2))
    return Exposure(image=img, psf_image=_psf(), psf_pixel_scale=psf_pixel_scale,
                    pixel_scale=SCALE, variance=1.0, zero_point=30.0,
                    meta={"exposure_id": "obs", "sigma_w_arcsec": 0.25})


def test_psf_model_larger_than_the_stars_is_warned_about():
    """Stars measured against their own PSF (T_ratio ~ 1): no warning. Against a PSF model
    whose pixel scale is twice the true one (twice as wide, as from a wrong PSF_SAMP) every
    star is smaller than the model, which nothing on the sky is: the run warns."""
    import warnings

    from bsm_ml.catalog import t_ratio

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cat = run(_stars(SCALE / OVERSAMPLING), rng=np.random.default_rng(0))
    good = cat[(cat["mcal_type"] == "noshear") & (cat["flags"] == 0)]
    assert len(good) == 9 and np.all(np.abs(t_ratio(good) - 1) < 0.05)
    with pytest.warns(UserWarning, match=r"obs: \d+ of the \d+ unflagged detections with snr_w "
                      r">= 20 are smaller than the PSF model \(median T_ratio 0\.\d+"):
        run(_stars(2 * SCALE / OVERSAMPLING), rng=np.random.default_rng(0))
