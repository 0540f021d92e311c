import numpy as np
import pandas as pd
import pytest

from bsm_ml.exposure import Exposure, ExposureError, read_exposure


def _gaussian_psf(n=25, sigma=2.0, dx=0.0, dy=0.0):
    y, x = np.mgrid[0:n, 0:n] - (n - 1) / 2
    p = np.exp(-((x - dx) ** 2 + (y - dy) ** 2) / (2 * sigma**2))
    return p / p.sum()


def _exposure(**kw):
    rng = np.random.default_rng(1)
    args = dict(image=rng.normal(size=(40, 50)), psf_image=_gaussian_psf(), psf_pixel_scale=0.02,
                pixel_scale=0.1, variance=1.0, zero_point=30.0,
                meta={"exposure_id": "e0", "field_id": "f0", "setup": "euclid", "seed": 3,
                      "true_g1": 0.01, "true_g2": 0.0, "rotated": False, "psf_sign": -1,
                      "true_psf_e1": 0.1, "true_psf_e2": 0.0})
    args.update(kw)
    return Exposure(**args)


def test_roundtrip_is_lossless(tmp_path):
    truth = pd.DataFrame({c: np.arange(3.0) for c in
                          ("x", "y", "mag", "flux", "r_half_arcsec", "sersic_n", "e1_int", "e2_int")})
    mask = np.zeros((40, 50), int)
    mask[3, 4] = 1
    e = _exposure(truth=truth, mask=mask)
    e.write(tmp_path / "e.fits")
    r = read_exposure(tmp_path / "e.fits")
    np.testing.assert_array_equal(r.image, e.image)
    np.testing.assert_array_equal(r.psf_image, e.psf_image)
    np.testing.assert_array_equal(r.mask, e.mask)
    np.testing.assert_array_equal(r.variance_map(), e.variance_map())
    assert r.psf_pixel_scale == 0.02 and r.pixel_scale == 0.1 and r.zero_point == 30.0
    assert r.meta == e.meta
    pd.testing.assert_frame_equal(r.truth, truth, check_dtype=False)


def test_scalar_variance_roundtrips_as_scalar(tmp_path):
    e = _exposure(variance=2.5)
    e.write(tmp_path / "e.fits")
    assert read_exposure(tmp_path / "e.fits").variance == 2.5


def test_nan_outside_mask_rejected_inside_mask_allowed():
    img = np.zeros((40, 50))
    img[5, 7] = np.nan
    with pytest.raises(ExposureError, match="non-finite IMAGE pixels.*row 5, column 7"):
        _exposure(image=img)
    mask = np.zeros((40, 50), int)
    mask[5, 7] = 1
    _exposure(image=img, mask=mask)


@pytest.mark.parametrize("kw, match", [
    (dict(psf_image=_gaussian_psf(24)), "odd sizes"),
    (dict(psf_image=_gaussian_psf(dx=0.5)), "off-centre"),
    (dict(psf_image=2 * _gaussian_psf()), "unit sum"),
    (dict(variance=0.0), "variance must be positive"),
    (dict(variance=np.ones((3, 3))), "VARIANCE shape"),
    (dict(mask=np.zeros((3, 3))), "MASK shape"),
    (dict(psf_pixel_scale=0.2), "coarser"),
])
def test_bad_exposure_gives_clear_error(kw, match):
    with pytest.raises(ExposureError, match=match):
        _exposure(**kw)


def test_corrupt_file_names_the_file(tmp_path):
    p = tmp_path / "broken.fits"
    p.write_bytes(b"SIMPLE  = T" + b"\0" * 100)
    with pytest.raises(ExposureError, match="broken.fits"):
        read_exposure(p)


def test_weight_map_zero_weight_becomes_mask(tmp_path):
    from astropy.io import fits
    w = np.ones((40, 50))
    w[2, 3] = 0
    img = np.zeros((40, 50))
    img[2, 3] = np.nan
    psf = fits.ImageHDU(_gaussian_psf(), name="PSF")
    psf.header["PIXSCALE"] = 0.1
    prim = fits.PrimaryHDU()
    prim.header["PIXSCALE"] = 0.1
    fits.HDUList([prim, fits.ImageHDU(img, name="IMAGE"), fits.ImageHDU(w, name="WEIGHT"),
                  psf]).writeto(tmp_path / "obs.fits")
    e = read_exposure(tmp_path / "obs.fits")
    assert e.mask[2, 3] != 0 and e.mask.sum() == 1


def test_cutout_is_a_view_with_the_same_psf_and_noise():
    rng = np.random.default_rng(5)
    image = rng.standard_normal((40, 50))
    variance = rng.uniform(1, 2, size=image.shape)
    mask = np.zeros(image.shape, dtype=int)
    mask[12, 20] = 1
    psf = np.zeros((5, 5))
    psf[2, 2] = 1.0
    exp = Exposure(image=image, psf_image=psf, psf_pixel_scale=0.1, pixel_scale=0.1,
                   variance=variance, mask=mask, meta={"field_id": "f"})
    cut = exp.cutout(10, 30, 15, 40)
    fresh = Exposure(image=image[10:30, 15:40], psf_image=psf, psf_pixel_scale=0.1,
                     pixel_scale=0.1, variance=variance[10:30, 15:40], mask=mask[10:30, 15:40],
                     meta={"field_id": "f"})
    for name in ("image", "variance", "mask", "psf_image"):
        np.testing.assert_array_equal(getattr(cut, name), getattr(fresh, name))
    assert np.shares_memory(cut.image, exp.image)
    assert cut.meta == fresh.meta and cut.shape == (20, 25)
    assert exp.cutout(0, 5, 0, 5).variance.shape == (5, 5)
