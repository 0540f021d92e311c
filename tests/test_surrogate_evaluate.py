"""Held-out evaluation of per-row boosts against a scalar (bsm_ml.surrogate.evaluate)."""

import numpy as np
import pytest

from bsm_ml.calibrate import Selection, select
from bsm_ml.surrogate.evaluate import evaluate_boosts
from synthetic import expected_response, synthetic_catalogue


def _b_true(props):
    return 1.0 + 0.2 * (props["mag_w"] - 22.5)   # 0.6 .. 1.6 over the magnitude range


@pytest.fixture(scope="module")
def held_out():
    cat = synthetic_catalogue(np.random.default_rng(11), n_fields=24, n_per_field=300,
                              b_true=_b_true, psf_e=(0.08, -0.04), m_true=0.0)
    b_true = np.nan_to_num(_b_true({"mag_w": cat["mag_w"].to_numpy()}))
    overall, binned = evaluate_boosts(cat, {"scalar": 1.0, "true": b_true},
                                      bins={"mag_w": 5, "r_half_arcsec": 4}, n_boot=200,
                                      seed=3)
    return cat, overall, binned


def test_the_true_boost_leaves_no_pattern_and_the_scalar_does(held_out):
    cat, overall, binned = held_out
    mag = binned[binned["column"] == "mag_w"]
    true, scalar = mag[mag["b"] == "true"], mag[mag["b"] == "scalar"]
    assert (true["dof"] == 10).all()
    assert true["p_chi2"].iloc[0] > 1e-3
    assert scalar["p_chi2"].iloc[0] < 1e-6
    # The true boost nulls c_psf overall within 3 sigma.
    t = overall.set_index("b").loc["true"]
    assert abs(t["c_psf1"]) < 3 * t["c_psf1_err"] and abs(t["c_psf2"]) < 3 * t["c_psf2_err"]


def test_binned_leakage_of_the_scalar_matches_the_model(held_out):
    # Independent computation from the model of synthetic.py: in a bin, the scalar b leaves
    # c_psf,a = <(b_true - b) P^sm_aa p_a> / R over the bin's selected noshear rows (+e PSF).
    cat, _, binned = held_out
    rows = binned[(binned["column"] == "mag_w") & (binned["b"] == "scalar")]
    ns = select(cat, Selection()) & (cat["mcal_type"] == "noshear").to_numpy() & (
        cat["psf_sign"] == 1).to_numpy()
    sub = cat[ns]
    lead = (_b_true({"mag_w": sub["mag_w"].to_numpy()}) - 1.0) * sub["psm11"] * sub["p1"]
    edges = np.r_[-np.inf, rows["hi"].to_numpy()[:-1], np.inf]
    idx = np.searchsorted(edges[1:-1], sub["mag_w"].to_numpy(), side="right")
    expected = lead.groupby(idx).mean().to_numpy() / expected_response()
    assert np.all(np.abs(rows["c_psf1"].to_numpy() - expected) < 3 * rows["c_psf1_err"] + 1e-5)


def test_changes_are_paired(held_out):
    _, overall, _ = held_out
    t = overall.set_index("b").loc["true"]
    # The boost does not respond to shear: m is unchanged, and the paired error of the change
    # is far below the error of m itself (shape noise cancels).
    assert abs(t["d_m"]) < 3 * t["d_m_err"] + 1e-12
    assert t["d_m_err"] < 0.2 * t["m_err"]
    assert overall.set_index("b").loc["scalar", "d_c_psf1"] == 0.0


def test_bad_boosts_are_named():
    cat = synthetic_catalogue(np.random.default_rng(2), n_fields=4, n_per_field=50)
    with pytest.raises(ValueError, match="'model'.*shape"):
        evaluate_boosts(cat, {"model": np.ones(3)}, bins={})
    with pytest.raises(ValueError, match="'model'.*non-finite"):
        evaluate_boosts(cat, {"model": np.full(len(cat), np.nan)}, bins={})


def test_evaluate_command_writes_tables_and_figure(tmp_path, capsys):
    import json

    from bsm_ml.catalog import write_catalogue
    from bsm_ml.cli import main
    train = synthetic_catalogue(np.random.default_rng(21), n_fields=8, n_per_field=300,
                                b_true=_b_true, psf_e=(0.08, -0.04))
    test = synthetic_catalogue(np.random.default_rng(22), n_fields=8, n_per_field=300,
                               b_true=_b_true, psf_e=(0.08, -0.04))
    write_catalogue(train, tmp_path / "train.parquet")
    write_catalogue(test, tmp_path / "test.parquet")
    model = tmp_path / "gbt.json"
    assert main(["train", str(tmp_path / "train.parquet"), "--model", "gbt", "--features",
                 "mag_w,r_half_arcsec", "-o", str(model)]) == 0
    out = tmp_path / "eval"
    assert main(["evaluate", str(tmp_path / "test.parquet"), str(model), "--bins",
                 "mag_w:4,psf_chi_abs:1", "--n-boot", "50", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "c_psf over the bins" in printed and "gbt" in printed
    meta = json.loads((out / "evaluate.json").read_text())
    assert [r["b"] for r in meta["overall"]][1] == "gbt"
    assert (out / "evaluate.png").stat().st_size > 0
    assert main(["evaluate", str(tmp_path / "test.parquet"), str(model), "--bins",
                 "mag_w"]) == 2
    assert "COLUMN:N_BINS" in capsys.readouterr().err
