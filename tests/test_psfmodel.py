"""PSF models of an exposure (bsm_ml.psfmodel): PSFEx round trip through GalSim, tables, errors."""

import warnings

import numpy as np
import pytest
from astropy.io import fits

from bsm_ml.exposure import Exposure, read_exposure
from bsm_ml.psfmodel import (
    ConstantPSF,
    PSFExModel,
    PSFModelError,
    PSFTable,
    ValidityBox,
    psfex_hdu,
    read_psf_model,
    write_psf_table,
    write_psfex,
)

N_IMAGE = 600          # exposure width the test models describe, pixels


def _gauss(n, sigma, e1=0.0):
    y, x = np.mgrid[0:n, 0:n] - (n - 1) / 2
    q = (x**2 * (1 - e1) + y**2 * (1 + e1)) / (2 * sigma**2)
    return np.exp(-q)


def _basis(n=25):
    """Degree-1 basis with a strong x dependence: P(u, v) = G + u G_e + v 0.3 G_e."""
    g = _gauss(n, 2.0)
    ge = _gauss(n, 2.0, e1=0.2) - _gauss(n, 2.0, e1=-0.2)
    return np.stack([g, ge, 0.3 * ge])


def _write(path, basis=None, degree=1, samp=1.0, **header):
    basis = _basis() if basis is None else basis
    hdu = psfex_hdu(basis, poly_zero=(300.5, 300.5), poly_scale=(599.0, 599.0), psf_samp=samp,
                    degree=degree)
    for k, v in header.items():
        hdu.header[k] = v
    fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(path, overwrite=True)
    return path


def _expected(basis, x, y):
    """The PSFEx polynomial evaluated independently, in FITS (1-based) coordinates."""
    u, v = (x + 1 - 300.5) / 599.0, (y + 1 - 300.5) / 599.0
    b = basis.astype(np.float32).astype(np.float64)
    p = b[0] + u * b[1] + v * b[2]
    return p / p.sum()


@pytest.mark.parametrize("x, y", [(0.0, 0.0), (599.0, 0.0), (299.5, 299.5), (17.0, 580.0)])
def test_psfex_file_read_back_by_galsim_to_1e6(tmp_path, x, y):
    path = write_psfex(tmp_path / "m.psf", _basis(), poly_zero=(300.5, 300.5),
                       poly_scale=(599.0, 599.0), psf_samp=1.0, degree=1)
    model = read_psf_model(path, image_pixel_scale=0.2)
    assert isinstance(model, PSFExModel) and model.pixel_scale == 0.2
    got = model.image_at(x, y)
    want = _expected(_basis(), x, y)
    assert got.shape == (25, 25) and got.dtype == np.float64
    assert abs(got.sum() - 1) < 1e-12
    assert np.abs(got - want).max() < 1e-6 * want.max()


def test_psfex_coordinates_are_one_based():
    """x = 0 is FITS x = 1: a 1-pixel offset changes this PSF by ~1.7e-3 of its peak."""
    hdu = psfex_hdu(_basis(), poly_zero=(300.5, 300.5), poly_scale=(599.0, 599.0),
                    psf_samp=1.0, degree=1)
    model = PSFExModel(hdu, image_pixel_scale=0.2)
    got = model.image_at(100.0, 50.0)
    right = _expected(_basis(), 100.0, 50.0)
    wrong = _expected(_basis(), 99.0, 50.0)
    assert np.abs(got - right).max() < 1e-6 * right.max()
    assert np.abs(got - wrong).max() > 100 * np.abs(got - right).max()


def test_psfex_validity_is_polzero_pm_half_polscal_and_outside_warns(tmp_path):
    model = read_psf_model(_write(tmp_path / "m.psf"), image_pixel_scale=0.2)
    assert model.validity == ValidityBox(0.0, 599.0, 0.0, 599.0)
    assert not model.extrapolated(0.0, 599.0)
    assert model.extrapolated(-3.0, 10.0) and model.extrapolated(10.0, 600.0)
    with pytest.warns(UserWarning, match="outside the model's validity box"):
        out = model.image_at(-30.0, 10.0)
    np.testing.assert_array_equal(out, model.image_at(0.0, 10.0))   # nearest valid position


def test_psfex_oversampled_pixel_scale(tmp_path):
    model = read_psf_model(_write(tmp_path / "m.psf", samp=0.5), image_pixel_scale=0.1)
    assert model.pixel_scale == pytest.approx(0.05)


@pytest.mark.parametrize("samp", [1.0, 0.5])
def test_psfex_even_stamp_is_drawn_on_an_odd_centred_grid(tmp_path, samp):
    """PSFEx centres a model of an even PSF_SIZE on sample n // 2 (SExtractor's and PSFEx's
    vignet_resample: xc = w / 2), not on the array's true centre (n - 1) / 2: such a model
    is drawn centred on an odd grid (it was half a sample off, and refused as off-centre)."""
    n = 24
    y, x = np.mgrid[0:n, 0:n] - n // 2
    g = np.exp(-(x**2 + y**2) / (2 * 2.0**2))
    basis = np.stack([g, 0 * g, 0 * g])
    model = read_psf_model(_write(tmp_path / "m.psf", basis=basis, samp=samp),
                           image_pixel_scale=0.2)
    img = model.image_at(300.0, 300.0)
    assert img.shape[0] % 2 == 1 and abs(img.sum() - 1) < 1e-9
    from bsm_ml.exposure import psf_centroid_offset
    assert np.abs(psf_centroid_offset(img)).max() < 1e-3


def test_truncated_psfex_file_names_the_file(tmp_path):
    path = _write(tmp_path / "m.psf")
    data = path.read_bytes()
    cut = tmp_path / "cut.psf"
    cut.write_bytes(data[: len(data) - 2880])
    with pytest.raises(PSFModelError, match="cut.psf: truncated"):
        read_psf_model(cut, image_pixel_scale=0.2).image_at(1.0, 1.0)


@pytest.mark.parametrize("header, match", [
    ({"POLNGRP": 2}, "POLNGRP=2"),
    ({"POLGRP2": 2}, "POLGRP2=2"),
    ({"POLNAME1": "MAG_AUTO"}, "POLNAME1='MAG_AUTO'"),
    ({"POLDEG1": 2}, "does not match POLDEG1=2"),
    ({"PSF_SAMP": 0.0}, "PSF_SAMP must be positive"),
])
def test_unknown_polynomial_layout_is_one_line_error(tmp_path, header, match):
    path = _write(tmp_path / "bad.psf", **header)
    with pytest.raises(PSFModelError, match=match) as err:
        read_psf_model(path, image_pixel_scale=0.2)
    assert "bad.psf" in str(err.value) and "\n" not in str(err.value)


def test_negative_flux_at_a_position_names_file_and_position(tmp_path):
    g = _gauss(25, 2.0)
    basis = np.stack([g, -3 * g, 0 * g])          # flux 1 - 3 u: negative for u > 1/3
    model = read_psf_model(_write(tmp_path / "neg.psf", basis=basis), image_pixel_scale=0.2)
    model.image_at(300.0, 300.0)
    with pytest.raises(PSFModelError, match=r"neg.psf at \(x, y\) = \(590.0, 10.0\).*negative"):
        model.image_at(590.0, 10.0)


def test_constant_psf_everywhere_and_exposure_default():
    img = _gauss(25, 2.0)
    img /= img.sum()
    exp = Exposure(image=np.zeros((40, 50)), psf_image=img, psf_pixel_scale=0.02,
                   pixel_scale=0.1, zero_point=30.0, variance=1.0)
    assert isinstance(exp.psf_model, ConstantPSF) and exp.psf_model.is_constant
    np.testing.assert_array_equal(exp.psf_model.image_at(-1e6, 3e7), img)
    assert exp.psf_model.pixel_scale == 0.02
    assert not exp.psf_model.extrapolated(-1e6, 3e7)


def test_exposure_file_carries_a_psfex_model(tmp_path):
    model = PSFExModel(psfex_hdu(_basis(), poly_zero=(300.5, 300.5), poly_scale=(599.0, 599.0),
                                 psf_samp=1.0, degree=1), image_pixel_scale=0.2)
    exp = Exposure(image=np.zeros((N_IMAGE, N_IMAGE)), psf_image=model.image_at(299.5, 299.5),
                   psf_pixel_scale=0.2, pixel_scale=0.2, zero_point=30.0, variance=1.0, psf_model=model)
    exp.write(tmp_path / "e.fits")
    back = read_exposure(tmp_path / "e.fits")
    assert isinstance(back.psf_model, PSFExModel)
    for x, y in ((0.0, 0.0), (420.0, 77.0)):
        np.testing.assert_array_equal(back.psf_model.image_at(x, y), model.image_at(x, y))


def test_psf_table_nearest_neighbour_and_file(tmp_path):
    images = np.stack([_gauss(25, s) for s in (1.5, 2.0, 2.5)])
    positions = np.array([[100.0, 100.0], [300.0, 100.0], [500.0, 400.0]])
    path = write_psf_table(tmp_path / "t.fits", images, positions, pixel_scale=0.2)
    model = read_psf_model(path, image_pixel_scale=0.2)
    assert isinstance(model, PSFTable)
    want = images[1] / images[1].sum()
    np.testing.assert_allclose(model.image_at(260.0, 140.0), want, rtol=0, atol=1e-15)
    assert model.validity == ValidityBox(100.0, 500.0, 100.0, 400.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert model.extrapolated(50.0, 100.0)


def test_psf_table_without_pixscale_is_an_error(tmp_path):
    path = write_psf_table(tmp_path / "t.fits", _gauss(25, 2.0)[None], [[1.0, 1.0]], 0.2)
    with fits.open(path) as h:
        del h["PSF"].header["PIXSCALE"]
        h.writeto(tmp_path / "noscale.fits")
    with pytest.raises(PSFModelError, match="noscale.fits.*no PIXSCALE"):
        read_psf_model(tmp_path / "noscale.fits", image_pixel_scale=0.2)
    assert read_psf_model(tmp_path / "noscale.fits", image_pixel_scale=0.2,
                          psf_pixel_scale=0.1).pixel_scale == 0.1


def test_single_image_psf_needs_a_pixel_scale_and_is_normalised(tmp_path):
    peak_normalised = _gauss(31, 2.5)                      # peak 1, as surveys often store
    fits.PrimaryHDU(peak_normalised).writeto(tmp_path / "psf.fits")
    with pytest.raises(PSFModelError, match=r"psf.fits\[PRIMARY\].*no PIXSCALE"):
        read_psf_model(tmp_path / "psf.fits", image_pixel_scale=0.2)
    model = read_psf_model(tmp_path / "psf.fits", image_pixel_scale=0.2, psf_pixel_scale=0.1)
    assert isinstance(model, ConstantPSF) and model.pixel_scale == 0.1
    assert abs(model.image_at(0, 0).sum() - 1) < 1e-12
    off = np.roll(peak_normalised, 2, axis=1)
    fits.PrimaryHDU(off).writeto(tmp_path / "off.fits")
    with pytest.raises(PSFModelError, match="off-centre"):
        read_psf_model(tmp_path / "off.fits[0]", image_pixel_scale=0.2, psf_pixel_scale=0.1)


def test_zero_flux_image_rejected():
    with pytest.raises(PSFModelError, match="zero or negative flux"):
        read_psf_model(np.zeros((5, 5)), image_pixel_scale=0.2, psf_pixel_scale=0.2)


def test_psfex_basis_images_and_coefficients_give_the_model(tmp_path):
    """image_at is sum_k c_k B_k over its sum, with c the polynomial terms (u, v in FITS
    coordinates, an independent evaluation) and B the stored float32 cube; outside the
    validity box the coefficients are those of the nearest point, as image_at uses."""
    path = _write(tmp_path / "m.psf")
    model = read_psf_model(path, image_pixel_scale=0.2)
    basis = model.basis_images()
    np.testing.assert_array_equal(basis, _basis().astype(np.float32).astype(np.float64))
    for x, y in [(0.0, 0.0), (599.0, 0.0), (17.0, 580.0)]:
        c = model.coefficients(x, y)
        np.testing.assert_allclose(c, [1.0, (x + 1 - 300.5) / 599.0, (y + 1 - 300.5) / 599.0],
                                   rtol=0, atol=1e-15)
        combined = np.tensordot(c, basis, 1) / (c @ basis.sum(axis=(1, 2)))
        np.testing.assert_allclose(model.image_at(x, y), combined, rtol=0, atol=1e-15)
        np.testing.assert_allclose(model.image_at(x, y), _expected(_basis(), x, y), rtol=0,
                                   atol=1e-15)
    np.testing.assert_array_equal(model.coefficients(-50.0, 700.0), model.coefficients(0, 599))
    assert ConstantPSF(_gauss(25, 2.0) / _gauss(25, 2.0).sum(), 0.2).basis_images() is None
    with pytest.raises(PSFModelError, match="no basis images"):
        ConstantPSF(_gauss(25, 2.0) / _gauss(25, 2.0).sum(), 0.2).coefficients(0, 0)
