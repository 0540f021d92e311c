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
    prim.header["ZP"] = 30.0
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
                   zero_point=30.0, variance=variance, mask=mask, meta={"field_id": "f"})
    cut = exp.cutout(10, 30, 15, 40)
    fresh = Exposure(image=image[10:30, 15:40], psf_image=psf, psf_pixel_scale=0.1,
                     pixel_scale=0.1, zero_point=30.0, variance=variance[10:30, 15:40], mask=mask[10:30, 15:40],
                     meta={"field_id": "f"})
    for name in ("image", "variance", "mask", "psf_image"):
        np.testing.assert_array_equal(getattr(cut, name), getattr(fresh, name))
    assert np.shares_memory(cut.image, exp.image)
    assert cut.meta == fresh.meta and cut.shape == (20, 25)
    assert exp.cutout(0, 5, 0, 5).variance.shape == (5, 5)


# -- silent wrong results from headers and pixels: every case an error naming file/HDU/key --

def _write_layout(path, image=None, psf_scale=0.02, variance=None, weight=None, mask=None,
                  primary=None, psf_header=True, image_header=None, psf=None):
    """A project-layout exposure file built by hand (as a survey user would)."""
    from astropy.io import fits
    prim = fits.PrimaryHDU()
    prim.header.update({"PIXSCALE": 0.1, "ZP": 30.0, "EXPID": "x", "NOISESIG": 1.0,
                        **(primary or {})})
    img = fits.ImageHDU(np.zeros((40, 50)) if image is None else image, name="IMAGE")
    img.header.update(image_header or {})
    hdus = [prim, img]
    if variance is not None:
        hdus.append(fits.ImageHDU(variance, name="VARIANCE"))
    if weight is not None:
        hdus.append(fits.ImageHDU(weight, name="WEIGHT"))
    if mask is not None:
        hdus.append(fits.ImageHDU(mask, name="MASK"))
    psf = fits.ImageHDU(_gaussian_psf() if psf is None else psf, name="PSF")
    if psf_header:
        psf.header["PIXSCALE"] = psf_scale
    hdus.append(psf)
    fits.HDUList(hdus).writeto(path)
    return path


def test_hand_written_layout_reads(tmp_path):
    e = read_exposure(_write_layout(tmp_path / "ok.fits", variance=np.ones((40, 50))))
    assert e.variance == 1.0 and e.psf_pixel_scale == 0.02 and e.wcs is None


@pytest.mark.parametrize("kw, match", [
    (dict(psf_header=False), r"\[PSF\]: header has no PIXSCALE"),
    # A 5x oversampled 0.57" PSF read at the image scale: FWHM 28 image pixels.
    (dict(psf=_gaussian_psf(n=101, sigma=12.0), psf_scale=0.1), "PSF FWHM is 28.* image pixels"),
    (dict(psf_scale=0.0005), "PSF FWHM is .* image pixels"),
    (dict(variance=np.zeros((40, 50))), "no usable pixels"),
    (dict(variance=-np.ones((40, 50))), r"\[VARIANCE\]: VARIANCE has 2000 negative"),
    (dict(weight=np.zeros((40, 50))), "no usable pixels"),
    (dict(weight=np.where(np.arange(50) == 7, -1.0, 1.0) * np.ones((40, 1))),
     r"\[WEIGHT\]: WEIGHT has 40 negative .* column 7"),
    (dict(variance=np.ones((40, 50)), mask=np.ones((40, 50), np.int32)), "no usable pixels"),
    (dict(variance=np.ones((30, 50))), r"VARIANCE shape \(30, 50\) differs"),
    (dict(weight=np.ones((50, 40))), r"WEIGHT shape \(50, 40\) differs"),
    (dict(variance=np.ones((40, 50)), mask=np.zeros((20, 20), np.int32)),
     r"\[MASK\]: shape \(20, 20\) differs"),
    (dict(primary={"PIXSCALE": "0.1"}), "header key PIXSCALE must be a finite number"),
    (dict(primary={"ZP": "thirty"}), "header key ZP must be a finite number"),
    (dict(image_header={"CTYPE1": "RA---TAN", "CTYPE2": "DEC--TAN", "CD1_1": 0.0,
                        "CD1_2": 0.0, "CD2_1": 0.0, "CD2_2": 0.0}), "WCS"),
])
def test_bad_headers_and_pixels_are_errors_naming_the_file(tmp_path, kw, match):
    path = _write_layout(tmp_path / "bad.fits", **kw)
    with pytest.raises(ExposureError, match=match) as err:
        read_exposure(path)
    assert "bad.fits" in str(err.value) and "\n" not in str(err.value)


def test_missing_zero_point_is_an_error(tmp_path):
    from astropy.io import fits
    path = _write_layout(tmp_path / "nozp.fits", variance=np.ones((40, 50)))
    with fits.open(path, mode="update") as h:
        del h[0].header["ZP"]
    with pytest.raises(ExposureError, match=r"nozp.fits \(primary HDU\): header has no ZP"):
        read_exposure(path)


def test_image_nan_where_weight_positive_is_an_error(tmp_path):
    img = np.zeros((40, 50))
    img[4, 9] = np.nan
    path = _write_layout(tmp_path / "nan.fits", image=img, weight=np.ones((40, 50)))
    with pytest.raises(ExposureError, match=r"nan.fits: 1 non-finite IMAGE .*row 4, column 9"):
        read_exposure(path)


def test_nan_image_and_weight_under_the_mask_are_no_data(tmp_path):
    """A masked pixel that is NaN in the image and in the WEIGHT (an LSST-style NO_DATA pixel)
    is a pixel without data; the same NaN weight without the mask is an error."""
    img, weight, mask = np.zeros((40, 50)), np.ones((40, 50)), np.zeros((40, 50), np.int32)
    img[:, 9] = weight[:, 9] = np.nan
    mask[:, 9] = 4
    e = read_exposure(_write_layout(tmp_path / "ok.fits", image=img, weight=weight, mask=mask))
    assert (e.mask != 0).sum() == 40 and np.all(np.isfinite(e.variance_map()))
    with pytest.raises(ExposureError, match=r"\[WEIGHT\]: WEIGHT has 40 negative or non-finite "
                       r"pixels outside the mask"):
        read_exposure(_write_layout(tmp_path / "bad.fits", image=img, weight=weight))


def test_truncated_file_names_the_file_and_hdu(tmp_path):
    path = _write_layout(tmp_path / "cut.fits", variance=np.ones((40, 50)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 2880 * 3])   # the PSF's data and part of VARIANCE
    with pytest.raises(ExposureError, match="cut.fits") as err:
        read_exposure(path)
    assert "reshape" not in str(err.value) or "[" in str(err.value)


def test_wcs_roundtrips_through_the_exposure_file(tmp_path):
    from bsm_ml.wcs import pixel_to_radec, tan_wcs
    w = tan_wcs((40, 50), 0.1, rotation_deg=30.0)
    e = _exposure(wcs=w)
    e.write(tmp_path / "w.fits")
    r = read_exposure(tmp_path / "w.fits")
    x, y = np.array([0.0, 49.0, 10.5]), np.array([0.0, 39.0, 20.25])
    np.testing.assert_allclose(pixel_to_radec(r.wcs, x, y), pixel_to_radec(w, x, y),
                               rtol=0, atol=1e-12)
