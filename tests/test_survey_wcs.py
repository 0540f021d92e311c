"""Sky-frame positions and polarisations from the WCS (bsm_ml/wcs.py, docs/method.md 12)."""

import numpy as np
import pytest

from bsm_ml.wcs import (
    WCSError,
    check_wcs,
    local_jacobian,
    pixel_to_radec,
    sky_polarisation,
    tan_wcs,
)

SCALE = 0.1


def _sky_angle(wcs, x, y, phi):
    """Position angle in the (u = east, v = north) frame of the pixel direction phi (from +x
    towards +y), from the sky positions of two points 5 pixels apart (no Jacobian used)."""
    d = 2.5 * np.array([np.cos(phi), np.sin(phi)])
    ra, dec = pixel_to_radec(wcs, [x - d[0], x + d[0]], [y - d[1], y + d[1]])
    du = (ra[1] - ra[0]) * np.cos(np.deg2rad(dec.mean()))
    dv = dec[1] - dec[0]
    return np.arctan2(dv, du)


@pytest.mark.parametrize("rotation", [0.0, 30.0, 90.0, 137.0])
@pytest.mark.parametrize("flip", [False, True])
def test_sky_polarisation_follows_the_major_axis_on_the_sky(rotation, flip):
    w = tan_wcs((200, 300), SCALE, rotation_deg=rotation, flip=flip)
    x, y, chi_abs = 40.0, 170.0, 0.3
    for phi in np.deg2rad([0.0, 20.0, 45.0, 100.0]):
        chi = chi_abs * np.array([np.cos(2 * phi), np.sin(2 * phi)])
        c1, c2 = sky_polarisation(local_jacobian(w, [x], [y]), [chi[0]], [chi[1]])
        psi = _sky_angle(w, x, y, phi)
        np.testing.assert_allclose([c1[0], c2[0]], chi_abs * np.array([np.cos(2 * psi),
                                                                      np.sin(2 * psi)]),
                                   atol=1e-6)


def test_stated_sign_convention_north_up_east_left():
    # North up (+y), east left (-x): elongation along x is along ra (chi1_sky > 0), and the
    # mirror flips chi2 (det J < 0).
    w = tan_wcs((100, 100), SCALE)
    jac = local_jacobian(w, [50.0], [50.0])
    assert np.linalg.det(jac[0]) < 0
    c1, c2 = sky_polarisation(jac, [0.3, 0.0], [0.0, 0.2])
    np.testing.assert_allclose(c1, [0.3, 0.0], atol=1e-7)
    np.testing.assert_allclose(c2, [0.0, -0.2], atol=1e-7)
    # Rotated by 90 degrees (+y towards east): x-elongation is along dec: chi1_sky < 0.
    jac = local_jacobian(tan_wcs((100, 100), SCALE, rotation_deg=90.0), [50.0], [50.0])
    c1, c2 = sky_polarisation(jac, [0.3], [0.0])
    np.testing.assert_allclose([c1[0], c2[0]], [-0.3, 0.0], atol=1e-7)


def test_jacobian_is_the_pixel_scale_and_positions_are_the_reference():
    w = tan_wcs((101, 201), SCALE, ra_deg=10.0, dec_deg=-30.0, rotation_deg=25.0)
    ra, dec = pixel_to_radec(w, [100.0], [50.0])
    np.testing.assert_allclose([ra[0], dec[0]], [10.0, -30.0], atol=1e-10)
    jac = local_jacobian(w, [100.0], [50.0])[0]
    np.testing.assert_allclose(np.sqrt(abs(np.linalg.det(jac))), SCALE, rtol=1e-6)


def test_ra_wraps_at_zero():
    w = tan_wcs((100, 100), SCALE, ra_deg=0.0)
    jac = local_jacobian(w, [49.5], [49.5])[0]
    np.testing.assert_allclose(jac, SCALE * np.array([[-1, 0], [0, 1]]), atol=1e-7)


def test_degenerate_wcs_is_a_one_line_error():
    w = tan_wcs((50, 50), SCALE)
    w.wcs.cd = np.zeros((2, 2))
    with pytest.raises(WCSError, match="img.fits") as err:
        check_wcs(w, (50, 50), "img.fits")
    assert "\n" not in str(err.value)
