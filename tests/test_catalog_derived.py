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
