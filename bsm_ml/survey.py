"""Survey products in and out: separate science, weight/variance, mask and PSF files.

docs/method.md section 12 and docs/survey.md. A survey hands over a science image with a WCS
header, a weight (inverse variance) or variance map, an integer bit mask and a PSF model, as
separate FITS files or HDUs. :func:`read_survey_exposure` turns them into an
:class:`~bsm_ml.exposure.Exposure` (what ``bsm-ml metadetect --image ...`` runs on);
:func:`write_survey_products` writes an Exposure in that form (``bsm-ml simulate`` does, so the
path from survey files to catalogues is tested end to end).

No silent defaults: the zero point comes from ``zero_point`` or a named header key, the PSF
pixel scale from the PSF file (PSFEx's PSF_SAMP, or the PIXSCALE header of a PSF image or table)
or ``psf_pixel_scale`` (which must agree with the file's if both are given), the image pixel
scale from ``pixel_scale``, the header's PIXSCALE or the WCS (its local scale at the image
centre); anything missing is an error naming the file, HDU and key. Every rule applied (mask bits used, PSF renormalised, pixel
scale from the WCS) is returned as a note for the command to print.

File specifications are ``FILE`` or ``FILE[HDU]`` with HDU an index (0 = primary) or an
extension name; without ``[HDU]`` the first HDU holding a 2-d image is used.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from bsm_ml.atomic import atomic_path
from bsm_ml.exposure import (
    Exposure,
    ExposureError,
    hdu_array,
    header_number,
    open_fits,
    psf_fwhm_arcsec,
    read_header_wcs,
    variance_from_maps,
)
from bsm_ml.psfmodel import PSFExModel, read_psf_model

__all__ = ["SurveyInputs", "parse_fits_spec", "read_survey_exposure", "bad_pixel_mask",
           "subtract_background", "write_survey_products", "survey_product_paths",
           "INFORMATIONAL_MASK_PLANES", "read_manifest", "MANIFEST_COLUMNS", "ManifestError"]

#: Mask planes that mark information, not bad data, when a MASK header names its planes
#: (the LSST/HSC convention ``MP_<NAME> = <bit index>``): ignored unless --bad-bits names them.
INFORMATIONAL_MASK_PLANES = ("DETECTED", "DETECTED_NEGATIVE")


@dataclasses.dataclass
class SurveyInputs:
    """What ``bsm-ml metadetect --image ...`` was given (docs/survey.md for each option).

    image, weight, variance, mask, psf : ``FILE`` or ``FILE[HDU]`` (weight xor variance).
    bad_bits : mask bits that make a pixel bad; None = every non-zero bit except the
        informational planes a MASK header names (``INFORMATIONAL_MASK_PLANES``).
    zero_point : magnitude zero point, or None to read header key ``zp_key`` (one of the two).
    psf_pixel_scale : arcsec per PSF pixel of a PSF image or table without a PIXSCALE header
        (required then: never assumed to be the image's).
    pixel_scale : arcsec per image pixel when the image has no WCS and no PIXSCALE header.
    exposure_id : id of the exposure (default: the image file's stem).
    field_id : id of the field (default: the exposure id); seeds the noise fix with the run
        seed, so exposures of one field share its realisation (``metadetect.pipeline.exposure_rng``).
    """

    image: str
    weight: str | None = None
    variance: str | None = None
    mask: str | None = None
    bad_bits: int | None = None
    zero_point: float | None = None
    zp_key: str | None = None
    psf: str | None = None
    psf_pixel_scale: float | None = None
    pixel_scale: float | None = None
    exposure_id: str | None = None
    field_id: str | None = None


#: Columns of an exposure manifest (:func:`read_manifest`): the per-exposure fields of
#: :class:`SurveyInputs` (``bad_bits`` is a setting of the whole run, ``--bad-bits``).
MANIFEST_COLUMNS = ("image", "weight", "variance", "mask", "psf", "zero_point", "zp_key",
                    "psf_pixel_scale", "pixel_scale", "exposure_id", "field_id")
_MANIFEST_PATHS = ("image", "weight", "variance", "mask", "psf")
_MANIFEST_NUMBERS = ("zero_point", "psf_pixel_scale", "pixel_scale")


class ManifestError(ValueError):
    """A manifest that cannot be used as it is (names the file, the row and the column)."""


def read_manifest(path, defaults: dict | None = None,
                  bad_bits: int | None = None) -> list[SurveyInputs]:
    """The exposures listed in a manifest file, one :class:`SurveyInputs` per row.

    ``path``: a CSV file (a header line of column names, then one line per exposure; lines
    starting with ``#`` are comments) or a YAML file (``.yaml``/``.yml``: a list of mappings,
    or a mapping with the key ``exposures`` holding that list). The columns are
    ``MANIFEST_COLUMNS``; only ``image`` is required in every row, an empty cell (or a missing
    key) means not given. File columns take ``FILE`` or ``FILE[HDU]``; a relative path is
    relative to the manifest's directory. ``defaults``: values for the scalar columns
    (zero_point, zp_key, psf_pixel_scale, pixel_scale) of every row that leaves them empty
    (the command's ``--zp-key`` etc.); a row may not give one that ``defaults`` gives too.
    ``bad_bits`` (``--bad-bits``) applies to every row.
    Whether a row's inputs are complete (one of weight/variance, one of zero_point/zp_key, a
    psf) is checked when it is read (:func:`read_survey_exposure`), so a bad row fails alone.

    Errors (ManifestError, nothing read yet): an unreadable file, an unknown column, a row
    without an image, a number column that is not a positive number (zero_point: finite), a
    row that repeats a default, two rows with the same exposure id (default: the image
    file's stem).
    """
    path = Path(path)
    if not path.is_file():
        raise ManifestError(f"{path}: no such manifest file")
    rows = _manifest_rows(path)
    if not rows:
        raise ManifestError(f"{path}: the manifest lists no exposures")
    defaults = {k: v for k, v in (defaults or {}).items() if v is not None}
    unknown = set(defaults) - (set(MANIFEST_COLUMNS) - set(_MANIFEST_PATHS) - {"exposure_id",
                                                                               "field_id"})
    if unknown:
        raise ManifestError(f"{path}: {sorted(unknown)} cannot apply to every exposure")
    out, seen = [], {}
    for where, row in rows:
        unknown = sorted(set(row) - set(MANIFEST_COLUMNS))
        if unknown:
            raise ManifestError(f"{path} {where}: unknown column(s) {unknown} (known: "
                                f"{', '.join(MANIFEST_COLUMNS)})")
        row = {k: v for k, v in row.items() if v is not None and str(v).strip() != ""}
        if "image" not in row:
            raise ManifestError(f"{path} {where}: no image")
        twice = sorted(set(row) & set(defaults))
        if twice:
            raise ManifestError(f"{path} {where}: column {twice[0]} is also given for every "
                                f"exposure (--{twice[0].replace('_', '-')}); give it in one "
                                f"place")
        fields = {**defaults, **row}
        for key in _MANIFEST_PATHS:
            if key in fields:
                # Absolute: the workers of a Dask cluster need not share this directory.
                fields[key] = str(path.resolve().parent / str(fields[key]).strip())
        for key in _MANIFEST_NUMBERS:
            if key in fields:
                fields[key] = _manifest_number(fields[key], key, f"{path} {where}")
        for key in ("zp_key", "exposure_id", "field_id"):
            if key in fields:
                fields[key] = str(fields[key]).strip()
        inputs = SurveyInputs(**fields, bad_bits=bad_bits)
        eid = inputs.exposure_id or Path(parse_fits_spec(inputs.image)[0]).stem
        if eid in seen:
            raise ManifestError(f"{path} {where}: exposure id {eid!r} repeats {seen[eid]} (each "
                                f"exposure writes one catalogue part; give exposure_id)")
        seen[eid] = where
        out.append(dataclasses.replace(inputs, exposure_id=eid))
    return out


def _manifest_rows(path: Path) -> list[tuple[str, dict]]:
    """(where, mapping) per exposure of a CSV or YAML manifest; ``where`` names the row."""
    import csv

    import yaml

    try:
        # utf-8-sig: a spreadsheet's CSV export often starts with a byte-order mark, which
        # would otherwise become part of the first column's name.
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ManifestError(f"{path}: cannot be read ({err})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ManifestError(f"{path}: not valid YAML ({' '.join(str(err).split())})") from None
        if isinstance(data, dict) and set(data) == {"exposures"}:
            data = data["exposures"]
        if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
            raise ManifestError(f"{path}: a YAML manifest is a list of mappings (one per "
                                f"exposure), or a mapping with the key 'exposures' holding one")
        return [(f"entry {i + 1}", r) for i, r in enumerate(data)]
    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        return []
    reader = csv.reader([line for _, line in lines], skipinitialspace=True)
    table = list(reader)
    header = [h.strip() for h in table[0]]
    rows = []
    for (n, _), cells in zip(lines[1:], table[1:]):
        if len(cells) > len(header):
            raise ManifestError(f"{path} line {n}: {len(cells)} cells, the header names "
                                f"{len(header)} columns")
        rows.append((f"line {n}", dict(zip(header, cells))))
    return rows


def _manifest_number(value, key: str, where: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ManifestError(f"{where}: column {key} must be a number, got {value!r}") from None
    ok = np.isfinite(number) and (key == "zero_point" or number > 0)
    if isinstance(value, bool) or not ok:
        raise ManifestError(f"{where}: column {key} must be a "
                            f"{'finite' if key == 'zero_point' else 'positive'} number, got "
                            f"{value!r}")
    return number


def parse_fits_spec(spec: str) -> tuple[Path, int | str | None]:
    """``FILE[HDU]`` -> (path, HDU index or upper-case name); ``FILE`` -> (path, None)."""
    m = re.fullmatch(r"(.+?)\[([^\[\]]+)\]", str(spec))
    if not m:
        return Path(spec), None
    hdu = m.group(2).strip()
    return Path(m.group(1)), int(hdu) if hdu.lstrip("-").isdigit() else hdu.upper()


def _read_image(spec: str, what: str, dtype=np.float64):
    """(array, its header, the primary header, 'file[HDU]' label) of one file specification."""
    path, hdu = parse_fits_spec(spec)
    with open_fits(path) as hdul:
        if hdu is None:
            hdu = next((i for i, h in enumerate(hdul) if getattr(h, "data", None) is not None
                        and np.ndim(h.data) == 2), None)
            if hdu is None:
                raise ExposureError(f"{path}: no HDU holds a 2-d image ({what})")
        elif isinstance(hdu, int) and not 0 <= hdu < len(hdul):
            raise ExposureError(f"{path}: no HDU {hdu} ({what}; the file has {len(hdul)})")
        label = f"{path}[{hdu}]"
        data = hdu_array(hdul, hdu, str(path), dtype=dtype)
        return data, hdul[hdu].header.copy(), hdul[0].header.copy(), label


def bad_pixel_mask(mask: np.ndarray, header, bad_bits: int | None, source: str):
    """Boolean map of bad pixels from an integer bit mask, and a note saying which bits.

    ``bad_bits`` None: every non-zero bit, except the planes the header names as informational
    (``MP_DETECTED`` etc., :data:`INFORMATIONAL_MASK_PLANES`). Otherwise the pixels with any
    of ``bad_bits`` set.
    """
    mask = np.asarray(mask, dtype=np.int64)
    if bad_bits is not None:
        if bad_bits <= 0:
            raise ExposureError(f"--bad-bits must be a positive integer bit mask, got {bad_bits}")
        return (mask & int(bad_bits)) != 0, f"{source}: bad pixels are those with any of bits " \
                                            f"{int(bad_bits):#x} set (--bad-bits)"
    ignored = 0
    for name in INFORMATIONAL_MASK_PLANES:
        bit = header.get(f"MP_{name}")
        if isinstance(bit, (int, np.integer)) and 0 <= bit < 63:
            ignored |= 1 << int(bit)
    bad = (mask & ~ignored) != 0
    note = f"{source}: bad pixels are those with any non-zero mask bit"
    if ignored:
        note += f" except the informational planes {ignored:#x} named in the header"
    set_bits = int(np.bitwise_or.reduce(mask.ravel())) if mask.size else 0
    if set_bits:
        note += (f" (bits present: {set_bits:#x}; {bad.mean():.1%} of the pixels bad; "
                 f"--bad-bits to choose)")
    return bad, note


def read_survey_exposure(inputs: SurveyInputs) -> tuple[Exposure, list[str]]:
    """The Exposure of a set of survey files, and notes on every rule applied (module doc).

    The PSF (``bsm_ml.psfmodel.read_psf_model``): a PSFEx ``.psf`` file, a PSF table file, or
    a single image (constant PSF; odd size, centred; rescaled to unit sum, as survey PSF images
    are often peak-normalised). ``psf_image`` is the model at the image centre.
    """
    notes = []
    image, header, primary, label = _read_image(inputs.image, "--image")
    if (inputs.weight is None) == (inputs.variance is None):
        raise ExposureError("give exactly one of --weight (inverse variance) and --variance "
                            "(a manifest's columns weight, variance)")
    masked = None
    if inputs.mask is not None:
        mask_map, mask_header, _, mask_label = _read_image(inputs.mask, "--mask", np.int64)
        if mask_map.shape != image.shape:
            raise ExposureError(f"{mask_label}: MASK shape {mask_map.shape} differs from IMAGE "
                                f"shape {image.shape} ({label})")
        masked, note = bad_pixel_mask(mask_map, mask_header, inputs.bad_bits, mask_label)
        notes.append(note)
    elif inputs.bad_bits is not None:
        raise ExposureError("--bad-bits needs --mask")
    noise_spec = inputs.weight if inputs.weight is not None else inputs.variance
    kind = "WEIGHT" if inputs.weight is not None else "VARIANCE"
    noise_map, _, _, noise_label = _read_image(noise_spec, f"--{kind.lower()}")
    variance, no_data = variance_from_maps(image.shape, **{kind.lower(): noise_map},
                                           source=noise_label, masked=masked)
    bad = no_data if masked is None else no_data | masked

    wcs = read_header_wcs(header, image.shape, label) if "CTYPE1" in header else None
    # Pixel scale: --pixel-scale, else the header's PIXSCALE, else the WCS's local scale at
    # the image centre; a given value must agree with the WCS to 0.1%.
    if inputs.pixel_scale is not None:
        pixel_scale, origin = float(inputs.pixel_scale), "--pixel-scale"
    elif "PIXSCALE" in header:
        pixel_scale, origin = header_number(header, "PIXSCALE", label), "header PIXSCALE"
    elif wcs is None:
        raise ExposureError(f"{label}: header has no WCS and no PIXSCALE; give --pixel-scale")
    else:
        pixel_scale, origin = None, "the WCS at the image centre"
    if wcs is not None:
        from bsm_ml.wcs import local_jacobian
        ny, nx = image.shape
        jac = local_jacobian(wcs, [(nx - 1) / 2.0], [(ny - 1) / 2.0])[0]
        wcs_scale = float(np.sqrt(abs(np.linalg.det(jac))))
        if pixel_scale is None:
            pixel_scale = wcs_scale
        elif abs(pixel_scale / wcs_scale - 1) > 1e-3:
            raise ExposureError(f"{label}: pixel scale {pixel_scale:g} arcsec ({origin}) "
                                f"disagrees with the WCS's {wcs_scale:.6g} at the image centre")
    notes.append(f"{label}: pixel scale {pixel_scale:.6g} arcsec (from {origin})")

    if (inputs.zero_point is None) == (inputs.zp_key is None):
        raise ExposureError("give exactly one of --zero-point and --zp-key (a manifest's columns "
                            "zero_point, zp_key; the magnitude zero point has no default for "
                            "survey data)")
    if inputs.zero_point is not None:
        zero_point = float(inputs.zero_point)
    else:
        key = inputs.zp_key.upper()
        src = header if key in header else primary
        zero_point = header_number(src, key, f"{label} (--zp-key)")

    if inputs.psf is None:
        raise ExposureError("--psf (a manifest's column psf) is required: a PSFEx .psf file, a "
                            "PSF image FILE[HDU] or a PSF table file")
    model = read_psf_model(inputs.psf, image_pixel_scale=pixel_scale,
                           psf_pixel_scale=inputs.psf_pixel_scale)
    if inputs.psf_pixel_scale is not None and \
            abs(model.pixel_scale / inputs.psf_pixel_scale - 1) > 1e-6:
        raise ExposureError(f"{inputs.psf}: the file gives {model.pixel_scale:g} arcsec per PSF "
                            f"pixel, --psf-pixel-scale {inputs.psf_pixel_scale:g}")
    if model.input_sum is not None:
        notes.append(f"{inputs.psf}: PSF image rescaled to unit sum (its sum was "
                     f"{model.input_sum:.6g})")
    ny, nx = image.shape
    box = model.validity
    where = (f"{inputs.psf}: the PSF model's validity box x in [{box.xmin:g}, {box.xmax:g}], y in "
             f"[{box.ymin:g}, {box.ymax:g}] (0-based pixels)")
    if box.xmax < 0 or box.xmin > nx - 1 or box.ymax < 0 or box.ymin > ny - 1:
        raise ExposureError(f"{where} does not overlap the image {label} ({nx} x {ny} pixels): "
                            f"a model of another image or pixel frame (a cutout's PSFEx "
                            f"positions are those of the full image)")
    # PSFEx's box is the range of its stars, inside the image it was fitted on (1 pixel of
    # slack for rounding): a larger box belongs to a larger image.
    finite = np.all(np.isfinite([box.xmin, box.xmax, box.ymin, box.ymax]))
    if finite and (box.xmin < -1 or box.xmax > nx or box.ymin < -1 or box.ymax > ny):
        notes.append(f"{where} extends beyond the image {label} ({nx} x {ny} pixels): is it the "
                     f"model of a larger image? It is evaluated at this image's pixel positions")
    psf_image = np.array(model.image_at((nx - 1) / 2.0, (ny - 1) / 2.0))
    notes.append(f"{inputs.psf}: {type(model).__name__} at {model.pixel_scale:g} arcsec per "
                 f"pixel, FWHM {psf_fwhm_arcsec(psf_image, model.pixel_scale):.3g} arcsec at "
                 f"the image centre")

    eid = inputs.exposure_id or Path(parse_fits_spec(inputs.image)[0]).stem
    mask = bad.astype(np.int32) if bad.any() else None
    variance = np.where(bad, 1.0, variance)
    if mask is None and np.all(variance == variance.flat[0]):
        variance = float(variance.flat[0])
    try:
        exposure = Exposure(image=image, psf_image=psf_image, psf_pixel_scale=model.pixel_scale,
                            pixel_scale=pixel_scale, variance=variance, zero_point=zero_point,
                            mask=mask, meta={"exposure_id": eid,
                                                               "field_id": inputs.field_id or eid},
                            wcs=wcs, psf_model=model)
    except ExposureError as err:
        raise ExposureError(f"{label}: {str(err).split(': ', 1)[1]}") from None
    return exposure, notes


def subtract_background(exposure: Exposure, box_size: int = 64,
                        filter_size: int = 3) -> tuple[Exposure, str]:
    """The exposure minus sep's background estimate (masked pixels excluded from it).

    ``box_size`` (pixels) must be several times the largest galaxy: the mesh median then
    ignores the galaxies (SExtractor's rule). Returns the new exposure and a note with the
    background's mean and rms.
    """
    import sep

    bad = ~exposure.good_pixels()
    data = np.ascontiguousarray(np.where(bad, 0.0, exposure.image), dtype=np.float64)
    bkg = sep.Background(data, mask=bad, bw=box_size, bh=box_size, fw=filter_size,
                         fh=filter_size)
    back = bkg.back()
    out = dataclasses.replace(exposure, image=np.where(bad, exposure.image,
                                                       exposure.image - back))
    note = (f"{exposure.exposure_id}: sep background subtracted (box {box_size} px, filter "
            f"{filter_size}): mean {float(np.mean(back[~bad])):.4g}, rms "
            f"{float(np.std(back[~bad])):.3g} counts")
    return out, note


def survey_product_paths(out_dir, exposure_id: str) -> dict:
    """Where :func:`write_survey_products` writes the files of one exposure."""
    d = Path(out_dir)
    paths = {k: d / f"{exposure_id}_{k}.fits" for k in ("sci", "wht", "mask", "psf")}
    paths["psfex"] = d / f"{exposure_id}.psf"
    return paths


def write_survey_products(exposure: Exposure, out_dir) -> dict:
    """Write an exposure as a survey would hand it over; returns the paths.

    ``{id}_sci.fits`` (image, the WCS and ZP in its header), ``{id}_wht.fits`` (inverse
    variance, 0 on masked pixels), ``{id}_mask.fits`` (int32, bit 0 = bad pixel; all zero if
    the exposure has no mask) and ``{id}_psf.fits`` (the PSF image at the image centre, header
    PIXSCALE); with a PSFEx model (``Exposure.psf_model``, e.g. a simulated varying PSF) also
    ``{id}.psf``, the PSFEx file of it. Each file is written atomically. Returns the paths
    written.
    """
    from astropy.io import fits

    paths = survey_product_paths(out_dir, exposure.exposure_id)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    good = exposure.good_pixels()
    sci = fits.PrimaryHDU(exposure.image)
    if exposure.wcs is not None:
        sci.header.update(exposure.wcs.to_header(relax=True))
    sci.header["PIXSCALE"] = (float(exposure.pixel_scale), "arcsec per pixel")
    sci.header["ZP"] = (float(exposure.zero_point), "magnitude zero point")
    sci.header["EXPID"] = exposure.exposure_id
    weight = np.where(good, 1.0 / exposure.variance_map(), 0.0)
    mask = np.zeros(exposure.shape, np.int32) if exposure.mask is None else \
        (~good).astype(np.int32)
    psf = fits.PrimaryHDU(exposure.psf_image)
    psf.header["PIXSCALE"] = (float(exposure.psf_pixel_scale), "arcsec per PSF pixel")
    files = {"sci": sci, "wht": fits.PrimaryHDU(weight), "mask": fits.PrimaryHDU(mask),
             "psf": psf}
    if isinstance(exposure.psf_model, PSFExModel):
        table = exposure.psf_model.hdu
        files["psfex"] = fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU(
            data=table.data, header=table.header, name="PSF_DATA")])
    else:
        del paths["psfex"]
    for key, hdu in files.items():
        with atomic_path(paths[key]) as tmp:
            hdu.writeto(tmp, overwrite=True)
    return paths
