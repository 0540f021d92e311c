"""Parquet files with a JSON header: the reduced tables and the training tables.

Both formats (docs/formats.md 3.1 and 6) are one Parquet file whose key-value metadata holds,
under one key, a JSON document that names the file's schema and version and describes its
rows. This module writes such a file atomically and reads its header back, with a one-line
error naming the file for anything that is not a file of the schema asked for.
"""

from __future__ import annotations

import json
from pathlib import Path

from bsm_ml.atomic import atomic_path

__all__ = ["open_parquet", "has_header", "read_header", "write_with_header"]


def open_parquet(path, error: type[Exception] = ValueError):
    """``pyarrow.parquet.ParquetFile`` of ``path``; ``error`` naming the file if it is not one."""
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(path)
    except Exception as err:   # pyarrow raises several types for a file that is not Parquet
        raise error(f"{path}: not a readable Parquet file ({err})") from err


def has_header(parquet_file, key: str) -> bool:
    """Whether the file's key-value metadata has ``key`` (of whatever content)."""
    return key.encode() in (parquet_file.metadata.metadata or {})


def read_header(path, parquet_file, key: str, schema: str, versions, *, what: str,
                error: type[Exception] = ValueError) -> dict:
    """The JSON header under ``key``, checked to be a dict of ``schema`` and a version in
    ``versions``; otherwise ``error`` naming ``path`` (``what`` names the format, e.g.
    "reduced table")."""
    raw = (parquet_file.metadata.metadata or {}).get(key.encode())
    if raw is None:
        raise error(f"{path}: not a {what} (no {key!r} metadata)")
    try:
        meta = json.loads(raw)
    except ValueError as err:
        raise error(f"{path}: {key!r} metadata is not JSON ({err})") from err
    if not isinstance(meta, dict) or meta.get("schema") != schema \
            or meta.get("version") not in versions:
        got = (meta.get("schema"), meta.get("version")) if isinstance(meta, dict) else meta
        raise error(f"{path}: {what.replace(' ', '-')} schema and version {got!r}; "
                    f"this bsm_ml reads {schema!r} "
                    f"version{'s' if len(versions) > 1 else ''} "
                    f"{', '.join(str(v) for v in versions)}")
    return meta


def write_with_header(path, table, key: str, header: dict, **writer_options) -> None:
    """Write the Arrow ``table`` to ``path`` (Parquet, ``writer_options`` passed to
    ``pyarrow.parquet.ParquetWriter``) with ``header`` as compact JSON under ``key``,
    atomically; the parent directory is created."""
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with pq.ParquetWriter(tmp, table.schema, **writer_options) as writer:
            writer.write_table(table)
            writer.add_key_value_metadata({key: json.dumps(header, separators=(",", ":"))})
