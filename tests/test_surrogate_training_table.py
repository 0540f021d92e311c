"""The training table a model ships with (bsm_ml.surrogate.training_table, docs/formats.md
3.1): the rows the fit used, read by ``bsm-ml compare --sim-train`` in place of the model's
training catalogue.

The reference is the catalogue the table came from: the comparison on the table must give the
numbers of the comparison on the catalogue (independently computed from the catalogue's own
columns by compare's catalogue path), and a table of another model, schema or with a column
missing must be refused with one line naming the file.
"""

import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bsm_ml.catalog import write_catalogue
from bsm_ml.cli import main
from bsm_ml.surrogate import GBTBoost, load, save, training_sample
from bsm_ml.surrogate.training_table import (
    METADATA_KEY,
    TrainingTableError,
    is_training_table,
    read_training_table,
    write_training_table,
)
from bsm_ml.testing import boost_catalogue, observed_catalogue
from bsm_ml.validate import compare_models

FEATURES = ("mag_w", "r_half_arcsec", "psf_r2_arcsec2", "abs_chi_perp")


def quick_gbt(mode="data", features=FEATURES, seed=0):
    return GBTBoost(mode=mode, features=features, max_iter=20, learning_rate=0.3,
                    n_iter_no_change=5, min_samples_leaf=300, random_state=seed)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A simulation catalogue with per-galaxy truth, a simulation-mode model (chi_par among its
    features) trained on it and saved, and its training table."""
    root = tmp_path_factory.mktemp("table")
    sim = boost_catalogue(np.random.default_rng(5), 6000, truth_noise=0.01)[0]
    # empty field ids fall back to the exposure (compare's error units); one field's worth
    sim.loc[sim["exposure_id"] == sim["exposure_id"].iloc[0], "field_id"] = ""
    model = quick_gbt("simulation", FEATURES + ("chi_par",)).fit_catalogue(sim)
    save(model, root / "sim.json")
    n = write_training_table(root / "sim.train.parquet", model, sim)
    return sim, model, root, n


def test_table_holds_the_rows_of_the_fit(trained):
    sim, model, root, n = trained
    table = read_training_table(root / "sim.train.parquet")
    X, y, w, _ = training_sample(sim, features=model.features_)
    assert n == len(X) == len(table.X) == model.metrics_["n_train"]
    np.testing.assert_array_equal(table.X.to_numpy(), X.to_numpy())
    np.testing.assert_array_equal(table.y, y)
    np.testing.assert_array_equal(table.sample_weight, w)
    assert list(table.X.columns) == list(model.features_)
    assert table.meta["model_content_sha256"] == load(root / "sim.json").content_sha256_
    # the group is the field, or the exposure where the field is empty
    rows = sim[(sim["mcal_type"] == "noshear")]
    assert set(table.group) <= set(rows["field_id"]) | set(rows["exposure_id"])
    assert "" not in set(table.group)
    assert is_training_table(root / "sim.train.parquet")


@pytest.mark.parametrize("data_model", [False, True])
def test_compare_on_the_table_equals_compare_on_the_catalogue(trained, data_model):
    """Every number of the report (per-bin deltas and errors, the overall, bins' and global
    p-values) is that of the catalogue it came from, to rounding (the table stores y = t / s,
    so t = y s differs from t by an ulp)."""
    sim, model, root, _ = trained
    model = load(root / "sim.json")
    data = observed_catalogue(np.random.default_rng(6), 4000)
    model_d = quick_gbt().fit_catalogue(data) if data_model else None
    kw = dict(n_mc=500, n_boot=10, seed=3)
    ref = compare_models(model_d, model, data, sim_catalogue=sim, **kw)
    got = compare_models(model_d, model, data,
                         sim_catalogue=read_training_table(root / "sim.train.parquet"), **kw)
    assert ref.error_method == got.error_method == "catalogues"
    assert got.n_sim == ref.n_sim > 0
    for col in ("b_data", "b_sim", "b_sim_err", "delta", "delta_err", "dof", "p_adj", "mde"):
        np.testing.assert_allclose(got.table[col], ref.table[col], rtol=1e-9, atol=1e-15,
                                   err_msg=col)
    for name in ("p_value", "p_bins", "p_global", "statistic", "smooth_chi2"):
        assert getattr(got, name) == pytest.approx(getattr(ref, name), rel=1e-9), name
    assert not any("data hash" in n for n in got.notes + ref.notes)


def test_a_truth_fitted_model_on_a_catalogue_points_to_its_table(trained):
    """A catalogue without the truth columns cannot give the targets of a model fitted against
    the simulation truth: the note that the data hash differs then says which file does."""
    sim, _, root, _ = trained
    model = load(root / "sim.json")
    data = observed_catalogue(np.random.default_rng(8), 2000)
    half = sim.iloc[: len(sim) // 2]
    plain = compare_models(None, model, data, sim_catalogue=half, n_mc=200, n_boot=10)
    no_truth = half.drop(columns=["chi_round1", "chi_round2"])
    truth = compare_models(None, model, data, sim_catalogue=no_truth, n_mc=200, n_boot=10)
    note = [n for n in truth.notes if "data hash" in n]
    assert len(note) == 1 and "--training-table" in note[0]
    assert any("data hash" in n for n in plain.notes)
    assert not any("--training-table" in n for n in plain.notes)


def test_another_models_table_is_refused(trained, tmp_path):
    sim, model, root, _ = trained
    other = quick_gbt("simulation", FEATURES + ("chi_par",), seed=1).fit_catalogue(sim)
    save(other, tmp_path / "other.json")
    data = observed_catalogue(np.random.default_rng(7), 2000)
    table = read_training_table(root / "sim.train.parquet")
    with pytest.raises(TrainingTableError, match=r"sim\.train\.parquet: training table of the "
                                                 r"model with content hash"):
        compare_models(None, load(tmp_path / "other.json"), data, sim_catalogue=table,
                       n_mc=200)
    with pytest.raises(TrainingTableError, match="no content hash"):
        compare_models(None, quick_gbt("simulation", FEATURES + ("chi_par",)).fit_catalogue(sim),
                       data, sim_catalogue=table, n_mc=200)
    with pytest.raises(ValueError, match="do not reproduce the model's data hash"):
        write_training_table(tmp_path / "x.parquet", load(tmp_path / "other.json"),
                             sim.iloc[: len(sim) // 2])


def rewrite(src, dst, *, meta=None, drop=None, scale=None):
    """Copy a table with its metadata changed, a column dropped or a column scaled."""
    pf = pq.ParquetFile(src)
    table = pf.read()
    old = json.loads(pf.metadata.metadata[METADATA_KEY.encode()])
    if drop:
        table = table.drop_columns([drop])
    if scale:
        i = table.column_names.index(scale)
        table = table.set_column(i, scale, pa.array(table.column(scale).to_numpy() * 1.001))
    with pq.ParquetWriter(dst, table.schema) as writer:
        writer.write_table(table)
        writer.add_key_value_metadata({METADATA_KEY: json.dumps({**old, **(meta or {})})})


@pytest.mark.parametrize("change, match", [
    (dict(meta={"version": 2}), r"schema and version \('bsm-training-table', 2\)"),
    (dict(meta={"schema": "bsm-reduced"}), "schema and version"),
    (dict(drop="sample_weight"), r"without column\(s\) \['sample_weight'\]"),
    (dict(drop="chi_par"), r"without column\(s\) \['chi_par'\]"),
    (dict(scale="y"), "do not reproduce the recorded data hash"),
    (dict(meta={"n_rows": 3}), "rows, the metadata says 3"),
])
def test_bad_tables_are_clear_errors(trained, tmp_path, change, match):
    _, _, root, _ = trained
    bad = tmp_path / "bad.parquet"
    rewrite(root / "sim.train.parquet", bad, **change)
    with pytest.raises(TrainingTableError, match=match) as err:
        read_training_table(bad)
    assert str(err.value).startswith(f"{bad}: ") and "\n" not in str(err.value)


def test_cli_train_writes_it_and_compare_reads_it(tmp_path, capsys):
    sim = boost_catalogue(np.random.default_rng(8), 4000)[0]
    data = observed_catalogue(np.random.default_rng(9), 3000)
    for name, cat in (("sim", sim), ("data", data)):
        write_catalogue(cat, tmp_path / f"{name}.parquet")
    params = ["--features", ",".join(FEATURES), "--param", "max_iter=20", "--param",
              "min_samples_leaf=300"]
    for name in ("sim", "data"):
        extra = ["--training-table", str(tmp_path / "sim.train.parquet"), "--card"] \
            if name == "sim" else []
        assert main(["train", str(tmp_path / f"{name}.parquet"), "--model", "gbt", *params,
                     "-o", str(tmp_path / f"{name}.json"), *extra]) == 0
    printed = capsys.readouterr().out
    assert "training table -> " in printed and "bytes)" in printed
    assert "sim.train.parquet" in (tmp_path / "sim.json.md").read_text()
    base = ["compare", str(tmp_path / "data.json"), str(tmp_path / "sim.json"),
            str(tmp_path / "data.parquet"), "--n-boot", "10", "--sim-train"]
    outs = []
    for train in ("sim.parquet", "sim.train.parquet"):
        assert main(base + [str(tmp_path / train)]) == 0
        outs.append(capsys.readouterr().out)
    assert "errors: catalogues" in outs[1] and "data hash" not in outs[1]
    # the printed report and table are the same, to the printed digits
    assert outs[0] == outs[1]
    # another model's table: one line naming the file
    assert main(["compare", str(tmp_path / "data.json"), str(tmp_path / "data.json"),
                 str(tmp_path / "data.parquet"), "--sim-train",
                 str(tmp_path / "sim.train.parquet")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bsm-ml compare: error: ") and "sim.train.parquet: training table " \
        "of the model with content hash" in err and "\n" not in err


def test_a_catalogue_is_not_a_table(tmp_path):
    cat = boost_catalogue(np.random.default_rng(10), 200)[0]
    write_catalogue(cat, tmp_path / "cat.parquet")
    assert not is_training_table(tmp_path / "cat.parquet")
    assert not is_training_table(tmp_path)
    with pytest.raises(TrainingTableError, match="not a training table"):
        read_training_table(tmp_path / "cat.parquet")
    pd.DataFrame({"a": [1.0]}).to_parquet(tmp_path / "x.parquet")
    assert not is_training_table(tmp_path / "x.parquet")
