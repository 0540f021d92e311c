"""Safe storage of the b_sm models: exact round trip, no pickle, and model files treated as
untrusted input. Every tampered file below crashed, hung, or gave silently wrong b with the
earlier format (scikit-learn's compiled tree predictor on the stored arrays, no hash): each
must now be a clear ModelFormatError / ModelOutputError, also through the CLI.

Tampering tests rewrite the content hash after the edit (``_rewrite``), as a careless tool or
an attacker could, so that the structural checks behind the hash are what is tested; one test
per format checks that an edit without it is caught by the hash alone.
"""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bsm_ml.cli import main
from bsm_ml.surrogate import GBTBoost, ModelFormatError, NNBoost, load, save
from bsm_ml.surrogate.base import B_ABS_MAX, ModelOutputError
from bsm_ml.surrogate.features import feature_table
from bsm_ml.surrogate.store import content_hash
from bsm_ml.testing import boost_catalogue


@pytest.fixture(scope="module")
def cat():
    return boost_catalogue(np.random.default_rng(400), 30_000)[0]


@pytest.fixture(scope="module")
def models(cat):
    with pytest.warns(UserWarning):
        return {"gbt": GBTBoost(max_iter=30, min_samples_leaf=1000).fit_catalogue(cat),
                "nn": NNBoost(max_epochs=3).fit_catalogue(cat)}


def _read_nn(path):
    from safetensors.torch import load as st_load
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    return json.loads(json.loads(raw[8:8 + n])["__metadata__"]["bsm_ml"]), st_load(raw)


def _rewrite(path, header=None, tensors=None, rehash=True):
    """Edit a saved model: ``header(h)`` / ``tensors(t)`` modify in place; the content hash is
    recomputed unless ``rehash=False``."""
    if path.read_bytes()[:1] == b"{":
        h, t = json.loads(path.read_text()), None
    else:
        h, t = _read_nn(path)
    if header:
        header(h)
    if tensors:
        tensors(t)
    if rehash:
        h["content_sha256"] = content_hash(h, t)
    if t is None:
        path.write_text(json.dumps(h))
    else:
        from safetensors.torch import save as st_save
        path.write_bytes(st_save(t, metadata={"bsm_ml": json.dumps(h)}))


@pytest.fixture
def gbt_file(tmp_path, models):
    path = tmp_path / "m.json"
    save(models["gbt"], path)
    return path


@pytest.fixture
def nn_file(tmp_path, models):
    path = tmp_path / "m.safetensors"
    save(models["nn"], path)
    return path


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
    assert m2.domain_ == json.loads(json.dumps(m.domain_))
    assert m2.get_params() == m.get_params()
    assert set(m2.versions_) >= {"bsm_ml", "scikit-learn", "torch"}
    assert m2.versions_["scikit-learn"] and m2.versions_["torch"]
    assert len(m.data_hash_) == 64
    raw = path.read_bytes()
    assert b"pickle" not in raw and not raw.startswith(b"\x80")   # not a pickle stream


def _first_internal(h):
    return next(i for i, f in enumerate(h["trees"][0]["feature"]) if f >= 0)


@pytest.mark.timeout(20)
@pytest.mark.parametrize("edit, message", [
    # child index out of range (segfault before)
    (lambda h: h["trees"][0]["left"].__setitem__(0, 10 ** 6), "child index 1000000"),
    # feature index 99999 (segfault before)
    (lambda h: h["trees"][0]["feature"].__setitem__(_first_internal(h), 99999),
     "feature index 99999"),
    # a node pointing to itself (hang before)
    (lambda h: h["trees"][0]["right"].__setitem__(0, 0), "child index 0"),
    # two internal nodes pointing at each other (a cycle away from the root)
    (lambda h: [h["trees"][0]["left"].__setitem__(i, j) for i, j in _swap_targets(h)],
     "exactly one parent"),
    # a feature list shorter than the trees use (read past the array before: mean b 2.19)
    (lambda h: _shorten_features(h, 2), "outside the model's 2 features"),
    # a huge leaf (b = 1e6 with exit 0 before)
    (lambda h: h["trees"][0]["value"].__setitem__(h["trees"][0]["feature"].index(-1), 1e6),
     "outside the sane range"),
    # wrong types and lengths
    (lambda h: h["trees"][0]["feature"].__setitem__(0, 1.5), "expected int values"),
    (lambda h: h["trees"][0]["value"].pop(), "one equal, non-zero length"),
    (lambda h: h["trees"][0].pop("left"), "exactly the arrays"),
    (lambda h: h.__setitem__("n_trees", 3), "n_trees trees"),
    (lambda h: h.__setitem__("n_iter", 0), "n_iter 0"),
    (lambda h: h["config"].__setitem__("unknown", 1), "unexpected keyword"),
    (lambda h: h.__setitem__("baseline", "1.0"), "baseline"),
    (lambda h: h.__setitem__("features", ["mag_w"] * len(h["features"])), "repeats"),
    (lambda h: h.__setitem__("features", h["features"][:-1] + ["chi_par"]), "chi_par"),
    # a training selection predict() cannot apply (a TypeError at predict time before)
    (lambda h: h["domain"].__setitem__("selection", {"mag_minn": 20}), "domain: selection"),
    (lambda h: h["domain"].__setitem__("selection", {"reject_stars": "yes"}),
     "domain: selection: Selection: reject_stars must be a boolean"),
    (lambda h: h["domain"].__setitem__("selection", [20, 24.5]), "selection must be a mapping"),
])
def test_tampered_tree_files_are_refused(gbt_file, edit, message):
    _rewrite(gbt_file, header=edit)
    with pytest.raises(ModelFormatError, match=message):
        load(gbt_file)


def _shorten_features(h, n):
    h["features"] = h["features"][:n]
    h["domain"]["features"] = {f: h["domain"]["features"][f] for f in h["features"]}


def _swap_targets(h):
    """Point the first internal child node's left link at its parent's left child: a node with
    two parents (and the child it replaced with none)."""
    t = h["trees"][0]
    inner = [i for i, f in enumerate(t["feature"]) if f >= 0]
    return [(inner[1], t["left"][0])]


def test_nan_leaf_is_refused(gbt_file):
    # NaN cannot even be hashed canonically (JSON has no NaN): refused either way
    _rewrite(gbt_file, header=lambda h: h["trees"][0]["value"].__setitem__(
        h["trees"][0]["feature"].index(-1), float("nan")), rehash=False)
    with pytest.raises(ModelFormatError):
        load(gbt_file)


@pytest.mark.parametrize("fmt", ["gbt", "nn"])
def test_edit_without_rehash_is_a_hash_mismatch(gbt_file, nn_file, fmt):
    path = gbt_file if fmt == "gbt" else nn_file
    # a swapped feature order would silently permute the inputs of every split
    _rewrite(path, header=lambda h: h["features"].reverse(), rehash=False)
    with pytest.raises(ModelFormatError, match="content hash mismatch"):
        load(path)


def test_flipped_bytes_in_network_weights(nn_file, cat):
    raw = bytearray(nn_file.read_bytes())
    raw[-10] ^= 0xFF                                 # inside the last tensor's data
    nn_file.write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError, match="content hash mismatch"):
        load(nn_file)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t["mlp.0.weight"].__setitem__((0, 0), float("nan")), "non-finite"),
    (lambda t: t.__setitem__("mlp.0.weight", t["mlp.0.weight"][:, :3].contiguous()),
     "shape|expected"),
    (lambda t: t.__setitem__("mlp.0.bias", t["mlp.0.bias"].double()), "float64"),
    (lambda t: t.pop("std"), "differ from the architecture"),
    (lambda t: t["std"].__setitem__(0, 0.0), "must be > 0"),
])
def test_tampered_network_files_are_refused(nn_file, edit, message):
    _rewrite(nn_file, tensors=edit)
    with pytest.raises(ModelFormatError, match=message):
        load(nn_file)


def test_network_output_outside_the_sane_range_is_refused(nn_file, cat):
    # weights that load (finite, right shapes, rehashed) but give b of hundreds (661 before)
    def blow_up(t):
        t["mlp.4.bias"].fill_(600.0)
    _rewrite(nn_file, tensors=blow_up)
    model = load(nn_file)
    with pytest.raises(ModelOutputError, match=rf"\|b\| <= {B_ABS_MAX:g}"):
        model.predict(cat)


def test_feature_names_are_used_not_positions(models, cat):
    m = models["gbt"]
    F = pd.DataFrame(feature_table(cat, m.features_), columns=list(m.features_))
    b = m.predict(F)
    np.testing.assert_array_equal(m.predict(F[list(reversed(m.features_))]), b)
    with pytest.raises(ValueError, match="lacks feature column"):
        m.predict(F.rename(columns={"mag_w": "mag"}))
    with pytest.raises(ValueError, match="shape"):
        m.predict(F.to_numpy()[:, :-1])


def test_schema_mismatch_fails_clearly(gbt_file, nn_file):
    for path in (gbt_file, nn_file):
        _rewrite(path, header=lambda h: h["feature_schema"].__setitem__("version", 99))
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
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "missing")
    with pytest.raises(ValueError, match="not fitted"):
        save(GBTBoost(), p)
    with pytest.raises(ValueError, match="unnamed features"):
        rng = np.random.default_rng(0)
        save(GBTBoost(max_iter=2).fit(rng.normal(size=(50, 2)), rng.normal(size=50)), p)


def test_predict_cli_refuses_tampered_file(gbt_file, tmp_path, cat, capsys):
    cat_path = tmp_path / "cat.parquet"
    cat.to_parquet(cat_path)
    _rewrite(gbt_file, header=lambda h: h["trees"][0]["feature"].__setitem__(
        _first_internal(h), 99999))
    assert main(["predict", str(gbt_file), str(cat_path), "-o", str(tmp_path / "o.parquet")]) \
        == 2
    err = capsys.readouterr().err
    assert "feature index 99999" in err and str(gbt_file) in err
    assert "Traceback" not in err and not (tmp_path / "o.parquet").exists()


def test_metadetect_refuses_tampered_boost_model(tmp_path, capsys):
    """The same tampered file through ``metadetect --boost-model``: exit 0 with different values
    before; now a one-line error before any exposure is read (the exposure here is a stand-in
    file: it must not even be opened), and no catalogue."""
    from bsm_ml.surrogate.store import FORMAT
    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "field.fits").write_bytes(b"never read")
    model = tmp_path / "euclid_gbt.json"
    model.write_bytes((Path(__file__).parent.parent / "models" / "euclid_gbt.json").read_bytes())
    assert json.loads(model.read_text())["format"] == FORMAT
    _rewrite(model, header=lambda h: h["trees"][3]["left"].__setitem__(0, 10 ** 6))
    out = tmp_path / "cat.parquet"
    assert main(["metadetect", str(tmp_path / "exp"), "-o", str(out), "--boost-model",
                 str(model)]) == 2
    err = capsys.readouterr().err
    assert "tree 3: tree child index 1000000" in err and "Traceback" not in err
    assert not out.exists()


def test_a_file_from_before_subsample_loads(gbt_file, cat):
    """Model files written before GBTBoost had ``subsample`` (no such key in their config) load
    as fitted with every row (subsample 1) and predict as before."""
    before = load(gbt_file).predict(cat)
    _rewrite(gbt_file, header=lambda h: h["config"].pop("subsample"))
    m = load(gbt_file)
    assert m.subsample == 1.0
    np.testing.assert_array_equal(m.predict(cat), before)


def test_trees_whose_extreme_leaves_are_not_reached_together_load(gbt_file, cat):
    """Pairs of stumps on one split with opposite leaves (+3 / -3 and -3 / +3): every row gets
    the baseline exactly, although the trees' extreme leaves sum to +-18, beyond the sane
    range. Such a file (a long boosting run's is alike) loads and predicts the baseline."""
    def stumps(h):
        f = h["features"].index("mag_w")
        pair = [{"feature": [f, -1, -1], "threshold": [23.0, 0.0, 0.0], "left": [1, -1, -1],
                 "right": [2, -1, -1], "value": [0.0, s * 3.0, -s * 3.0]} for s in (1, -1)]
        h["trees"] = pair * 3
        h["n_trees"] = h["n_iter"] = len(h["trees"])
    _rewrite(gbt_file, header=stumps)
    model = load(gbt_file)
    baseline = json.loads(gbt_file.read_text())["baseline"]
    b = model.predict(cat)
    assert np.isfinite(b).any()
    np.testing.assert_allclose(b[np.isfinite(b)], baseline, rtol=0, atol=1e-12)
