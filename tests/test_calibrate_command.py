"""``bsm-ml bias`` and ``bsm-ml boost`` end to end on synthetic Parquet catalogues."""

import json

import numpy as np
import pandas as pd
import pytest

from bsm_ml import cli
from bsm_ml.calibrate import Selection, bias, boost
from bsm_ml.catalog import write_catalogue
from bsm_ml.testing import synthetic_catalogue


@pytest.fixture
def main(monkeypatch):
    """cli.main with only the calibrate verbs (other stages' modules are not needed here)."""
    monkeypatch.setattr(cli, "COMMANDS", {k: v for k, v in cli.COMMANDS.items()
                                          if k in ("bias", "boost")})
    return cli.main


@pytest.fixture(scope="module")
def catalogue():
    return synthetic_catalogue(np.random.default_rng(30), 12, 200, m_true=0.01, b_true=1.2,
                               psf_e=(0.03, 0.02))


def test_bias_verb(main, catalogue, tmp_path, capsys):
    path = tmp_path / "cat.parquet"
    write_catalogue(catalogue, path)
    out = tmp_path / "bias.json"
    assert main(["bias", str(path), "--json", str(out), "--n-boot", "50", "--seed", "3",
                 "--boost", "1.2", "--mag-max", "24"]) == 0
    printed = capsys.readouterr().out
    assert "m1" in printed and "c2" in printed and "N = " in printed
    d = json.loads(out.read_text())
    assert {"m1", "m1_err", "m2", "m", "m_err", "c1", "c1_err", "c2", "c2_err", "c_psf1",
            "c_psf2", "R", "N", "n_fields", "selection", "catalogue"} <= set(d)
    assert d["m2"] is None                             # shear along g1 only: strict JSON null
    ref = bias(catalogue, b=1.2, selection=Selection(mag_max=24), n_boot=50,
               rng=np.random.default_rng(3))
    assert d["m1"] == pytest.approx(ref.m1, rel=1e-12)
    assert d["c1_err"] == pytest.approx(ref.c1_err, rel=1e-12)
    assert d["N"] == ref.N and d["selection"]["mag_max"] == 24


def test_boost_verb_on_a_partitioned_directory(main, catalogue, tmp_path, capsys):
    directory = tmp_path / "cat.parquet"
    directory.mkdir()
    exposures = catalogue.exposure_id.unique()
    for i, part in enumerate(np.array_split(exposures, 3)):
        write_catalogue(catalogue[catalogue.exposure_id.isin(part)],
                        directory / f"part-{i}.parquet")
    out = tmp_path / "boost.json"
    assert main(["boost", str(directory), "--json", str(out), "--n-boot", "50",
                 "--bins", "mag_w:3", "--bins", "r_half_arcsec:2"]) == 0
    assert "b_sm =" in capsys.readouterr().out
    d = json.loads(out.read_text())
    assert {"b_sm", "b_sm_err", "b_sm_1", "b_sm_2", "c_b0", "c_b1", "c_bsm", "c_bsm_err",
            "c_psf_bsm", "n", "bins"} <= set(d)
    ref = boost(catalogue, n_boot=50, rng=np.random.default_rng(0))
    assert d["b_sm"] == pytest.approx(ref.b_sm, rel=1e-10) and abs(d["b_sm"] - 1.2) < 0.02
    bins = pd.read_csv(tmp_path / "boost_bins.csv")
    assert bins["column"].tolist() == ["mag_w"] * 3 + ["r_half_arcsec"] * 2
    assert len(d["bins"]) == 5 and {"b_sm", "b_sm_err", "c1_b0", "c1_bsm"} <= set(bins.columns)


def test_bad_input_gives_a_clear_error(main, catalogue, tmp_path, capsys):
    path = tmp_path / "broken.parquet"
    catalogue.drop(columns=["psm11", "mag_w"]).to_parquet(path)
    assert main(["bias", str(path)]) == 2
    err = capsys.readouterr().err
    assert "psm11" in err and "mag_w" in err and str(path) in err
    good = tmp_path / "good.parquet"
    write_catalogue(catalogue, good)
    assert main(["boost", str(good), "--mag-min", "26", "--mag-max", "27"]) == 2
    assert "keeps no 'noshear' row" in capsys.readouterr().err
    assert main(["boost", str(good), "--bins", "nope:3"]) == 2
    assert "nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["boost", str(good), "--bins", "mag_w"])
    assert main(["bias", str(tmp_path / "missing.parquet")]) == 2


def test_undefined_statistics_print_and_serialise_with_their_reason(main, tmp_path, capsys):
    """One patch (here 1000" on a 90" field): no error can be estimated; the table says
    "undefined (one patch)" and the JSON has null with the reason under "reasons"."""
    cat = synthetic_catalogue(np.random.default_rng(31), 1, 400, b_true=1.2)
    path = tmp_path / "one.parquet"
    write_catalogue(cat, path)
    out = tmp_path / "bias.json"
    one_patch = ["--n-boot", "20", "--patch-arcsec", "1000"]
    assert main(["bias", str(path), "--json", str(out)] + one_patch) == 0
    printed = capsys.readouterr()
    assert "+- undefined (one patch)" in printed.out and "nan" not in printed.out.lower()
    assert "warning: " in printed.err and "error undefined for m1: one patch" in printed.err
    assert "--patch-arcsec" in printed.err                 # the way to an error
    assert "warnings.warn" not in printed.err and "bias(" not in printed.err
    d = json.loads(out.read_text())
    assert d["m_err"] is None and d["reasons"]["m_err"] == "one patch"
    assert d["m2"] is None and d["reasons"]["m2"] == "no +g/-g variants along g2"
    out = tmp_path / "boost.json"
    assert main(["boost", str(path), "--json", str(out), "--bins", "mag_w:2"] + one_patch) == 0
    printed = capsys.readouterr()
    assert "b_sm = " in printed.out and "+- undefined (one patch)" in printed.out
    assert "+- 0.0000" not in printed.out and "warning: " in printed.err
    d = json.loads(out.read_text())
    assert d["b_sm_err"] is None and d["reasons"]["b_sm_err"] == "one patch"
    bins = pd.read_csv(tmp_path / "boost_bins.csv")
    assert {"reliable", "unreliable_reason", "R11_b1", "R22_b1"} <= set(bins.columns)


def test_one_field_gets_jackknife_errors_over_automatic_patches(main, tmp_path, capsys):
    """A catalogue of one field: by default a delete-one jackknife over about 25 patches, the
    patch size printed; --patch-arcsec sets it, --errors bootstrap switches the estimator."""
    cat = synthetic_catalogue(np.random.default_rng(31), 1, 400, b_true=1.2)
    path = tmp_path / "one.parquet"
    write_catalogue(cat, path)
    out = tmp_path / "bias.json"
    for verb in ("bias", "boost"):
        assert main([verb, str(path), "--json", str(out)]) == 0
        printed = capsys.readouterr()
        assert "delete-one jackknife over 25 patches of 18 arcsec (automatic for one field)" \
            in printed.out and "undefined (one" not in printed.out
        d = json.loads(out.read_text())
        assert d["error_method"] == "jackknife" and d["n_fields"] == 25
        assert (d["m1_err"] if verb == "bias" else d["b_sm_err"]) > 0
    assert main(["bias", str(path), "--json", str(out), "--patch-arcsec", "20"]) == 0
    d = json.loads(out.read_text())
    assert d["m1_err"] > 0 and d["resampling"] == "patches of 20 arcsec"
    assert d["error_method"] == "jackknife"
    assert main(["bias", str(path), "--json", str(out), "--errors", "bootstrap",
                 "--n-boot", "30"]) == 0
    d = json.loads(out.read_text())
    assert d["error_method"] == "bootstrap" and d["m1_err"] > 0 and d["n_boot"] == 30
    assert "30 bootstrap resamples of patches of 18 arcsec" in capsys.readouterr().out
    assert main(["bias", str(path), "--n-patches", "1"]) == 2
    assert "--n-patches" in capsys.readouterr().err
    assert main(["bias", str(path), "--patch-arcsec", "-1"]) == 2
    assert "--patch-arcsec" in capsys.readouterr().err
