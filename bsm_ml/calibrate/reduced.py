"""Reduced tables: a catalogue's sums on disk, the few kB per field that bias and boost need.

A :class:`~bsm_ml.calibrate.response.CatalogueSums` is everything ``bias`` and ``boost`` read
from a catalogue (docs/method.md 5-7): per field, variant class (signs of the true shear and of
the PSF ellipticity) and mcal_type, the selection-weighted sums of the rows' chi_corr, chi,
P^sm p, true shear and weights. A reduced table stores it; reading the tables of many fields
back gives the sums of their whole catalogue bit for bit (sums of disjoint fields are only
stacked, never added), so ``bsm-ml bias`` and ``bsm-ml boost`` give identical numbers from
either. The file format (schema ``bsm-reduced``, version :data:`SCHEMA_VERSION`; the readers
also read the versions before it, :data:`READ_VERSIONS`) is documented in docs/formats.md
section 6.

A table can be written for any set of fields; an experiment writes one per field, so that a
run can be committed field by field and continued on another machine.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bsm_ml.calibrate.response import QUANTITIES, CatalogueSums
from bsm_ml.calibrate.selection import Selection
from bsm_ml.catalog import MCAL_TYPES, CatalogueError
from bsm_ml.parquet_header import open_parquet, read_header, write_with_header

__all__ = ["SCHEMA", "SCHEMA_VERSION", "READ_VERSIONS", "METADATA_KEY", "write_reduced",
           "read_reduced", "read_reduced_metadata", "reduced_files", "is_reduced", "stack_sums"]

SCHEMA = "bsm-reduced"
#: Version of the file layout that :func:`write_reduced` writes.
SCHEMA_VERSION = 2
#: Versions a reader reads (others are refused): 1, one row per (field, class, mcal_type,
#: bin), written by bsm_ml until 2026-12-17 (the round-Airy grid's tables in results/); 2, one
#: row per field, 40% smaller (docs/formats.md 6).
READ_VERSIONS = (1, 2)
#: Key of the Parquet key-value metadata that holds the table's JSON metadata.
METADATA_KEY = "bsm_ml.reduced"
_CLASS_COLUMNS = ("g1_sign", "g2_sign", "psf_sign")


def _table(sums: CatalogueSums):
    """The sums as an Arrow table: one row per field, its sums as one list in the C order of
    ``sums.data`` (variant class, mcal_type, bin, quantity). Two columns: every Parquet column
    costs ~200 bytes of page header and footer, more than a field's 10 rows of labels."""
    import pyarrow as pa

    n_fields = sums.data.shape[0]
    per_field = int(np.prod(sums.data.shape[1:]))
    offsets = pa.array(np.arange(n_fields + 1) * per_field, pa.int32())
    return pa.table({
        "field_id": pa.array(np.asarray(sums.fields, dtype=str), pa.string()),
        "sums": pa.ListArray.from_arrays(offsets, pa.array(sums.data.ravel(), pa.float64()))})


def write_reduced(sums: CatalogueSums, path, *, provenance: dict | None = None) -> None:
    """Write ``sums`` as a reduced table at ``path`` (Parquet, schema version
    :data:`SCHEMA_VERSION`), atomically.

    ``provenance``: JSON-serialisable facts to keep with the table (e.g. the code version and
    settings an experiment made it with); read back by :func:`read_reduced_metadata`.
    """
    if sums.selection is None:
        raise ValueError("write_reduced: the sums do not record their selection")
    # The version fixes the layout, the quantities (QUANTITIES) and the mcal_type order
    # (MCAL_TYPES); the variant classes label the second axis.
    meta = {"schema": SCHEMA, "version": SCHEMA_VERSION, "step": sums.step,
            "n_exposures": int(sums.n_exposures), "n_bins": sums.n_bins,
            "classes": sums.classes[list(_CLASS_COLUMNS)].to_numpy(int).tolist(),
            "selection": sums.selection.to_dict(), "boost": sums.boost,
            "provenance": provenance or {}}
    # No statistics, no dictionary pages and no copy of the Arrow schema (which would repeat
    # the metadata): each costs bytes per column that a one-field table does not repay.
    # Brotli: lossless, and a third smaller than the raw float64 sums (equal values recur:
    # chi2 = chi_corr2 without PSF anisotropy, true_g2 = 0 on the g1 axis).
    write_with_header(path, _table(sums), METADATA_KEY, meta, compression="brotli",
                      use_dictionary=False, write_statistics=False, store_schema=False)


def _open(path):
    return open_parquet(path, CatalogueError)


def read_reduced_metadata(path, parquet_file=None) -> dict:
    """The JSON metadata of a reduced table; CatalogueError if ``path`` is not one."""
    pf = parquet_file if parquet_file is not None else _open(path)
    return read_header(path, pf, METADATA_KEY, SCHEMA, READ_VERSIONS, what="reduced table",
                       error=CatalogueError)


def reduced_files(path) -> list[Path]:
    """The reduced-table files of ``path``: the file itself, or every ``*.parquet`` under a
    directory (recursively, sorted; hidden temporaries of writes in progress left out)."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise CatalogueError(f"{path}: no such reduced table or directory")
    return sorted(p for p in path.rglob("*.parquet")
                  if not any(part.startswith(".") for part in p.relative_to(path).parts))


def is_reduced(path) -> bool:
    """Whether ``path`` is a reduced table or a directory whose first Parquet file is one."""
    files = reduced_files(path) if Path(path).exists() else []
    if not files:
        return False
    try:
        read_reduced_metadata(files[0])
    except CatalogueError:
        return False
    return True


def _columns(path, table, names) -> dict:
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise CatalogueError(f"{path}: reduced table without column(s) {missing}")
    return {n: table.column(n).combine_chunks() for n in names}


def _cells_v1(path, table, n_bins: int):
    """Version 1: one row per (field, class, mcal_type, bin) with the nine sums as a list."""
    n_q = len(QUANTITIES)
    col = _columns(path, table, ("field_id", "mcal_type", "bin", "sums") + _CLASS_COLUMNS)
    values = np.asarray(col.pop("sums").flatten(), dtype=float)
    if values.size != n_q * table.num_rows:
        raise CatalogueError(f"{path}: column 'sums' must hold {n_q} values per row")
    column = {name: c.to_numpy(zero_copy_only=False) for name, c in col.items()}
    fields, field_code = np.unique(column["field_id"].astype(str), return_inverse=True)
    labels = np.stack([column[c].astype(int) for c in _CLASS_COLUMNS], axis=1).reshape(-1, 3)
    classes, class_code = np.unique(labels, axis=0, return_inverse=True)
    type_index = {t: i for i, t in enumerate(MCAL_TYPES)}
    unknown = set(column["mcal_type"]) - set(type_index)
    if unknown:
        raise CatalogueError(f"{path}: unknown mcal_type(s) {sorted(unknown)}")
    shape = (len(fields), len(classes), len(MCAL_TYPES), n_bins)
    type_code = np.array([type_index[m] for m in column["mcal_type"]], dtype=int)
    cell = np.ravel_multi_index((field_code.ravel(), class_code.ravel(), type_code,
                                 column["bin"].astype(int)), shape)
    if len(np.unique(cell)) != len(cell) or len(cell) != np.prod(shape):
        raise CatalogueError(f"{path}: needs exactly one row per (field, class, mcal_type, bin)")
    data = np.empty((int(np.prod(shape)), n_q))
    data[cell] = values.reshape(-1, n_q)
    return data.reshape(shape + (n_q,)), fields, classes


def _cells_v2(path, table, n_bins: int, meta: dict):
    """Version 2: one row per field, its sums as one list (class, mcal_type, bin, quantity)."""
    try:
        classes = np.asarray(meta["classes"], dtype=int).reshape(-1, len(_CLASS_COLUMNS))
    except (KeyError, TypeError, ValueError) as err:
        raise CatalogueError(f"{path}: metadata 'classes' must be a list of "
                             f"[{', '.join(_CLASS_COLUMNS)}] triples ({err})") from err
    shape = (len(classes), len(MCAL_TYPES), n_bins, len(QUANTITIES))
    col = _columns(path, table, ("field_id", "sums"))
    sums = col["sums"]
    lengths = sums.value_lengths().to_numpy(zero_copy_only=False)
    if sums.null_count or (lengths != np.prod(shape)).any():
        raise CatalogueError(f"{path}: column 'sums' must hold {int(np.prod(shape))} values per "
                             f"field ({len(classes)} classes x {len(MCAL_TYPES)} mcal types x "
                             f"{n_bins} bins x {len(QUANTITIES)} quantities)")
    fields = col["field_id"].to_numpy(zero_copy_only=False).astype(str)
    if len(np.unique(fields)) != len(fields):
        raise CatalogueError(f"{path}: needs exactly one row per field")
    data = np.asarray(sums.flatten(), dtype=float).reshape((len(fields),) + shape)
    return data, fields, classes


def _read_one(path: Path) -> tuple[CatalogueSums, dict]:
    pf = _open(path)
    meta = read_reduced_metadata(path, pf)
    table, n_bins = pf.read(), int(meta["n_bins"])
    if meta["version"] == 1:
        data, fields, classes = _cells_v1(path, table, n_bins)
    else:
        data, fields, classes = _cells_v2(path, table, n_bins, meta)
    # An empty table is a field that keeps no row: no sums, as in the whole reduction.
    sums = CatalogueSums(
        data=data, fields=fields.astype(object),
        classes=pd.DataFrame(classes.astype(int), columns=list(_CLASS_COLUMNS)),
        step=float(meta["step"]), n_exposures=int(meta["n_exposures"]),
        selection=Selection.from_dict(meta["selection"]), boost=meta["boost"])
    return sums, meta


def stack_sums(parts: list, source: str = "reduced tables") -> CatalogueSums:
    """The sums of the union of disjoint sets of fields, as one reduction of their catalogue
    would give them: fields sorted by id, variant classes the union (sorted), absent classes 0.

    All parts must share the step, the selection, the bins and the boost of their chi_corr.
    """
    if not parts:
        raise CatalogueError(f"{source}: no reduced tables")
    first = parts[0]
    for p in parts[1:]:
        for what in ("step", "selection", "boost", "n_bins"):
            if getattr(p, what) != getattr(first, what):
                raise CatalogueError(f"{source}: tables with different {what} "
                                     f"({getattr(first, what)!r} and {getattr(p, what)!r})")
    fields = np.concatenate([p.fields for p in parts]).astype(str)
    order = np.argsort(fields, kind="stable")
    if len(np.unique(fields)) != len(fields):
        dup = sorted({f for f in fields if (fields == f).sum() > 1})
        raise CatalogueError(f"{source}: field(s) {dup[:5]} appear in more than one table")
    labels = [p.classes[list(_CLASS_COLUMNS)].to_numpy(int).reshape(-1, 3) for p in parts]
    classes = np.unique(np.concatenate(labels), axis=0)
    index = {tuple(r): i for i, r in enumerate(classes.tolist())}
    shape = first.data.shape[2:]
    data = np.zeros((len(fields), len(classes)) + shape)
    start = 0
    for p, rows in zip(parts, labels):
        where = [index[tuple(r)] for r in rows.tolist()]
        data[start:start + p.n_fields][:, where] = p.data
        start += p.n_fields
    return CatalogueSums(
        data=data[order], fields=fields[order].astype(object),
        classes=pd.DataFrame(classes, columns=list(_CLASS_COLUMNS)), step=first.step,
        n_exposures=sum(p.n_exposures for p in parts), selection=first.selection,
        boost=first.boost)


def read_reduced(path, *, with_metadata: bool = False):
    """The :class:`CatalogueSums` of a reduced table, of every table under a directory, or of
    a list of table files.

    With ``with_metadata``, returns (sums, {file: metadata}).
    """
    if isinstance(path, (list, tuple)):
        files, path = [Path(p) for p in path], f"{len(path)} reduced tables"
    else:
        files = reduced_files(path)
    if not files:
        raise CatalogueError(f"{path}: holds no reduced tables (*.parquet)")
    read = [_read_one(f) for f in files]
    sums = stack_sums([s for s, _ in read], str(path))
    return (sums, {f: m for f, (_, m) in zip(files, read)}) if with_metadata else sums
