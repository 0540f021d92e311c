"""The models in models/ load (schema, structure and content hash checked), predict finite
boosts of a sane size, warn outside their training set-up, and ship with their training table
(the rows of their fit, bsm_ml.surrogate.training_table)."""

import warnings
from pathlib import Path

import numpy as np
import pytest

from bsm_ml.surrogate import load
from bsm_ml.surrogate.training_table import read_training_table
from bsm_ml.testing import synthetic_catalogue

MODELS = sorted(p for p in (Path(__file__).parent.parent / "models").glob("*")
                if p.suffix in (".json", ".safetensors"))


def test_models_are_shipped_with_cards():
    assert {p.name for p in MODELS} >= {"euclid_gbt.json", "euclid_nn.safetensors",
                                        "ground_gbt.json", "ground_nn.safetensors"}
    for p in MODELS:
        assert Path(str(p) + ".md").exists(), f"{p.name} has no model card"


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.name)
def test_shipped_model_predicts(path):
    model = load(path)
    assert model.mode == "simulation" and model.metrics_["simulation_truth"]
    cat = synthetic_catalogue(np.random.default_rng(1), n_fields=2, n_per_field=100)
    good = cat["flags"].to_numpy() == 0
    # the synthetic catalogue has the Euclid-like weight and pixels (0.2", 0.1"): the ground
    # models (0.6", 0.2") must say that they extrapolate, the Euclid-like ones must not
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        b = model.predict(cat)[good]
    said = " ".join(str(w.message) for w in caught)
    if path.name.startswith("ground"):
        assert "8000 of 8000 rows (100%) have sigma_w_arcsec ['0.2']" in said
        assert "pixel_scale" in said
    else:
        # the set-up matches; the synthetic galaxies may lie outside the training ranges
        assert "sigma_w_arcsec" not in said and "pixel_scale" not in said
    assert np.isfinite(b).all()
    # The trees and the network start from the training scalar b_sm (~1.04-1.15) and move by
    # tenths, also on these synthetic galaxies (outside the training population).
    assert 0.3 < np.median(b) < 2.5


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.name)
def test_shipped_model_has_its_training_table(path):
    """models/NAME.train.parquet is the training table of models/NAME.json|safetensors (content
    and data hash), holds every row of its fit, and stays small enough to ship."""
    model = load(path)
    table_path = path.with_suffix(".train.parquet")
    table = read_training_table(table_path)
    table.check_model(model)
    assert len(table.X) == model.metrics_["n_train"]
    assert model.domain_["features"] is not None
    assert table_path.stat().st_size < 3_000_000


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.name)
def test_shipped_model_knows_its_training_selection(path):
    """Every shipped model records the selection it was trained on, so that predict can tell the
    rows it was made for from the rest of a MetaDetection catalogue: a network's b outside the
    sane range on a flagged or far fainter detection is then NaN for that row, with a warning,
    instead of a refusal of the whole catalogue."""
    model = load(path)
    selection = model.domain_["selection"]
    assert (selection["mag_min"], selection["mag_max"]) == (20.0, 24.5)
    assert (selection["snr_min"], selection["flags"]) == (10.0, 0)
    cat = synthetic_catalogue(np.random.default_rng(2), n_fields=2, n_per_field=100)
    outside = cat["mag_w"].to_numpy() > 24.5
    cat.loc[outside, "chi1"] = 900.0                 # a detection the model was not made for
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        b = model.predict(cat)
    assert np.isfinite(b[~outside & (cat["flags"].to_numpy() == 0)]).all()
