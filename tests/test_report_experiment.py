"""Experiments end to end: simulate -> MetaDetection -> m, c, b_sm, resumable per field."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from bsm_ml.report.experiment import (
    Experiment,
    analyse,
    load_experiment,
    run_experiment,
    write_results,
)

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT_DIR = ROOT / "training" / "experiments"

TINY = {
    "name": "tiny",
    # 3 x 3 galaxies, +-g and +-eps_PSF: the smallest run with m, c_psf and b_sm defined.
    "sim": {"setup": "euclid", "layout": "grid", "image_size": 300, "psf_e1": 0.1,
            "variants": ["shear_sign", "psf_sign"], "n_fields": 2, "seed": 3,
            "shear_angle_deg": [0.0]},  # all along g1: m1 defined in every resample
    "bins": {"mag_w": 2},
    "selection": {"mag_ramp": 0.2, "snr_ramp": 0.2},
    "n_boot": 50,
}
RAMPS = ["--mag-ramp", "0.2", "--snr-ramp", "0.2"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny experiment run once: (experiment, run, directory)."""
    tmp_path = tmp_path_factory.mktemp("tiny")
    exp = Experiment.from_dict(TINY)
    return exp, run_experiment(exp, run_dir=tmp_path / "run", progress=False), tmp_path


def test_tiny_experiment_runs_resumes_and_reports_errors(tiny):
    exp, run, tmp_path = tiny
    assert run.cpu_s > 0
    parts = sorted((tmp_path / "run" / "all").glob("part-*.parquet"))
    assert len(parts) == 2
    assert sorted(p.name for p in (tmp_path / "run" / "reduced" / "tiny" / "all").iterdir()) == [
        "f000000.parquet", "f000001.parquet"]
    # A re-run finds every field done and does no work.
    again = run_experiment(exp, run_dir=tmp_path / "run", resume=True, progress=False)
    assert again.cpu_s == 0.0 and again.resumed == 2
    assert run.recorded_cpu_seconds() > 0
    assert again.recorded_cpu_seconds() == pytest.approx(run.recorded_cpu_seconds())
    table, binned, slopes = analyse(exp, run)
    row = table.iloc[0]
    for key in ("b_sm", "b0_c1", "b1_c1", "bsm_c1", "b0_m", "bsm_m"):
        assert np.isfinite(row[key]) and np.isfinite(row[f"{key}_err"]) and row[f"{key}_err"] > 0
    # eps_PSF = +-0.1 along e1: the uncorrected PSF-induced additive bias (from the PSF-sign
    # difference) is positive and significant; KSB removes most of it.
    assert row["b0_c_psf1"] > 5 * row["b0_c_psf1_err"]
    assert abs(row["b1_c_psf1"]) < 0.5 * row["b0_c_psf1"]
    assert set(binned) == {"mag_w"} and len(binned["mag_w"]) == 2
    files = write_results(exp, table, binned, tmp_path / "out", quick=False, cpu_s=1.0,
                          command="test")
    assert all(f.exists() for f in files)


def _cli_json(tmp_path, name, *args) -> dict:
    from bsm_ml.cli import main

    out = tmp_path / f"{name}.json"
    assert main([*args, "--n-boot", "40", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    d.pop("catalogue")
    return d


def test_bias_and_boost_of_reduced_tables_equal_those_of_the_catalogues(tiny, tmp_path):
    """The experiment's reduced per-field tables give exactly (==) the numbers of its
    catalogues, for the stored chi_corr, a scalar boost and the boost estimate."""
    _, _, run_tmp = tiny
    cats, fields = str(run_tmp / "run" / "all"), str(run_tmp / "run" / "reduced" / "tiny" / "all")
    for verb, extra in (("bias", []), ("bias", ["--boost", "1.2"]), ("boost", [])):
        from_cats = _cli_json(tmp_path, "c", verb, cats, *RAMPS, *extra)
        from_fields = _cli_json(tmp_path, "f", verb, fields, *extra)
        assert from_cats == from_fields, verb
        assert from_cats["n_fields"] == 2
    # Selection options on reduced tables must be the ones they were made with.
    assert _cli_json(tmp_path, "f", "bias", fields, *RAMPS) == _cli_json(tmp_path, "g", "bias",
                                                                           fields)
    from bsm_ml.cli import main
    assert main(["bias", fields, "--mag-ramp", "0.3", "--n-boot", "10"]) == 2
    assert main(["boost", fields, "--bins", "mag_w:2", "--n-boot", "10"]) == 2


def test_resume_skips_reduced_fields_and_checks_their_code_and_settings(tiny, tmp_path,
                                                                        monkeypatch):
    """The reduced tables alone (no catalogues: another machine) let a run resume; tables of
    other settings or another code version are refused unless mixing is allowed."""
    import shutil

    from bsm_ml.report import experiment

    exp, first, run_tmp = tiny
    fields = tmp_path / "fields"
    shutil.copytree(run_tmp / "run" / "reduced" / "tiny", fields)
    kw = dict(run_dir=tmp_path / "run", fields_dir=fields, catalogues=False, progress=False)
    with pytest.raises(ValueError, match="--resume continues from them"):
        run_experiment(exp, **kw)
    again = run_experiment(exp, resume=True, **kw)
    assert again.cpu_s == 0.0 and again.resumed == 2 and not again.notes
    from bsm_ml.status import status
    prog = status(tmp_path / "run", fields_dir=fields)    # finds experiment.yaml in the run
    assert (prog.done, prog.expected, prog.rows) == (2, 2, 0)
    table, binned, _ = analyse(exp, again)
    reference, _, _ = analyse(exp, first)
    # Without the catalogues the bins are left out, with a note; the rest is identical.
    assert binned == {} and "bins of ['mag_w'] left out" in again.notes[-1]
    pd.testing.assert_frame_equal(table, reference)
    other = Experiment.from_dict({**TINY, "sim": {**TINY["sim"], "psf_e1": 0.11}})
    with pytest.raises(ValueError, match="made by other code or settings.*other settings"):
        run_experiment(other, resume=True, **kw)
    mixed = run_experiment(other, resume=True, allow_mixed=True, **kw)
    assert mixed.resumed == 2 and "--allow-mixed" in mixed.notes[0]
    monkeypatch.setattr(experiment, "SCIENCE_VERSION", experiment.SCIENCE_VERSION + 1)
    with pytest.raises(ValueError, match="made with {'bsm_ml': '.*', 'science': 1}"):
        run_experiment(exp, resume=True, **kw)


def test_reduced_field_tables_are_small(tiny):
    """10,000 fields of the round-Airy grid must stay under ~20 MB, i.e. 2 kB per field; this
    field has 4 variant classes (+-g, +-eps_PSF), twice the sums of a round-Airy grid field."""
    _, run, _ = tiny
    sizes = [f.stat().st_size for f in run.reduced["all"]]
    assert max(sizes) < 2000, sizes


def test_scan_with_a_reference_gives_paired_changes_and_tolerances(tmp_path):
    """A PSF-model ellipticity error Delta e1 = +0.01 (same galaxies and noise as the reference
    Delta e1 = 0): the correction subtracts too much leakage along e1, so c1 falls, and the
    paired error of that change is far below the error of c1 itself."""
    spec = {**TINY, "name": "tiny_scan", "bins": {},
            "sim": {**TINY["sim"], "psf_e1": 0.05},
            "scan": {"key": "psf_model_delta_e1", "values": [0.0, 0.01]},
            "reference": 0.0, "tolerances": {"c1": 7.6e-5}}
    exp = Experiment.from_dict(spec)
    table, _, slopes = analyse(exp, run_experiment(exp, run_dir=tmp_path / "run",
                                                   catalogues=False, progress=False))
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
    # The library has no default experiments directory: a bare name needs one.
    with pytest.raises(FileNotFoundError, match="--experiments-dir"):
        load_experiment("round_airy_grid")
    assert load_experiment("round_airy_grid", EXPERIMENT_DIR).name == "round_airy_grid"


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted(EXPERIMENT_DIR.glob("*.yaml")),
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


def test_binned_plot_marks_unreliable_bins_instead_of_dropping_them(tmp_path, monkeypatch):
    """A bin with reliable = False (response below the floor: m = -23.1 in the demo) is drawn
    as an open marker clipped to the reliable bins' range and named in the legend."""
    import pandas as pd

    from bsm_ml.report import plots

    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)
    n = 4
    table = pd.DataFrame({"label": "all", "mean": np.arange(n, dtype=float),
                          "b_sm": 1.0, "b_sm_err": 0.01, "c1_b0": 1e-3, "c1_b0_err": 1e-4,
                          "c1_b1": 1e-4, "c1_b1_err": 1e-4, "c1_bscalar": 0.0,
                          "c1_bscalar_err": 1e-4, "m_bsm": [-23.1, 1e-3, -2e-3, 5e-4],
                          "m_bsm_err": [0.2, 1e-3, 1e-3, 1e-3],
                          "reliable": [False, True, True, True]})
    plots.plot_binned(table, "mag_w", tmp_path / "bins.png")
    ax = figures[0].axes[2]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("unreliable" in s for s in labels)
    drawn = np.concatenate([line.get_xdata() for line in ax.get_lines()
                            if len(line.get_xdata())])
    assert 0.0 in drawn                                    # the unreliable bin is on the plot
    lo, hi = ax.get_ylim()
    assert lo > -1 and hi < 1                              # clipped, the others stay visible


def test_cli_prints_undefined_errors_as_undefined_with_the_reason(tiny, tmp_path, capsys):
    """One field: the bootstrap errors of m and c are undefined; the printed summary says
    "undefined" (never nan) and the report keeps the reason for each."""
    import shutil

    from bsm_ml.cli import main

    _, _, run_tmp = tiny
    fields = tmp_path / "fields" / "all"
    fields.mkdir(parents=True)
    shutil.copy(run_tmp / "run" / "reduced" / "tiny" / "all" / "f000000.parquet", fields)
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump({**TINY, "sim": {**TINY["sim"], "n_fields": 1}}))
    assert main(["experiment", str(spec), "--no-catalogues", "--resume", "--run-dir",
                 str(tmp_path / "run"), "--fields-dir", str(tmp_path / "fields"),
                 "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    summary = out.split("CPU time of the fields")[0]
    assert "undefined" in summary and "nan" not in summary.lower()
    assert "0 s in this call (1 field(s) resumed" in out
    row = json.loads((tmp_path / "out" / "tiny.json").read_text())["results"][0]
    assert row["b0_m_err"] is None
    assert "b0_m_err: one field" in row["reasons"]
