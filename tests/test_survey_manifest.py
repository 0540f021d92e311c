"""Several survey exposures per invocation: ``bsm-ml metadetect --manifest`` (CSV or YAML, one
row per exposure; bsm_ml.survey.read_manifest), end to end on two exposures written by
``bsm-ml simulate --survey-products``; a bad exposure is reported at the end without stopping
the other, and a re-run resumes with the same settings only, and only the exposures whose
inputs (files' bytes, a row's values) are the ones their parts were made from."""

import os
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml
from astropy.io import fits

from bsm_ml.catalog import read_catalogue
from bsm_ml.cli import main
from bsm_ml.survey import ManifestError, read_manifest

TINY = {"setup": "euclid", "image_size": 64, "n_fields": 1, "layout": "random",
        "density_factor": 0.8, "variants": ["shear_sign"], "seed": 3, "wcs_rotation_deg": 30.0}
EIDS = ("f000000_gm_r0_pp", "f000000_gp_r0_pp")
HEADER = "image,weight,mask,psf,exposure_id,field_id"


def _row(eid, psf=None):
    # Paths relative to the manifest (in sim/), HDUs in the FILE[HDU] form.
    return (f"survey/{eid}_sci.fits,survey/{eid}_wht.fits[0],survey/{eid}_mask.fits,"
            f"{psf or f'survey/{eid}_psf.fits'},{eid},f000000")


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("manifest")
    (tmp / "c.yaml").write_text(yaml.safe_dump(TINY))
    assert main(["simulate", str(tmp / "c.yaml"), "-o", str(tmp / "sim"), "--no-progress",
                 "--survey-products"]) == 0
    assert main(["metadetect", str(tmp / "sim"), "-o", str(tmp / "layout"),
                 "--no-progress"]) == 0
    return tmp


def test_manifest_of_two_exposures_gives_the_project_layout_catalogue(sim, capsys):
    manifest = sim / "sim" / "night.csv"
    manifest.write_text("# two exposures of one field\n" + HEADER + "\n"
                        + "\n".join(_row(e) for e in EIDS) + "\n")
    out = sim / "cat"
    assert main(["metadetect", "--manifest", str(manifest), "--zp-key", "ZP", "--sigma-w", "0.2",
                 "-o", str(out), "--jobs", "2", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "pixel scale" in err and "ConstantPSF" in err           # each exposure's rules
    assert sorted(p.name for p in out.glob("part-*.parquet")) == \
        sorted(f"part-{e}.parquet" for e in EIDS)
    key = ["exposure_id", "mcal_type", "x", "y"]
    a = read_catalogue(sim / "layout").sort_values(key).reset_index(drop=True)
    b = read_catalogue(out).sort_values(key).reset_index(drop=True)
    assert len(a) == len(b) > 10
    np.testing.assert_array_equal(a["flags"], b["flags"])
    for col in ("x", "y", "chi_corr1", "chi_corr2", "snr_w", "mag_w"):
        np.testing.assert_allclose(b[col], a[col], rtol=1e-9, atol=1e-12, err_msg=col)
    # Done exposures are skipped; other settings are refused, not mixed in.
    assert main(["metadetect", "--manifest", str(manifest), "--zp-key", "ZP", "--sigma-w", "0.2",
                 "-o", str(out), "--no-progress"]) == 0
    assert "2 of 2 exposures already done" in capsys.readouterr().err
    assert main(["metadetect", "--manifest", str(manifest), "--zp-key", "ZP", "--sigma-w", "0.3",
                 "-o", str(out), "--no-progress"]) == 2
    assert "sigma_w: '0.2' -> '0.3'" in capsys.readouterr().err


def test_a_bad_exposure_is_reported_at_the_end_and_retried(sim, capsys):
    manifest = sim / "sim" / "bad.yaml"
    rows = [dict(zip(HEADER.split(","), _row(e).split(","))) for e in EIDS]
    for r in rows:
        r["zero_point"] = 30.0
    rows[0]["psf"] = "survey/missing_psf.fits"
    manifest.write_text(yaml.safe_dump({"exposures": rows}))
    out = sim / "cat_bad"
    assert main(["metadetect", "--manifest", str(manifest), "--sigma-w", "auto", "-o", str(out),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "1 of 2 exposure(s) failed" in err and "missing_psf.fits: no such PSF file" in err
    assert [p.name for p in out.glob("part-*.parquet")] == [f"part-{EIDS[1]}.parquet"]
    rows[0]["psf"] = f"survey/{EIDS[0]}_psf.fits"
    manifest.write_text(yaml.safe_dump(rows))                       # a plain list works too
    assert main(["metadetect", "--manifest", str(manifest), "--sigma-w", "auto", "-o", str(out),
                 "--no-progress"]) == 0
    assert "1 of 2 exposures already done" in capsys.readouterr().err
    assert len(list(out.glob("part-*.parquet"))) == 2


@pytest.mark.parametrize("text, match", [
    (HEADER + ",colour\nsci.fits,w.fits,,p.fits,a,f,red\n", r"line 2: unknown column\(s\) \['colour'\]"),
    ("image,weight,psf\n,w.fits,p.fits\n", "line 2: no image"),
    ("image,psf_pixel_scale\nsci.fits,-0.1\n", "line 2: column psf_pixel_scale must be a positive"),
    ("image,zero_point\nsci.fits,thirty\n", "line 2: column zero_point must be a number"),
    ("image\nsci.fits\nother/sci.fits\n", "line 3: exposure id 'sci' repeats line 2"),
    ("image,zp_key\nsci.fits,MAGZP\n", "line 2: column zp_key is also given for every exposure"),
    ("image\n", "lists no exposures"),
])
def test_manifest_mistakes_name_the_file_row_and_column(tmp_path, text, match):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(ManifestError, match=match):
        read_manifest(path, defaults={"zp_key": "ZP"})


def test_manifest_rows_resolve_paths_and_defaults(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("image,variance,psf,zero_point\nexp1.fits[SCI],exp1.fits[VAR],/abs/p.psf,"
                    "27.5\nexp2.fits,exp2_var.fits,exp2.psf,\n")
    a, b = read_manifest(path, defaults={"psf_pixel_scale": 0.05}, bad_bits=5)
    assert a.image == f"{tmp_path.resolve()}/exp1.fits[SCI]" and a.psf == "/abs/p.psf"
    assert (a.zero_point, b.zero_point, a.psf_pixel_scale, a.bad_bits) == (27.5, None, 0.05, 5)
    assert (a.exposure_id, b.exposure_id) == ("exp1", "exp2") and b.weight is None


def test_manifest_from_a_spreadsheet_export_is_read(tmp_path):
    # Before: the byte-order mark and CRLF line ends of a spreadsheet's CSV export made the
    # first column "\ufeffimage", an unknown column.
    path = tmp_path / "m.csv"
    path.write_bytes(b"\xef\xbb\xbfimage,weight\r\nexp1.fits,exp1_wht.fits\r\n")
    (row,) = read_manifest(path)
    assert row.image == f"{tmp_path.resolve()}/exp1.fits"
    assert row.weight == f"{tmp_path.resolve()}/exp1_wht.fits" and row.exposure_id == "exp1"


def test_manifest_with_per_exposure_options_on_the_command_line_is_refused(sim, capsys):
    manifest = sim / "sim" / "night.csv"
    manifest.write_text(HEADER + "\n" + _row(EIDS[0]) + "\n")
    assert main(["metadetect", "--manifest", str(manifest), "--psf", "p.fits",
                 "-o", str(sim / "x")]) == 2
    assert "--psf: give them per exposure in the manifest" in capsys.readouterr().err


# Re-runs check each exposure's inputs against the record in its part (bsm_ml.metadetect
# .fingerprint): a part made from other files or values is not resumed silently.

@pytest.fixture(scope="module")
def night(sim, tmp_path_factory):
    """The two exposures' survey files, a manifest with a zero point per row, and the
    catalogue of a first run; each test works on a copy (which moves the files: the record
    compares bytes, not paths)."""
    d = tmp_path_factory.mktemp("night")
    shutil.copytree(sim / "sim" / "survey", d / "survey")
    (d / "night.csv").write_text(_night_csv([30.0, 30.0]))
    assert _run_night(d) == 0
    return d


def _night_csv(zero_points):
    return (HEADER + ",zero_point\n"
            + "\n".join(f"{_row(e)},{zp}" for e, zp in zip(EIDS, zero_points)) + "\n")


def _run_night(d, *extra):
    return main(["metadetect", "--manifest", str(d / "night.csv"), "--sigma-w", "0.2",
                 "-o", str(d / "cat"), "--no-progress", *extra])


def _copy(night, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(night, d)
    return d


def _snapshot(d):
    """(bytes, mtime) of every part."""
    return {p.name: (p.read_bytes(), os.stat(p).st_mtime_ns)
            for p in sorted((d / "cat").glob("part-*.parquet"))}


def _touch_header(path, hdu=0):
    """Change a FITS file's bytes, not its pixels (a new header card)."""
    with fits.open(path, mode="update") as h:
        h[hdu].header["REPROC"] = (2, "a new version of this file")


def test_unchanged_inputs_resume_with_no_work_and_identical_parts(night, tmp_path, capsys):
    """Each part records its inputs (docs/formats.md 2); the copied files have the recorded
    bytes under other paths, so the re-run does nothing and the parts stay as they were."""
    import hashlib
    import json

    import pyarrow.parquet as pq

    d = _copy(night, tmp_path)
    record = json.loads(pq.read_metadata(d / "cat" / f"part-{EIDS[0]}.parquet")
                        .metadata[b"bsm_ml.inputs"])
    psf = d / "survey" / f"{EIDS[0]}_psf.fits"
    assert record["files"]["psf"]["sha256"] == hashlib.sha256(psf.read_bytes()).hexdigest()
    assert record["files"]["psf"]["size"] == psf.stat().st_size
    assert record["files"]["psf"]["path"] == str(night.resolve() / "survey" / psf.name)
    assert record["files"]["weight"]["hdu"] == 0 and record["values"]["zero_point"] == 30.0
    before = _snapshot(d)
    capsys.readouterr()
    assert _run_night(d) == 0
    out = capsys.readouterr()
    assert "2 of 2 exposures already done" in out.err and "wrote 0 exposure" in out.out
    assert _snapshot(d) == before


@pytest.mark.parametrize("suffix, role", [("psf", "PSF file"), ("wht", "weight file"),
                                          ("sci", "image file"), ("mask", "mask file")])
def test_a_changed_file_is_refused_naming_the_exposure(night, tmp_path, capsys, suffix, role):
    d = _copy(night, tmp_path)
    before = _snapshot(d)
    _touch_header(d / "survey" / f"{EIDS[0]}_{suffix}.fits")
    capsys.readouterr()
    assert _run_night(d) == 2
    (line,) = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert f"{EIDS[0]}: {role} {EIDS[0]}_{suffix}.fits changed (sha256 " in line
    assert f"remove {d / 'cat' / f'part-{EIDS[0]}.parquet'} to redo it" in line
    assert "--redo-changed" in line and EIDS[1] not in line
    assert _snapshot(d) == before                                   # nothing mixed in


def test_a_changed_zero_point_in_a_row_is_refused(night, tmp_path, capsys):
    d = _copy(night, tmp_path)
    (d / "night.csv").write_text(_night_csv([30.0, 29.0]))
    capsys.readouterr()
    assert _run_night(d) == 2
    err = capsys.readouterr().err
    assert f"{EIDS[1]}: zero_point 30.0 -> 29.0 since its part was written" in err
    assert EIDS[0] not in err


def test_redo_changed_replaces_exactly_the_changed_part(night, tmp_path, capsys):
    d = _copy(night, tmp_path)
    before = _snapshot(d)
    old = read_catalogue(d / "cat" / f"part-{EIDS[1]}.parquet")
    (d / "night.csv").write_text(_night_csv([30.0, 29.0]))
    capsys.readouterr()
    assert _run_night(d, "--redo-changed") == 0
    err = capsys.readouterr().err
    assert f"{EIDS[1]}: zero_point 30.0 -> 29.0 since its part was written; redoing it" in err
    after = _snapshot(d)
    assert after[f"part-{EIDS[0]}.parquet"] == before[f"part-{EIDS[0]}.parquet"]
    assert after[f"part-{EIDS[1]}.parquet"] != before[f"part-{EIDS[1]}.parquet"]
    assert not list((d / "cat").glob(".*.tmp"))
    new = read_catalogue(d / "cat" / f"part-{EIDS[1]}.parquet")
    # mag = ZP - 2.5 log10(flux): the same rows, 1 mag brighter zero point -> 1 mag fainter.
    assert len(new) == len(old) > 0 and (new.zero_point == 29.0).all()
    zp_columns = ["mag", "mag_w", "zero_point"]
    for col in ("mag", "mag_w"):
        np.testing.assert_allclose(new[col], old[col] - 1.0, rtol=0, atol=1e-12, err_msg=col)
    pd.testing.assert_frame_equal(new.drop(columns=zp_columns), old.drop(columns=zp_columns),
                                  check_exact=True)
    assert _run_night(d) == 0                      # the new record: resumed, nothing redone
    assert _snapshot(d) == after


def test_parts_without_an_inputs_record_are_resumed_with_a_note(night, tmp_path, capsys):
    """A part written before parts recorded their inputs cannot be checked: it is resumed
    (not redone, not refused), and one line says so."""
    import pyarrow.parquet as pq

    d = _copy(night, tmp_path)
    part = d / "cat" / f"part-{EIDS[0]}.parquet"
    table = pq.read_table(part)
    meta = {k: v for k, v in table.schema.metadata.items() if k != b"bsm_ml.inputs"}
    pq.write_table(table.replace_schema_metadata(meta), part)     # as the older code wrote it
    _touch_header(d / "survey" / f"{EIDS[0]}_psf.fits")          # cannot be seen
    before = _snapshot(d)
    capsys.readouterr()
    assert _run_night(d) == 0
    err = capsys.readouterr().err
    assert (f"1 part(s) (part-{EIDS[0]}.parquet) were written without a record of their "
            f"inputs") in err and "cannot be checked; resuming them as they are" in err
    assert _snapshot(d) == before


def test_status_lists_the_exposures_whose_files_changed(night, tmp_path, capsys):
    d = _copy(night, tmp_path)
    _touch_header(d / "survey" / f"{EIDS[0]}_psf.fits")
    argv = ["status", str(d / "cat"), "--inputs", str(d / "night.csv")]
    assert main(argv) == 0
    assert "2 of 2 parts done, complete" in capsys.readouterr().out   # names only: cheap
    assert main([*argv, "--check-inputs"]) == 0
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if "changed" in ln]
    assert f"{EIDS[0]} (PSF file {EIDS[0]}_psf.fits changed (sha256 " in line
    assert EIDS[1] not in line


def test_a_finished_exposure_whose_files_are_gone_is_resumed_with_a_note(night, tmp_path,
                                                                         capsys):
    """Inputs archived or deleted after processing: nothing to mix with, so the part is kept
    (a note says it cannot be checked); its row's values are still compared."""
    d = _copy(night, tmp_path)
    before = _snapshot(d)
    (d / "survey" / f"{EIDS[0]}_wht.fits").unlink()
    capsys.readouterr()
    assert _run_night(d) == 0
    err = capsys.readouterr().err
    assert f"{EIDS[0]}: {d.resolve() / 'survey' / EIDS[0]}_wht.fits no longer exist(s)" in err
    assert "cannot be checked against them; resuming it as it is" in err
    assert _snapshot(d) == before
    (d / "night.csv").write_text(_night_csv([29.0, 29.0]))
    assert _run_night(d) == 2
    lines = capsys.readouterr().err.splitlines()
    assert "the inputs of 2 exposures changed" in lines[0]
    assert [ln.strip() for ln in lines[1:]] == [
        f"{e}: zero_point 30.0 -> 29.0 since its part was written" for e in EIDS]
