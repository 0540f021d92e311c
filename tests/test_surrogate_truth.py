"""Per-galaxy PSF truth from the PSF-sign variants (bsm_ml.surrogate.truth, docs/method.md 8)."""

import numpy as np
import pytest

from bsm_ml.calibrate import boost
from bsm_ml.catalog import CatalogueError
from bsm_ml.surrogate.features import null_target, training_rows
from bsm_ml.surrogate.truth import psf_sign_truth
from bsm_ml.testing import synthetic_catalogue


def _b_true(props):
    return 1.0 + 0.2 * (props["mag_w"] - 22.0)


def test_truth_isolates_the_psf_induced_polarisation():
    """Synthetic model (bsm_ml.testing.synthetic_catalogue): chi(+/-e) = chi_int + R g + b_i P^sm p(+/-e) + noise
    shared by the variants + n_iv, so chi - chi_round = b_i s + (n_iv(+) - n_iv(-))/2 along the
    PSF: per row, t - b_i s scatters by variant_sigma / sqrt(2) only; no shape noise."""
    variant_sigma = 0.01
    cat = synthetic_catalogue(np.random.default_rng(3), 10, 300, b_true=_b_true,
                              variants=("rotation", "psf_sign"), variant_sigma=variant_sigma)
    rows = psf_sign_truth(cat)
    assert (rows["mcal_type"] == "noshear").all() and len(rows) == (cat.mcal_type == "noshear").sum()
    sel = training_rows(rows)
    assert rows.loc[sel, "psf_pair"].all()            # positions identical: every row paired
    t, s, has_truth = null_target(rows[sel])
    assert has_truth
    b_i = _b_true({"mag_w": rows.loc[sel, "mag_w"].to_numpy()})
    # mag_w of the two variants differs a little (the model's magnitude carries the variant
    # noise too), so compare with the mean b of the pair: the residual is the variant noise.
    resid = t - b_i * s
    sigma = variant_sigma / np.sqrt(2)
    assert np.std(resid) == pytest.approx(sigma, rel=0.1)
    assert abs(resid.mean()) < 4 * sigma / np.sqrt(len(resid))
    # Without truth the target is chi_par: shape noise (0.26) dominates.
    t_data, _, has = null_target(rows[sel].drop(columns=["chi_round1", "chi_round2"]))
    assert not has and np.std(t_data - b_i * s) > 10 * np.std(resid)


def test_truth_from_images_agrees_with_the_psf_sign_boost():
    """One simulated Euclid-like field (+-eps_PSF only): the b_sm of the per-galaxy truth equals
    the b_sm of the PSF-sign estimator (bsm_ml.calibrate.boost_factor) within the latter's error."""
    from bsm_ml.metadetect.pipeline import exposure_rng
    from bsm_ml.metadetect.pipeline import run as metadetect
    from bsm_ml.sim import SimConfig, simulate_field

    cfg = SimConfig.from_dict({"setup": "euclid", "layout": "grid", "image_size": 400,
                               "psf_e1": 0.1, "variants": ["psf_sign"], "n_fields": 2, "seed": 9})
    cats = []
    for fid, seed, field in cfg.field_configs():
        for e in simulate_field(field, np.random.default_rng(seed), field_id=fid, seed=seed):
            cats.append(metadetect(e, rng=exposure_rng(e, seed)))
    import pandas as pd
    cat = pd.concat(cats, ignore_index=True)
    rows = psf_sign_truth(cat)
    sel = training_rows(rows)
    assert rows.loc[sel, "psf_pair"].mean() > 0.95
    t, s, _ = null_target(rows[sel & rows["psf_pair"]])
    b_truth = t.sum() / s.sum()
    ref = boost(cat, n_boot=200, rng=np.random.default_rng(0))
    assert abs(b_truth - ref.b_sm_1) < 3 * ref.b_sm_1_err + 0.01, (b_truth, ref.b_sm_1)


def test_truth_needs_both_psf_signs_and_one_exposure_per_sign():
    cat = synthetic_catalogue(np.random.default_rng(4), 2, 50, variants=("psf_sign",))
    with pytest.raises(CatalogueError, match="psf_sign = \\+1 and -1"):
        psf_sign_truth(cat[cat.psf_sign == 1])
    with pytest.raises(CatalogueError, match="x"):
        psf_sign_truth(cat.drop(columns="x"))
    doubled = cat.assign(exposure_id=cat.exposure_id + np.where(cat.index % 2, "a", "b"))
    with pytest.raises(CatalogueError, match="several exposures"):
        psf_sign_truth(doubled)
    with pytest.raises(ValueError, match="match_radius_pix"):
        psf_sign_truth(cat, match_radius_pix=0.0)


def test_missing_psf_ellipticity_keys_group_as_one_value():
    """Exposures without PSF_E1/PSF_E2 (true_psf_e1/e2 NaN) or without shear truth (NaN, NA):
    missing keys are one value, so the PSF-sign pairs are still found (pandas 3 keeps NaN
    through astype(str), which made every row unpaired)."""
    from bsm_ml.catalog import validate_catalogue

    cat = synthetic_catalogue(np.random.default_rng(3), 4, 50, variants=("rotation", "psf_sign"))
    ref = psf_sign_truth(cat)
    assert ref["psf_pair"].mean() > 0.9
    missing = cat.assign(true_psf_e1=np.nan, true_psf_e2=np.nan)
    got = psf_sign_truth(validate_catalogue(missing))
    np.testing.assert_array_equal(got["psf_pair"], ref["psf_pair"])
    np.testing.assert_allclose(got["chi_round1"], ref["chi_round1"], equal_nan=True)
    # Without rotation or shear truth the two rotation variants are one group of two
    # exposures per PSF sign: refused, naming the missing values.
    no_truth = validate_catalogue(missing.assign(true_g1=np.nan, true_g2=np.nan, rotated=None))
    with pytest.raises(CatalogueError, match=r"nan\|nan\|nan"):
        psf_sign_truth(no_truth)
