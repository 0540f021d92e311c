"""Safe storage of the b_sm models: exact round trip, clear failures, no pickle."""

import json

import numpy as np
import pytest

from bsm_ml.surrogate import GBTBoost, ModelFormatError, NNBoost, load, save
from bsm_ml.testing import boost_catalogue


@pytest.fixture(scope="module")
def cat():
    return boost_catalogue(np.random.default_rng(400), 30_000)[0]


@pytest.fixture(scope="module")
def models(cat):
    return {"gbt": GBTBoost(max_iter=30, min_samples_leaf=1000).fit(cat),
            "nn": NNBoost(max_epochs=3).fit(cat)}


@pytest.mark.parametrize("kind", ["gbt", "nn"])
def test_round_trip_identical(tmp_path, cat, models, kind):
    m = models[kind]
    path = tmp_path / f"model.{kind}"
    save(m, path)
    m2 = load(path)
    assert type(m2) is type(m)
    np.testing.assert_array_equal(m2.predict(cat), m.predict(cat))
    assert m2.features_ == m.features_ and m2.data_hash_ == m.data_hash_
    assert m2.metrics_ == json.loads(json.dumps(m.metrics_))
    assert m2.get_params() == m.get_params()
    assert len(m.data_hash_) == 64
    raw = path.read_bytes()
    assert b"pickle" not in raw and not raw.startswith(b"\x80")   # not a pickle stream


def _edit_nn_header(path, edit):
    """Rewrite the JSON header inside a safetensors file (length prefix + JSON + data)."""
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    head = json.loads(raw[8:8 + n])
    meta = json.loads(head["__metadata__"]["bsm_ml"])
    edit(meta)
    head["__metadata__"]["bsm_ml"] = json.dumps(meta)
    new = json.dumps(head).encode()
    new += b" " * (-len(new) % 8)
    path.write_bytes(len(new).to_bytes(8, "little") + new + raw[8 + n:])


@pytest.mark.parametrize("kind", ["gbt", "nn"])
def test_schema_mismatch_fails_clearly(tmp_path, models, kind):
    path = tmp_path / "m"
    save(models[kind], path)

    def bump(h):
        h["feature_schema"]["version"] = 99
    if kind == "gbt":
        h = json.loads(path.read_text())
        bump(h)
        path.write_text(json.dumps(h))
    else:
        _edit_nn_header(path, bump)
    with pytest.raises(ModelFormatError, match=r"feature schema bsm-features v99.*v1"):
        load(path)


def test_not_a_model_or_corrupt(tmp_path, models):
    p = tmp_path / "x"
    p.write_text(json.dumps({"hello": 1}))
    with pytest.raises(ModelFormatError, match="not a bsm-ml model"):
        load(p)
    p.write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(ModelFormatError, match="not a readable bsm-ml model"):
        load(p)
    for kind in ("gbt", "nn"):
        save(models[kind], p)
        p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])   # truncated
        with pytest.raises(ModelFormatError):
            load(p)
    save(models["gbt"], p)
    h = json.loads(p.read_text())
    del h["trees"][0]["left"]
    p.write_text(json.dumps(h))
    with pytest.raises(ModelFormatError, match="corrupt"):
        load(p)
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "missing")
    with pytest.raises(ValueError, match="not fitted"):
        save(GBTBoost(), p)
