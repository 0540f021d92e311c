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
