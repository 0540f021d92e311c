"""``bsm-ml simulate`` end to end: files, resumption, reproducibility, parallelism, bad input."""

import os

import numpy as np
import pandas as pd
import pytest
import yaml

from bsm_ml.cli import main
from bsm_ml.exposure import read_exposure
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.runner import default_config_path

TINY = {"setup": "euclid", "image_size": 64, "n_fields": 2, "layout": "random",
        "density_factor": 0.3, "variants": ["shear_sign"], "psf_e1": {"uniform": [-0.05, 0.05]},
        "noise_factor": [1.0, 2.0], "seed": 7}


def _write_config(tmp_path, name="c.yaml", **kw):
    path = tmp_path / name
    path.write_text(yaml.safe_dump({**TINY, **kw}))
    return path


def _run(*argv):
    return main(["simulate", *map(str, argv), "--no-progress"])


def _files(d):
    return sorted(p.name for p in d.iterdir() if p.suffix == ".fits")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim")
    cfg = _write_config(tmp)
    assert _run(cfg, "-o", tmp / "a") == 0
    return tmp, cfg


def test_end_to_end_outputs(run_dir):
    tmp, _ = run_dir
    out = tmp / "a"
    names = _files(out)
    assert names == sorted(f"f00000{i}_g{s}_r0_pp.fits" for i in (0, 1) for s in "pm")
    resolved = yaml.safe_load((out / "config_resolved.yaml").read_text())
    assert [f["noise_factor"] for f in resolved["fields"]] == [1.0, 2.0]
    e1 = [f["psf_e1"] for f in resolved["fields"]]
    assert all(-0.05 <= v <= 0.05 for v in e1) and e1[0] != e1[1]
    truth = pd.read_parquet(out / "truth.parquet")
    n = 0
    for name in names:
        e = read_exposure(out / name)
        assert e.meta["exposure_id"] == name[:-5]
        field = resolved["fields"][int(e.meta["field_id"][1:])]
        assert e.meta["seed"] == field["seed"]
        assert e.meta["true_psf_e1"] == pytest.approx(field["psf_e1"])
        assert e.meta["sigma_w_arcsec"] == 0.2
        rows = truth[truth.exposure_id == e.meta["exposure_id"]]
        assert (rows.field_id == e.meta["field_id"]).all()
        np.testing.assert_array_equal(rows["x"].to_numpy(), e.truth["x"].to_numpy())
        n += len(e.truth)
    assert len(truth) == n > 0
    for c in ("x", "y", "mag", "flux", "r_half_arcsec", "sersic_n", "e1_int", "e2_int"):
        assert c in truth.columns


def test_rerun_skips_finished_exposures(run_dir, tmp_path):
    tmp, cfg = run_dir
    out = tmp / "a"
    before = {n: os.stat(out / n).st_mtime_ns for n in _files(out)}
    victim = _files(out)[1]
    content = (out / victim).read_bytes()
    (out / victim).unlink()
    assert _run(cfg, "-o", out) == 0
    after = {n: os.stat(out / n).st_mtime_ns for n in _files(out)}
    assert set(after) == set(before)
    assert all(after[n] == before[n] for n in before if n != victim)
    assert (out / victim).read_bytes() == content            # redone identically
    # A different config into the same directory is refused.
    other = _write_config(tmp_path, seed=8)
    assert _run(other, "-o", out) == 2


def test_directory_from_before_a_new_key_is_resumed_if_the_key_keeps_its_default(run_dir,
                                                                                tmp_path):
    """A config_resolved.yaml written before a key existed (here: the key removed from it)
    matches a run that leaves the key at its default, and not one that sets it."""
    import shutil

    tmp, cfg = run_dir
    out = tmp_path / "old"
    shutil.copytree(tmp / "a", out)
    resolved = yaml.safe_load((out / "config_resolved.yaml").read_text())
    assert resolved["config"]["fft_wrap_tolerance"] is None
    del resolved["config"]["fft_wrap_tolerance"]
    for field in resolved["fields"]:
        del field["fft_wrap_tolerance"]
    (out / "config_resolved.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))
    before = {n: os.stat(out / n).st_mtime_ns for n in _files(out)}
    assert _run(cfg, "-o", out) == 0
    assert {n: os.stat(out / n).st_mtime_ns for n in _files(out)} == before
    assert _run(_write_config(tmp_path, fft_wrap_tolerance=1e-4), "-o", out) == 2


def test_same_seed_identical_different_seed_differs_jobs_independent(run_dir, tmp_path):
    tmp, cfg = run_dir
    assert _run(cfg, "-o", tmp_path / "b", "--jobs", "2") == 0
    a, b = tmp / "a", tmp_path / "b"
    assert _files(a) == _files(b)
    for n in _files(a):
        assert (a / n).read_bytes() == (b / n).read_bytes()
    assert (a / "config_resolved.yaml").read_text() == (b / "config_resolved.yaml").read_text()
    other = _write_config(tmp_path, seed=8, n_fields=1)
    assert _run(other, "-o", tmp_path / "c") == 0
    n = _files(tmp_path / "c")[0]
    assert read_exposure(tmp_path / "c" / n).image.tolist() != read_exposure(a / n).image.tolist()


def test_field_does_not_depend_on_n_fields(run_dir, tmp_path):
    tmp, _ = run_dir
    one = _write_config(tmp_path, n_fields=1, psf_e1=0.01, noise_factor=1.0)
    two = _write_config(tmp_path, "d.yaml", n_fields=3, psf_e1=0.01, noise_factor=1.0)
    assert _run(one, "-o", tmp_path / "one") == 0 and _run(two, "-o", tmp_path / "two") == 0
    n = "f000000_gp_r0_pp.fits"
    assert (tmp_path / "one" / n).read_bytes() == (tmp_path / "two" / n).read_bytes()


@pytest.mark.parametrize("change, message", [
    ({"setup": "hubble"}, "setup"),
    ({"image_size": -5}, "image_size"),
    ({"grid_spacing_arcsec": -1.0}, "grid_spacing_arcsec"),
    ({"noise_factor": 0}, "noise_factor"),
    ({"psf_e1": {"gamma": [1, 2]}}, "psf_e1"),
    ({"shear": [0.01, 1.5]}, "shear"),
    ({"variants": ["shear_sign", "mirror"]}, "variants"),
    ({"colour": "red"}, "colour"),
    ({"faint_mag_limit": 40}, "faint_mag_limit"),
    ({"n_fields": 100_000_000}, "n_fields"),  # refused at once, not resolved field by field
])
def test_bad_config_gives_clear_error(tmp_path, capsys, change, message):
    cfg = _write_config(tmp_path, **change)
    with pytest.raises(ValueError, match=message):
        SimConfig.from_yaml(cfg)
    assert _run(cfg, "-o", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_corrupt_exposure_file_is_reported(run_dir, tmp_path, capsys):
    tmp, cfg = run_dir
    out = tmp_path / "copy"
    assert _run(cfg, "-o", out) == 0
    bad = out / _files(out)[0]
    bad.write_bytes(b"SIMPLE  = garbage" + b"\0" * 100)
    assert _run(cfg, "-o", out) == 2
    assert bad.name in capsys.readouterr().err


def test_default_config_is_shipped_and_valid(tmp_path, capsys):
    cfg = SimConfig.from_yaml(default_config_path())
    assert cfg.setup == "euclid" and cfg.n_fields >= 1
    assert _run("--default", _write_config(tmp_path), "-o", tmp_path / "x") == 2
    assert "not both" in capsys.readouterr().err
    assert _run(tmp_path / "missing.yaml", "-o", tmp_path / "x") == 2
    assert "missing.yaml" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["simulate"])                                   # -o is required
