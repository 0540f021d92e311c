"""Experiments end to end: simulate -> MetaDetection -> m, c, b_sm, resumable per field."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from bsm_ml.report.experiment import (
    EXPERIMENT_DIR,
    Experiment,
    analyse,
    load_experiment,
    run_experiment,
    write_results,
)

ROOT = Path(__file__).resolve().parents[1]

TINY = {
    "name": "tiny",
    "sim": {"setup": "euclid", "layout": "grid", "image_size": 400, "psf_e1": 0.1,
            "variants": ["shear_sign", "rotation", "psf_sign"], "n_fields": 2, "seed": 3,
            "shear_angle_deg": [0.0]},  # all along g1: m1 defined in every resample
    "bins": {"mag_w": 2},
    "n_boot": 50,
}


def test_tiny_experiment_runs_resumes_and_reports_errors(tmp_path):
    exp = Experiment.from_dict(TINY)
    dirs = run_experiment(exp, run_dir=tmp_path / "run", progress=False)
    assert dirs.pop("_cpu_s") > 0
    parts = sorted((tmp_path / "run" / "all").glob("part-*.parquet"))
    assert len(parts) == 2
    # A re-run finds every field done and does no work.
    again = run_experiment(exp, run_dir=tmp_path / "run", progress=False)
    assert again.pop("_cpu_s") == 0.0
    from bsm_ml.report.experiment import recorded_cpu_seconds
    assert recorded_cpu_seconds(dirs) > 0
    table, binned, slopes = analyse(exp, dirs)
    row = table.iloc[0]
    for key in ("b_sm", "b0_c1", "b1_c1", "bsm_c1", "b0_m", "bsm_m"):
        assert np.isfinite(row[key]) and np.isfinite(row[f"{key}_err"]) and row[f"{key}_err"] > 0
    # eps_PSF = +-0.1 along e1: the uncorrected PSF-induced additive bias (from the PSF-sign
    # difference) is positive and significant; KSB removes most of it.
    assert row["b0_c_psf1"] > 5 * row["b0_c_psf1_err"]
    assert abs(row["b1_c_psf1"]) < 0.5 * row["b0_c_psf1"]
    files = write_results(exp, table, binned, tmp_path / "out", quick=False, cpu_s=1.0,
                          command="test")
    assert all(f.exists() for f in files)


def test_scan_with_a_reference_gives_paired_changes_and_tolerances(tmp_path):
    """A PSF-model ellipticity error Delta e1 = +0.01 (same galaxies and noise as the reference
    Delta e1 = 0): the correction subtracts too much leakage along e1, so c1 falls, and the
    paired error of that change is far below the error of c1 itself."""
    spec = {**TINY, "name": "tiny_scan", "bins": {},
            "sim": {**TINY["sim"], "psf_e1": 0.05},
            "scan": {"key": "psf_model_delta_e1", "values": [0.0, 0.01]},
            "reference": 0.0, "tolerances": {"c1": 7.6e-5}}
    exp = Experiment.from_dict(spec)
    dirs = run_experiment(exp, run_dir=tmp_path / "run", progress=False)
    dirs.pop("_cpu_s")
    table, _, slopes = analyse(exp, dirs)
    moved = table.iloc[1]
    assert table.iloc[0]["d_b1_c1"] == 0.0
    assert moved["d_b1_c1"] < -5 * moved["d_b1_c1_err"]
    assert moved["d_b1_c1_err"] < 0.2 * moved["b1_c1_err"]
    row = slopes[(slopes.b == "b1") & (slopes.estimate == "c1")].iloc[0]
    assert row["slope"] == pytest.approx(moved["d_b1_c1"] / 0.01)
    assert row["tolerance"] == pytest.approx(7.6e-5 / abs(row["slope"]))
    files = write_results(exp, table, {}, tmp_path / "out", quick=False, cpu_s=1.0,
                          command="test", slopes=slopes)
    import json
    meta = json.loads(files[1].read_text())
    assert meta["reference"] == 0.0 and len(meta["slopes"]) == len(slopes)
    with pytest.raises(ValueError, match="reference"):
        Experiment.from_dict({**spec, "reference": 0.5})


def test_bad_experiment_keys_are_named(tmp_path):
    with pytest.raises(ValueError, match="unknown key"):
        Experiment.from_dict({**TINY, "scna": {}})
    with pytest.raises(ValueError, match="setup"):
        Experiment.from_dict({**TINY, "sim": {**TINY["sim"], "setup": "hubble"}})
    with pytest.raises(FileNotFoundError, match="no such experiment"):
        load_experiment(tmp_path / "nope.yaml")


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted((ROOT / EXPERIMENT_DIR).glob("*.yaml")),
                         ids=lambda p: p.stem)
def test_every_experiment_runs_at_quick_size(path, tmp_path, monkeypatch):
    """Each experiment at --quick size, end to end, finite numbers with errors."""
    from bsm_ml.cli import main

    monkeypatch.chdir(ROOT)
    spec = yaml.safe_load(path.read_text())
    out = tmp_path / "figures"
    args = ["experiment", str(path), "--quick", "--jobs", "2", "--out", str(out)]
    if spec.get("kind") != "single_galaxy":
        args += ["--run-dir", str(tmp_path / "run")]
    assert main(args) == 0
    import pandas as pd
    table = pd.read_csv(next(out.glob("*.csv")))
    numeric = table.select_dtypes("number")
    assert len(table) > 0 and np.isfinite(numeric.to_numpy()).any()
    for col in [c for c in numeric.columns if c.endswith("_err")]:
        assert (numeric[col].dropna() >= 0).all()
