"""The `bsm-ml train` and `bsm-ml predict` verbs end to end on a synthetic catalogue."""

import numpy as np
import pandas as pd
import pytest

from bsm_ml.catalog import read_catalogue, write_catalogue
from bsm_ml.cli import main
from bsm_ml.surrogate import load
from bsm_ml.testing import boost_catalogue


@pytest.fixture(scope="module")
def cat_path(tmp_path_factory):
    cat, _ = boost_catalogue(np.random.default_rng(600), 30_000)
    sheared = cat.iloc[:2000].copy()
    sheared["mcal_type"] = np.repeat(["1p", "1m", "2p", "2m"], 500)
    path = tmp_path_factory.mktemp("cat") / "cat.parquet"
    write_catalogue(pd.concat([cat, sheared], ignore_index=True), path)
    return path


@pytest.mark.parametrize("kind", ["gbt", "nn"])
def test_train_then_predict(tmp_path, cat_path, capsys, kind):
    model_path, out_path = tmp_path / "model", tmp_path / "out.parquet"
    assert main(["train", str(cat_path), "--model", kind, "-o", str(model_path)]) == 0
    printed = capsys.readouterr().out
    assert "scalar b_sm =" in printed and "chi2 scalar" in printed and "mag_w" in printed
    # the rows the selection kept and the early-stopping point
    m = load(model_path)
    assert f"of {m.metrics_['n_selected']} the selection kept" in printed
    stop = m.metrics_["early_stopping"]
    assert (f"early stopping: {stop['run']} of {stop['budget']} {stop['unit']} run, the best "
            f"{stop['stopped_at']} kept") in printed
    assert main(["predict", str(model_path), str(cat_path), "-o", str(out_path)]) == 0
    cat, out = read_catalogue(cat_path), read_catalogue(out_path)
    b = load(model_path).predict(cat)
    np.testing.assert_array_equal(out["b_sm_pred"], b)
    np.testing.assert_array_equal(out["b_sm"], b)
    np.testing.assert_allclose(out["chi_corr1"], cat["chi1"] - b * cat["psm11"] * cat["p1"])
    np.testing.assert_allclose(out["chi_corr2"], cat["chi2"] - b * cat["psm22"] * cat["p2"])
    assert set(out["mcal_type"]) == {"noshear", "1p", "1m", "2p", "2m"}
    assert np.isfinite(out["b_sm_pred"]).all()
    assert "simulation-mode" not in capsys.readouterr().err      # data mode: no chi_par


def test_bad_input(tmp_path, cat_path, capsys):
    assert main(["predict", str(tmp_path / "nope"), str(cat_path), "-o",
                 str(tmp_path / "o.parquet")]) == 2
    assert "nope" in capsys.readouterr().err
    (tmp_path / "junk").write_text("{}")
    assert main(["predict", str(tmp_path / "junk"), str(cat_path), "-o",
                 str(tmp_path / "o.parquet")]) == 2
    assert "not a bsm-ml model" in capsys.readouterr().err
    assert main(["train", str(cat_path), "--model", "gbt", "--features", "mag_w,chi_par",
                 "-o", str(tmp_path / "m")]) == 2
    assert "chi_par" in capsys.readouterr().err


def test_train_with_psf_sign_truth_on_several_catalogues(tmp_path, capsys):
    """--truth psf-sign: each catalogue's PSF-sign variants give the per-galaxy truth, so a
    simulation model may use chi_par; the truth is simulation-only."""
    from bsm_ml.testing import synthetic_catalogue
    paths = []
    for i in range(2):
        cat = synthetic_catalogue(np.random.default_rng(700 + i), 6, 300, b_true=1.2,
                                  variants=("rotation", "psf_sign"))
        paths.append(tmp_path / f"sim{i}.parquet")
        write_catalogue(cat, paths[-1])
    model_path = tmp_path / "model"
    assert main(["train", *map(str, paths), "--model", "gbt", "--mode", "simulation",
                 "--truth", "psf-sign", "-o", str(model_path)]) == 0
    model = load(model_path)
    assert model.metrics_["simulation_truth"] is True and "chi_par" in model.features_
    # Truth removes the shape noise: the scalar b_sm is 1.2 to about the variant noise.
    assert model.metrics_["b_sm_scalar"] == pytest.approx(1.2, abs=0.01)
    capsys.readouterr()
    # predict with it on a catalogue says that b depends on the galaxy's own chi_par.
    assert main(["predict", str(model_path), str(paths[1]), "-o",
                 str(tmp_path / "pred.parquet")]) == 0
    err = capsys.readouterr().err
    assert "simulation-mode model" in err and "chi_par" in err
    assert main(["train", str(paths[0]), "--model", "gbt", "--truth", "psf-sign",
                 "-o", str(model_path)]) != 0
    assert "--mode simulation" in capsys.readouterr().err


def test_train_passes_estimator_parameters(tmp_path, cat_path, capsys):
    model_path = tmp_path / "m.json"
    assert main(["train", str(cat_path), "--model", "gbt", "--param", "min_samples_leaf=500",
                 "--param", "max_leaf_nodes=4", "-o", str(model_path), "--card"]) == 0
    model = load(model_path)
    card = (tmp_path / "m.json.md").read_text()
    assert "min_samples_leaf=500" in card and "'min_samples_leaf': 500" in card
    assert model.data_hash_ in card and "chi2 scalar" in card
    assert model.get_params()["min_samples_leaf"] == 500
    assert model.get_params()["max_leaf_nodes"] == 4
    capsys.readouterr()
    assert main(["train", str(cat_path), "--model", "nn", "--param", "min_leaf=3", "-o",
                 str(tmp_path / "n")]) == 2
    assert "min_leaf" in capsys.readouterr().err


def test_predict_on_rows_without_finite_features_prints_undefined(tmp_path, cat_path, capsys):
    """A catalogue whose rows are all flagged (no finite features, e.g. an image that was not
    sky-subtracted): the mean b is undefined with the reason, not "nan"."""
    model_path = tmp_path / "model"
    assert main(["train", str(cat_path), "--model", "gbt", "--param", "max_iter=3",
                 "-o", str(model_path)]) == 0
    cat = read_catalogue(cat_path).iloc[:50].copy()
    cat["T_pix2"] = np.nan
    write_catalogue(cat, tmp_path / "flagged.parquet")
    capsys.readouterr()
    assert main(["predict", str(model_path), str(tmp_path / "flagged.parquet"), "-o",
                 str(tmp_path / "out.parquet")]) == 0
    printed = capsys.readouterr()
    assert "b mean undefined (no row has finite features); 50 rows NaN" in printed.out
    assert "nan" not in printed.out.replace("NaN", "") and "Mean of empty" not in printed.err


def test_train_on_a_catalogue_the_selection_empties_is_a_one_line_error(tmp_path, cat_path,
                                                                         capsys):
    """All rows flagged (e.g. an image that was not sky-subtracted): the error names the
    catalogue and the selection, not the estimator's "Found array with 0 sample(s)"."""
    cat = read_catalogue(cat_path).iloc[:200].copy()
    cat["flags"] = 1
    write_catalogue(cat, tmp_path / "flagged.parquet")
    assert main(["train", str(tmp_path / "flagged.parquet"), "--model", "gbt", "-o",
                 str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bsm-ml train: error: ") and "flagged.parquet: the selection" in err
    assert "keeps no 'noshear' row" in err and "\n" not in err
    assert not (tmp_path / "m.json").exists()


def test_predict_flags_corrected_chi_out_of_range(tmp_path, cat_path):
    """Rows the model's b takes beyond |chi_corr| = 1 get CHI_OUT_OF_RANGE; rows flagged only
    for an earlier chi_corr that the new b brings back within 1 lose it (docs/formats.md)."""
    from bsm_ml.catalog import FLAGS
    bit = FLAGS["CHI_OUT_OF_RANGE"]
    model_path = tmp_path / "model"
    assert main(["train", str(cat_path), "--model", "gbt", "--param", "max_iter=3",
                 "-o", str(model_path)]) == 0
    cat = read_catalogue(cat_path)
    cat["flags"] = 0
    # chi_corr1 = chi1 - b psm11 p1 = 0.9 + 0.5 b > 1 for any b > 0.2 (the model's b is ~1).
    wild = np.arange(len(cat)) % 97 == 0
    cat.loc[wild, "chi1"], cat.loc[wild, "chi2"] = 0.9, 0.0
    cat.loc[wild, "p1"] = -0.5 / cat.loc[wild, "psm11"]
    # flagged by an earlier b, but physical with any b: chi = chi_corr = 0 here
    stale = (np.arange(len(cat)) % 89 == 1) & ~wild
    cat.loc[stale, ["chi1", "chi2"]] = 0.0
    cat.loc[stale, ["p1", "p2"]] = 0.0
    cat.loc[stale, "flags"] = bit
    in_path, out_path = tmp_path / "in.parquet", tmp_path / "out.parquet"
    write_catalogue(cat, in_path)
    assert main(["predict", str(model_path), str(in_path), "-o", str(out_path)]) == 0
    out = read_catalogue(out_path)
    assert (out["b_sm_pred"][wild] > 0.2).all()
    corr = np.hypot(out["chi_corr1"], out["chi_corr2"]).to_numpy()
    raw = np.hypot(out["chi1"], out["chi2"]).to_numpy()
    assert (corr[wild] > 1).all()
    flagged = (out["flags"].to_numpy() & bit) != 0
    np.testing.assert_array_equal(flagged, (corr > 1) | (raw > 1))
    assert flagged[wild].all() and not flagged[stale].any()
    # The library gives a library user the same catalogue, flags included.
    from bsm_ml.surrogate import apply_model
    lib = apply_model(load(model_path), read_catalogue(in_path))
    pd.testing.assert_frame_equal(lib.reset_index(drop=True), out.reset_index(drop=True),
                                  check_dtype=False)
