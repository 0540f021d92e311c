"""Several survey exposures per invocation: ``bsm-ml metadetect --manifest`` (CSV or YAML, one
row per exposure; bsm_ml.survey.read_manifest), end to end on two exposures written by
``bsm-ml simulate --survey-products``; a bad exposure is reported at the end without stopping
the other, and a re-run resumes with the same settings only."""

import numpy as np
import pytest
import yaml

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
