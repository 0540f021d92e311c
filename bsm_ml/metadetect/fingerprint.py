"""The inputs a catalogue part was made from, recorded in the part and checked on a re-run.

``bsm-ml metadetect`` writes one part per exposure (``bsm_ml.metadetect.catalogues``). The run's
settings (boost, config, seed, ``--sigma-w``, ``--background``, ``--bad-bits``) are recorded
once beside the parts (``metadetect_settings.yaml``); what is particular to one exposure is
recorded in its own part, in the Parquet key-value metadata under :data:`INPUTS_KEY`, written
atomically with the part: every file the exposure was read from (its role, the path as given,
the HDU of a ``FILE[HDU]`` specification, the size in bytes and the SHA-256 of the bytes) and the
per-exposure values that enter the measurement besides the files (zero point or zero-point key,
pixel-scale overrides, field id). A re-run compares that record with the exposure's inputs now
(:func:`input_changes`): a part whose exposure changed is not resumed silently.

Hashing costs 18 CPU-ms per 1000 x 1000 exposure of survey files (science, weight, mask, PSF:
20.5 MB; SHA-NI at 1.15 GB per CPU-s), 0.3% of its MetaDetection in the same run
(benchmarks/README.md, "Inputs of a part"); so the bytes are always hashed, never trusted to
a file's size and modification time.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

__all__ = ["INPUTS_KEY", "INPUTS_SCHEMA", "file_sha256", "file_record", "exposure_file_inputs",
           "survey_inputs_record", "read_inputs_record", "input_changes", "missing_files"]

#: Key of the record in a part's Parquet key-value metadata (docs/formats.md 2).
INPUTS_KEY = "bsm_ml.inputs"
#: Schema name and version of the record.
INPUTS_SCHEMA = ("bsm-exposure-inputs", 1)

#: How a file's role is named in a message.
_ROLE_NAMES = {"exposure": "exposure file", "image": "image file", "weight": "weight file",
               "variance": "variance file", "mask": "mask file", "psf": "PSF file"}
#: The per-exposure values of survey inputs that change a part's content besides the files'
#: bytes (``bad_bits`` is a setting of the whole run, recorded beside the parts; the exposure
#: id names the part).
_SURVEY_VALUES = ("zero_point", "zp_key", "psf_pixel_scale", "pixel_scale", "field_id")
_SURVEY_FILES = ("image", "weight", "variance", "mask", "psf")


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def file_record(spec) -> dict:
    """``{"path", "hdu", "size", "sha256"}`` of a ``FILE`` or ``FILE[HDU]`` specification (the
    path as given; ``hdu`` None without ``[HDU]``). A file that does not exist has size and
    sha256 None."""
    from bsm_ml.survey import parse_fits_spec

    path, hdu = parse_fits_spec(str(spec))
    try:
        size, sha = path.stat().st_size, file_sha256(path)
    except FileNotFoundError:
        size, sha = None, None
    return {"path": str(path), "hdu": hdu, "size": size, "sha256": sha}


def _record(files: dict, values: dict) -> dict:
    return {"schema": INPUTS_SCHEMA[0], "version": INPUTS_SCHEMA[1],
            "files": {role: file_record(spec) for role, spec in files.items()
                      if spec is not None},
            "values": values}


def exposure_file_inputs(path) -> dict:
    """The record of a project-layout exposure file (image, PSF, variance and mask in one)."""
    return _record({"exposure": str(path)}, {})


def survey_inputs_record(inputs) -> dict:
    """The record of one exposure of survey files (a ``bsm_ml.survey.SurveyInputs``)."""
    return _record({k: getattr(inputs, k) for k in _SURVEY_FILES},
                   {k: getattr(inputs, k) for k in _SURVEY_VALUES})


def read_inputs_record(part) -> dict | None:
    """The inputs record of a part, or None for a part written without one (before
    2026-12-17). A record that cannot be read is a ValueError naming the part."""
    import pyarrow.parquet as pq

    try:
        raw = (pq.read_metadata(part).metadata or {}).get(INPUTS_KEY.encode())
    except Exception as err:   # pyarrow raises several types for a file that is not Parquet
        raise ValueError(f"{part}: not a readable Parquet file ({err})") from err
    if raw is None:
        return None
    try:
        record = json.loads(raw)
    except ValueError as err:
        raise ValueError(f"{part}: {INPUTS_KEY!r} metadata is not JSON ({err})") from err
    if not isinstance(record, dict) or (record.get("schema"), record.get("version")) \
            != INPUTS_SCHEMA:
        raise ValueError(f"{part}: {INPUTS_KEY!r} metadata is not a {INPUTS_SCHEMA[0]} "
                         f"version {INPUTS_SCHEMA[1]} record")
    return record


def missing_files(current: dict) -> list[str]:
    """The paths of a record's files that did not exist when it was made."""
    return [rec["path"] for rec in current.get("files", {}).values() if rec["sha256"] is None]


def _short(sha) -> str:
    return "none" if sha is None else sha[:12]


def input_changes(recorded: dict, current: dict, files_only: bool = False) -> list[str]:
    """What differs between the inputs a part was made from and the exposure's inputs now,
    one phrase each (empty: the same inputs).

    A file is the same if its HDU, size and bytes are: a data tree moved to another path with
    the same bytes is the same data. A file that no longer exists is not compared
    (:func:`missing_files`): there is no other version of it to mix with. ``files_only``: compare the files, not the values (for a
    caller that does not know the command-line defaults of a manifest's rows).
    """
    out = []
    old, new = recorded.get("files", {}), current.get("files", {})
    for role in list(old) + [r for r in new if r not in old]:
        name = _ROLE_NAMES.get(role, f"{role} file")
        a, b = old.get(role), new.get(role)
        if b is None:
            out.append(f"{name} {Path(a['path']).name} is no longer given")
        elif a is None:
            out.append(f"{name} {Path(b['path']).name} is given now (it was not)")
        elif b["sha256"] is None:
            continue    # gone: nothing to compare with (missing_files)
        elif a.get("hdu") != b["hdu"]:
            out.append(f"{name} {Path(b['path']).name}: HDU {a.get('hdu')} -> {b['hdu']}")
        elif (a.get("size"), a.get("sha256")) != (b["size"], b["sha256"]):
            out.append(f"{name} {Path(b['path']).name} changed (sha256 {_short(a.get('sha256'))}"
                       f"... -> {_short(b['sha256'])}...)")
    if not files_only:
        old_v, new_v = recorded.get("values", {}), current.get("values", {})
        for key in sorted(set(old_v) | set(new_v)):
            if old_v.get(key) != new_v.get(key):
                out.append(f"{key} {old_v.get(key)!r} -> {new_v.get(key)!r}")
    return out
