"""Survey products in (bsm_ml/survey.py, metadetect --image): the round trip from simulate's
survey-style files, explicit zero point / PSF scale / weight width, mask bits, bad exposures."""

import numpy as np
import pytest
import yaml
from astropy.io import fits

from bsm_ml.catalog import read_catalogue
from bsm_ml.cli import main
from bsm_ml.exposure import ExposureError
from bsm_ml.survey import SurveyInputs, bad_pixel_mask, read_survey_exposure

TINY = {"setup": "euclid", "image_size": 64, "n_fields": 1, "layout": "random",
        "density_factor": 0.8, "variants": ["shear_sign"], "seed": 3, "wcs_rotation_deg": 30.0}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("survey")
    cfg = tmp / "c.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    assert main(["simulate", str(cfg), "-o", str(tmp / "sim"), "--no-progress",
                 "--survey-products"]) == 0
    return tmp


def _survey_args(d, eid):
    s = d / "sim" / "survey"
    return ["--image", f"{s}/{eid}_sci.fits", "--weight", f"{s}/{eid}_wht.fits[0]",
            "--mask", f"{s}/{eid}_mask.fits", "--psf", f"{s}/{eid}_psf.fits",
            "--zp-key", "ZP", "--sigma-w", "0.2"]


@pytest.fixture(scope="module")
def both(sim):
    """The catalogues of the project layout and of the survey files of the same exposures."""
    assert main(["metadetect", str(sim / "sim"), "-o", str(sim / "cat_layout")]) == 0
    layout = read_catalogue(sim / "cat_layout")
    for eid in sorted(layout.exposure_id.unique()):
        assert main(["metadetect", *_survey_args(sim, eid), "--exposure-id", eid,
                     "--field-id", "f000000", "-o", str(sim / "cat_survey")]) == 0
    return layout, read_catalogue(sim / "cat_survey")


def test_survey_files_give_the_project_layout_catalogue(both):
    layout, survey = both
    assert layout.exposure_id.nunique() == 2 and len(layout) > 10
    key = ["exposure_id", "mcal_type", "x", "y"]
    a = layout.sort_values(key).reset_index(drop=True)
    b = survey.sort_values(key).reset_index(drop=True)
    assert len(a) == len(b)
    np.testing.assert_array_equal(a["flags"], b["flags"])
    # Identical up to the rounding of variance -> 1 / weight -> variance (1 ulp).
    for col in ("x", "y", "chi1", "chi2", "chi_corr1", "chi_corr2", "snr_w", "mag_w", "ra",
                "dec", "chi_corr1_sky", "chi_corr2_sky"):
        np.testing.assert_allclose(b[col], a[col], rtol=1e-9, atol=1e-12, err_msg=col)
    # Observed data carry no truth; the sky columns exist and are finite.
    assert b.true_g1.isna().all() and np.isfinite(b.ra).all()


def test_image_run_resumes_only_the_same_inputs(sim, tmp_path, capsys):
    """``--image`` re-runs into one catalogue: the same files and options resume; a changed
    PSF file or zero point is refused naming the exposure; --redo-changed redoes it."""
    import shutil

    eid = "f000000_gp_r0_pp"
    shutil.copytree(sim / "sim" / "survey", tmp_path / "sim" / "survey")
    args = [*_survey_args(tmp_path, eid), "-o", str(tmp_path / "cat"), "--no-progress"]
    part = tmp_path / "cat" / f"part-{eid}_sci.parquet"
    assert main(["metadetect", *args]) == 0
    first = part.read_bytes()
    assert main(["metadetect", *args]) == 0 and part.read_bytes() == first
    assert "already done" in capsys.readouterr().err
    with fits.open(tmp_path / "sim" / "survey" / f"{eid}_psf.fits", mode="update") as h:
        h[0].header["REPROC"] = 2
    assert main(["metadetect", *args]) == 2
    err = capsys.readouterr().err
    assert f"{eid}_sci: PSF file {eid}_psf.fits changed (sha256 " in err
    assert f"remove {part} to redo it, or pass --redo-changed" in err
    zp = args.index("--zp-key")
    other_zp = args[:zp] + ["--zero-point", "30"] + args[zp + 2:]
    assert main(["metadetect", *other_zp, "--redo-changed"]) == 0
    err = capsys.readouterr().err
    assert "zero_point None -> 30.0; zp_key 'ZP' -> None" in err and "redoing it" in err
    assert part.read_bytes() != first
    assert main(["metadetect", *other_zp]) == 0                      # recorded: resumed


def test_sky_columns_rotate_with_the_wcs(both):
    cat = both[0]
    ok = cat[(cat["flags"] == 0) & (cat.mcal_type == "noshear")]
    # North up, east left, turned by t = 30 degrees: J = R(-t) diag(-1, 1) in (u, v), i.e. a
    # mirror (chi -> conj chi) and a rotation by -t (spin 2: chi -> chi exp(-2it)).
    t = np.deg2rad(30.0)
    c = ok.chi_corr1.to_numpy() - 1j * ok.chi_corr2.to_numpy()
    expect = c * np.exp(-2j * t)
    np.testing.assert_allclose(ok.chi_corr1_sky, expect.real, atol=1e-6)
    np.testing.assert_allclose(ok.chi_corr2_sky, expect.imag, atol=1e-6)


def _files(tmp_path, psf_scale=0.02, psf_header=True, zp=30.0, mask=None, mask_header=None,
           psf=None):
    img = np.zeros((60, 60))
    fits.PrimaryHDU(img, header=fits.Header({"PIXSCALE": 0.1, "MAGZP": zp})).writeto(
        tmp_path / "sci.fits", overwrite=True)
    fits.PrimaryHDU(np.ones((60, 60))).writeto(tmp_path / "wht.fits", overwrite=True)
    if psf is None:
        y, x = np.mgrid[0:25, 0:25] - 12
        psf = np.exp(-(x**2 + y**2) / (2 * 3.0**2))        # peak-normalised
    h = fits.Header({"PIXSCALE": psf_scale}) if psf_header else fits.Header()
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(psf, header=h, name="PSF")]).writeto(
        tmp_path / "psf.fits", overwrite=True)
    if mask is not None:
        fits.PrimaryHDU(mask, header=fits.Header(mask_header or {})).writeto(
            tmp_path / "mask.fits", overwrite=True)
    return SurveyInputs(image=str(tmp_path / "sci.fits"), weight=str(tmp_path / "wht.fits"),
                        psf=str(tmp_path / "psf.fits[PSF]"), zp_key="MAGZP",
                        mask=None if mask is None else str(tmp_path / "mask.fits"))


def test_reads_and_states_every_rule(tmp_path):
    e, notes = read_survey_exposure(_files(tmp_path))
    assert e.zero_point == 30.0 and e.pixel_scale == 0.1 and e.psf_pixel_scale == 0.02
    assert abs(e.psf_image.sum() - 1) < 1e-12 and e.exposure_id == "sci"
    text = " ".join(notes)
    assert "ConstantPSF at 0.02 arcsec" in text and "from header PIXSCALE" in text
    assert "rescaled to unit sum (its sum was 56.5" in text      # 2 pi 3^2 of the peak-1 PSF


def test_psf_as_psfex_file_or_table(tmp_path):
    from bsm_ml.psfmodel import PSFExModel, PSFTable, write_psf_table, write_psfex
    inputs = _files(tmp_path)
    constant = read_survey_exposure(inputs)[0].psf_image
    # A degree-0 PSFEx model of the same PSF, 5x oversampled (PSF_SAMP 0.2 image pixels).
    write_psfex(tmp_path / "m.psf", constant[None], poly_zero=(30.5, 30.5),
                poly_scale=(60.0, 60.0), psf_samp=0.2, degree=0)
    inputs.psf = str(tmp_path / "m.psf")
    e, notes = read_survey_exposure(inputs)
    assert isinstance(e.psf_model, PSFExModel) and "PSFExModel" in " ".join(notes)
    np.testing.assert_allclose(e.psf_pixel_scale, 0.02)
    np.testing.assert_allclose(e.psf_image, constant, atol=1e-6)   # stored as float32
    write_psf_table(tmp_path / "t.fits", [constant, constant], [(10.0, 10.0), (50.0, 50.0)],
                    0.02)
    inputs.psf = str(tmp_path / "t.fits")
    assert isinstance(read_survey_exposure(inputs)[0].psf_model, PSFTable)


def test_psfex_model_of_another_image_is_refused_or_noted(tmp_path):
    """PSFEx's POLZERO +- POLSCAL / 2 is the range of its stars, inside the image it was
    fitted on: a box beside this 60 x 60 image (another chip, a cutout's full-image frame) is
    an error; a box much larger than the image is printed, not silent."""
    from bsm_ml.psfmodel import write_psfex
    inputs = _files(tmp_path)
    basis = read_survey_exposure(inputs)[0].psf_image[None]
    inputs.psf = str(tmp_path / "m.psf")
    for zero, scale, outcome in (((30.5, 30.5), (60.0, 60.0), None),
                                 ((1030.5, 30.5), (60.0, 60.0), "error"),
                                 ((1024.5, 2048.5), (2048.0, 4096.0), "note")):
        write_psfex(inputs.psf, basis, poly_zero=zero, poly_scale=scale, psf_samp=0.2, degree=0)
        if outcome == "error":
            with pytest.raises(ExposureError, match=r"m.psf: the PSF model's validity box x in "
                               r"\[999.5, 1059.5\], y in \[-0.5, 59.5\] .* does not overlap the image "
                               r".*sci.fits\[0\] \(60 x 60 pixels\)"):
                read_survey_exposure(inputs)
            continue
        beyond = [n for n in read_survey_exposure(inputs)[1] if "extends beyond" in n]
        assert len(beyond) == (outcome == "note")


@pytest.mark.parametrize("change, match", [
    (dict(zp_key=None), r"--zero-point and --zp-key \(a manifest's columns zero_point, zp_key"),
    (dict(zp_key="NOPE"), r"sci.fits\[0\] \(--zp-key\): header has no NOPE"),
    (dict(weight=None), r"--weight .* --variance \(a manifest's columns weight, variance\)"),
    (dict(psf=None), r"--psf \(a manifest's column psf\) is required"),
    (dict(psf="nowhere.psf"), "nowhere.psf: no such PSF file"),
    (dict(bad_bits=4), "--bad-bits needs --mask"),
    (dict(image="nowhere.fits"), "nowhere.fits: no such file"),
    (dict(image="IMG[3]"), r"no HDU 3"),
])
def test_missing_or_bad_options_are_named(tmp_path, change, match):
    inputs = _files(tmp_path)
    for k, v in change.items():
        if k == "image" and v == "IMG[3]":
            v = inputs.image + "[3]"
        setattr(inputs, k, v)
    with pytest.raises(ValueError, match=match):
        read_survey_exposure(inputs)


def test_psf_without_pixscale_is_an_error_unless_given(tmp_path):
    inputs = _files(tmp_path, psf_header=False)
    with pytest.raises(ValueError, match=r"psf.fits.*PIXSCALE"):
        read_survey_exposure(inputs)
    inputs.psf_pixel_scale = 0.02
    assert read_survey_exposure(inputs)[0].psf_pixel_scale == 0.02
    inputs = _files(tmp_path)                        # header 0.02, option 0.04: refused
    inputs.psf_pixel_scale = 0.04
    with pytest.raises(ExposureError, match="gives 0.02 arcsec per PSF pixel, --psf-pixel"):
        read_survey_exposure(inputs)


def test_string_zero_point_names_the_key(tmp_path):
    inputs = _files(tmp_path, zp="thirty")
    with pytest.raises(ExposureError, match="MAGZP must be a finite number"):
        read_survey_exposure(inputs)


def test_mask_bits_default_skips_named_informational_planes(tmp_path):
    mask = np.zeros((60, 60), np.int32)
    mask[:, 10] = 1          # BAD
    mask[20:30, 20:30] = 32  # DETECTED (informational)
    hdr = {"MP_BAD": 0, "MP_DETECTED": 5}
    e, notes = read_survey_exposure(_files(tmp_path, mask=mask, mask_header=hdr))
    assert (e.mask != 0).sum() == 60 and (e.mask[:, 10] != 0).all()
    assert "informational" in " ".join(notes)
    inputs = _files(tmp_path, mask=mask, mask_header=hdr)
    inputs.bad_bits = 0x21
    assert (read_survey_exposure(inputs)[0].mask != 0).sum() == 60 + 100 - 0
    bad, _ = bad_pixel_mask(mask, fits.Header(), None, "m")   # no plane names: every bit
    assert bad.sum() == 160


def test_mask_all_set_is_no_usable_pixels(tmp_path):
    inputs = _files(tmp_path, mask=np.ones((60, 60), np.int32))
    with pytest.raises(ExposureError, match=r"sci.fits\[0\]: no usable pixels"):
        read_survey_exposure(inputs)


def test_mask_of_another_shape_is_an_error(tmp_path):
    inputs = _files(tmp_path, mask=np.zeros((60, 59), np.int32))
    with pytest.raises(ExposureError, match=r"mask.fits\[0\]: MASK shape \(60, 59\) differs"):
        read_survey_exposure(inputs)


def test_float_mask_is_read_only_if_it_holds_integers(tmp_path):
    """A float mask of whole numbers is the bit mask it encodes; one with fractions (a weight
    map given as the mask) is refused, never truncated to 'all good'."""
    mask = np.zeros((60, 60), np.float32)
    mask[:, 7] = 3.0
    exposure, _ = read_survey_exposure(_files(tmp_path, mask=mask))
    assert (exposure.mask != 0).sum() == 60 and (exposure.mask[:, 7] != 0).all()
    weight_like = np.full((60, 60), 0.04, np.float32)
    with pytest.raises(ExposureError, match=r"mask.fits\[0\]: a bit mask must hold integers; "
                       r"this float32 HDU has 3600 non-integer .* \(first 0.04 at row 0, "
                       r"column 0\): is it a weight or variance map\?"):
        read_survey_exposure(_files(tmp_path, mask=weight_like))


def test_nan_variance_under_the_mask_is_no_data_and_outside_it_an_error(tmp_path):
    """LSST-style NO_DATA pixels are NaN in the image and the variance: under the mask they
    are pixels without data (like a NaN science pixel there); outside it, an error."""
    mask = np.zeros((60, 60), np.int32)
    mask[:, 7] = 1
    inputs = _files(tmp_path, mask=mask)
    variance = np.ones((60, 60))
    variance[:, 7] = np.nan
    fits.PrimaryHDU(variance).writeto(tmp_path / "var.fits")
    inputs.weight, inputs.variance = None, str(tmp_path / "var.fits")
    exposure, _ = read_survey_exposure(inputs)
    assert (exposure.mask != 0).sum() == 60 and np.all(np.isfinite(exposure.variance))
    inputs.mask = None
    with pytest.raises(ExposureError, match=r"var.fits\[0\]: VARIANCE has 60 negative or "
                       r"non-finite pixels outside the mask \(first at row 0, column 7\)"):
        read_survey_exposure(inputs)


def test_one_bad_exposure_does_not_stop_the_others(sim, tmp_path, capsys):
    d = tmp_path / "exps"
    d.mkdir()
    good = sorted((sim / "sim").glob("*.fits"))
    for f in good:
        (d / f.name).write_bytes(f.read_bytes())
    data = good[0].read_bytes()
    (d / "broken.fits").write_bytes(data[: len(data) // 2])
    out = tmp_path / "cat"
    assert main(["metadetect", str(d), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "1 of 3 exposure(s) failed" in err and "broken.fits" in err
    parts = sorted(p.name for p in out.glob("*.parquet"))
    assert parts == sorted(f"part-{f.stem}.parquet" for f in good)


def test_exposure_without_weight_width_is_refused(sim, tmp_path, capsys):
    src = sorted((sim / "sim").glob("*.fits"))[0]
    with fits.open(src) as h:
        del h[0].header["HIERARCH BSM SIGMA_W_ARCSEC"]
        h.writeto(tmp_path / "nosw.fits")
    assert main(["metadetect", str(tmp_path / "nosw.fits"), "-o", str(tmp_path / "c")]) == 1
    assert "no weight width" in capsys.readouterr().err
    assert main(["metadetect", str(tmp_path / "nosw.fits"), "-o", str(tmp_path / "c2"),
                 "--sigma-w", "auto", "--background"]) == 0
    err = capsys.readouterr().err
    assert "--sigma-w auto" in err and "background subtracted" in err   # the rules are printed
    cat = read_catalogue(tmp_path / "c2")
    assert 0.15 < cat.sigma_w_arcsec.iloc[0] < 0.25


def test_varying_psf_round_trip_through_the_psfex_file(tmp_path):
    cfg = tmp_path / "v.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "variants": ["shear_sign"], "psf_e1": 0.0,
                                   "psf_variation": {"e1": {"x": 0.12}},
                                   "psf_model_degree": 1}))
    assert main(["simulate", str(cfg), "-o", str(tmp_path / "sim"), "--no-progress",
                 "--survey-products"]) == 0
    eid = "f000000_gp_r0_pp"
    assert (tmp_path / "sim" / "survey" / f"{eid}.psf").exists()
    assert main(["metadetect", str(tmp_path / "sim" / f"{eid}.fits"), "-o",
                 str(tmp_path / "a")]) == 0
    args = _survey_args(tmp_path, eid)
    args[args.index("--psf") + 1] = f"{tmp_path}/sim/survey/{eid}.psf"
    assert main(["metadetect", *args, "--exposure-id", eid, "--field-id", "f000000",
                 "-o", str(tmp_path / "b")]) == 0
    key = ["mcal_type", "x", "y"]
    a = read_catalogue(tmp_path / "a").sort_values(key).reset_index(drop=True)
    b = read_catalogue(tmp_path / "b").sort_values(key).reset_index(drop=True)
    assert len(a) == len(b) > 0 and a.psf_chi1.nunique() > 1    # the PSF varies by cell
    np.testing.assert_array_equal(a["flags"], b["flags"])
    for col in ("chi_corr1", "chi_corr2", "psf_chi1", "p1"):
        np.testing.assert_allclose(b[col], a[col], rtol=1e-9, atol=1e-12, err_msg=col)


def test_pixel_scales_ten_times_too_large_are_refused(sim, tmp_path, capsys):
    # Both PIXSCALEs 10x: the PSF keeps its size in pixels, but the 0.2" weight becomes 0.2
    # pixels (chi_corr1 = -1e4 with flags 0 before this check).
    src = sorted((sim / "sim").glob("*.fits"))[0]
    with fits.open(src) as h:
        h[0].header["PIXSCALE"] *= 10
        h["PSF"].header["PIXSCALE"] *= 10
        h.writeto(tmp_path / "x10.fits")
    assert main(["metadetect", str(tmp_path / "x10.fits"), "-o", str(tmp_path / "c")]) == 1
    assert "weight width sigma_w 0.2 arcsec is 0.2 image pixels" in capsys.readouterr().err


def test_background_is_subtracted():
    from bsm_ml.exposure import Exposure
    from bsm_ml.survey import subtract_background
    rng = np.random.default_rng(4)
    y, x = np.mgrid[0:256, 0:256]
    sky = 50.0 + 0.02 * x                       # a smooth sky with a gradient
    psf = np.exp(-(np.mgrid[0:25, 0:25] - 12.0) ** 2 / 8.0).prod(axis=0)
    e = Exposure(image=sky + rng.normal(0, 1.0, sky.shape), psf_image=psf / psf.sum(),
                 psf_pixel_scale=0.1, pixel_scale=0.1, zero_point=30.0, variance=1.0,
                 meta={"exposure_id": "bkg"})
    out, note = subtract_background(e, box_size=32)
    assert "background subtracted" in note
    # The estimate's error is about 1.25 sigma / 32 = 0.04 per 32^2-pixel mesh: allow 0.1.
    back = e.image - out.image
    assert np.sqrt(np.mean((back - sky) ** 2)) < 0.1


@pytest.mark.parametrize("argv, match", [
    (["--image", "x.fits", "--bad-bits", "zz"], "--bad-bits: must be an integer bit mask"),
    (["--weight", "w.fits"], "--weight need"),
    ([], "give exposure files or directories, or --image"),
])
def test_command_line_mistakes_are_one_line(tmp_path, capsys, argv, match):
    try:
        rc = main(["metadetect", *argv, "-o", str(tmp_path / "c")])
    except SystemExit as exit_:        # argparse's own errors
        rc = exit_.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert match in err[-1]


@pytest.mark.parametrize("value", ["abc", "0.02", -0.02])
def test_psf_pixscale_that_is_not_a_positive_number_names_file_and_key(tmp_path, value):
    inputs = _files(tmp_path)
    with fits.open(tmp_path / "psf.fits", mode="update") as h:
        h["PSF"].header["PIXSCALE"] = value
    with pytest.raises(ValueError, match=r"psf.fits\[PSF\]: header key PIXSCALE must be a "
                                         r"positive number"):
        read_survey_exposure(inputs)
