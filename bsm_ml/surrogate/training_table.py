"""The training table a model ships with: the rows its fit used (docs/formats.md 3.1).

Comparing the observed data's b(x) with a simulation-trained model (``bsm-ml compare``,
bsm_ml.validate.comparison) needs the model's own residual and its error in every bin, i.e.
the rows the model was trained on: their features, null target, weight and field. A shipped
model's training catalogues are MetaDetection output of hundreds of fields (not shipped); the
rows its fit used are ~100 bytes each. ``bsm-ml train --training-table FILE`` writes them and
``bsm-ml compare --sim-train FILE`` reads them in place of the catalogue, with the same
numbers.

The table is Parquet: the model's features (float64, in the model's order), ``y`` = t / s and
``sample_weight`` = s (``base.training_sample``: the estimator form the model was fitted on)
and ``group`` (the field: ``field_labels``, the unit of compare's clustered errors); the JSON
metadata under the key ``METADATA_KEY`` holds the schema name and version, the content hash
of the model file it belongs to, the data hash of its rows (``base.data_hash``, equal to the
model's), the features, the training selection and the number of rows. Reading checks all of
it; ``TrainingTable.check_model`` refuses a table that belongs to another model.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from bsm_ml.parquet_header import has_header, open_parquet, read_header, write_with_header

from ..calibrate.selection import Selection
from .base import data_hash, training_sample
from .features import FEATURES

__all__ = ["SCHEMA", "SCHEMA_VERSION", "METADATA_KEY", "TrainingTable", "TrainingTableError",
           "field_labels", "write_training_table", "read_training_table", "is_training_table"]

SCHEMA = "bsm-training-table"
SCHEMA_VERSION = 1
#: Key of the Parquet key-value metadata that holds the table's JSON metadata.
METADATA_KEY = "bsm_ml.training_table"
#: The columns besides the features.
TARGET, WEIGHT, GROUP = "y", "sample_weight", "group"


class TrainingTableError(ValueError):
    """A file that is not a training table of this schema, or not of the model given."""


def field_labels(cat: pd.DataFrame) -> pd.Series:
    """Per row, the field it belongs to (string): ``field_id``, or ``exposure_id`` where
    field_id is missing or empty. The unit of the errors clustered by field."""
    field = cat["field_id"].astype("string")
    return field.mask(field.isna() | (field == ""), cat["exposure_id"].astype("string"))


@dataclasses.dataclass
class TrainingTable:
    """The rows a model was fitted on (module docstring), as read by ``read_training_table``.

    X : DataFrame of the model's features; y, sample_weight : t / s and s; group : the field
    of every row (str); meta : the file's metadata; source : the file, for messages.
    """

    X: pd.DataFrame
    y: np.ndarray
    sample_weight: np.ndarray
    group: np.ndarray
    meta: dict
    source: str

    @property
    def selection(self) -> Selection:
        return Selection.from_dict(self.meta["selection"])

    def check_model(self, model) -> None:
        """Raise TrainingTableError unless this is the training table of ``model`` (a model
        saved to or loaded from a file: its ``content_sha256_``)."""
        own = getattr(model, "content_sha256_", None)
        if own is None:
            raise TrainingTableError(f"{self.source}: the model has no content hash (it was not "
                                     "saved to or loaded from a file): cannot tell whether "
                                     "this training table is its own")
        if self.meta["model_content_sha256"] != own or self.meta["data_hash"] != \
                getattr(model, "data_hash_", None):
            raise TrainingTableError(f"{self.source}: training table of the model with content "
                                     f"hash {self.meta['model_content_sha256'][:12]}..., not of "
                                     f"this model ({own[:12]}...)")


def write_training_table(path, model, catalogue: pd.DataFrame,
                         selection: Selection = Selection()) -> int:
    """Write the rows ``model`` was fitted on (``fit_catalogue(catalogue, selection)``) as a
    training table at ``path``, atomically; returns the number of rows.

    ``model`` must have been saved (``store.save`` records its ``content_sha256_``); the rows
    are checked against the model's data hash, so a table is never written for other rows.
    """
    import pyarrow as pa

    content = getattr(model, "content_sha256_", None)
    if content is None:
        raise ValueError("write_training_table: save the model first (the table records the "
                         "content hash of its model file)")
    features = tuple(model.features_)
    cat = catalogue.assign(**{GROUP: field_labels(catalogue)})
    X, y, w, g = training_sample(cat, selection, features=features, groups=GROUP)
    rows_hash = data_hash(X.to_numpy(np.float64), y, w)
    if rows_hash != model.data_hash_:
        raise ValueError(f"write_training_table: the training rows of this catalogue and "
                         f"selection ({len(X)}) do not reproduce the model's data hash: not "
                         "the rows it was fitted on")
    meta = {"schema": SCHEMA, "version": SCHEMA_VERSION, "model_content_sha256": content,
            "data_hash": rows_hash, "kind": model.kind, "features": list(features),
            "selection": selection.to_dict(), "n_rows": int(len(X))}
    columns = {f: pa.array(X[f].to_numpy(np.float64)) for f in features}
    columns[TARGET], columns[WEIGHT] = pa.array(y), pa.array(w)
    columns[GROUP] = pa.array(np.asarray(g, dtype=str)).dictionary_encode()
    table = pa.table(columns)
    # Lossless (the data hash is of the float64 values). Columns with few distinct values (the
    # field-level features: one value per field) are dictionary-encoded; the per-galaxy ones
    # byte-stream split, which puts the bytes of equal significance together for zstd. On
    # 24,000 synthetic rows of the nine features: 58 bytes a row, against 83 plainly
    # compressed and 88 raw; 54.5 on the shipped ground models' rows (docs/formats.md 3.1).
    repeated = [c for c in [*features, TARGET, WEIGHT]
                if len(np.unique(table.column(c).to_numpy())) <= len(X) // 10]
    galaxy = [c for c in [*features, TARGET, WEIGHT] if c not in repeated]
    write_with_header(path, table, METADATA_KEY, meta, compression="zstd",
                      compression_level=19, use_byte_stream_split=galaxy,
                      use_dictionary=[*repeated, GROUP], write_statistics=False,
                      store_schema=False)
    return int(len(X))


def _metadata(path, pf) -> dict:
    meta = read_header(path, pf, METADATA_KEY, SCHEMA, (SCHEMA_VERSION,),
                       what="training table", error=TrainingTableError)
    types = {"model_content_sha256": str, "data_hash": str, "kind": str, "features": list,
             "selection": dict, "n_rows": int}
    for key, typ in types.items():
        if not isinstance(meta.get(key), typ):
            raise TrainingTableError(f"{path}: metadata {key!r}: expected {typ.__name__}, got "
                                     f"{type(meta.get(key)).__name__}")
    features = meta["features"]
    if not features or not all(f in FEATURES for f in features) or \
            len(set(features)) != len(features):
        raise TrainingTableError(f"{path}: metadata 'features' {features} are not distinct "
                                 "names of the feature schema")
    try:
        Selection.from_dict(meta["selection"])
    except (TypeError, ValueError) as err:
        raise TrainingTableError(f"{path}: metadata 'selection': {err}") from None
    return meta


def _open(path):
    return open_parquet(path, TrainingTableError)


def is_training_table(path) -> bool:
    """Whether ``path`` is a Parquet file with training-table metadata (of any version: a
    table of another version is then refused by ``read_training_table`` with a reason)."""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        pf = _open(path)
    except TrainingTableError:
        return False
    return has_header(pf, METADATA_KEY)


def read_training_table(path) -> TrainingTable:
    """Read a training table; TrainingTableError (naming the file) for a file of another
    schema or version, a missing or non-numeric column, rows that are not usable (non-finite
    values, weight <= 0) or do not reproduce the recorded data hash."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such training table")
    pf = _open(path)
    meta = _metadata(path, pf)
    features = meta["features"]
    needed = [*features, TARGET, WEIGHT, GROUP]
    missing = [c for c in needed if c not in pf.schema_arrow.names]
    if missing:
        raise TrainingTableError(f"{path}: training table without column(s) {missing}")
    df = pf.read(columns=needed).to_pandas()
    if len(df) != meta["n_rows"]:
        raise TrainingTableError(f"{path}: {len(df)} rows, the metadata says {meta['n_rows']}")
    for c in needed[:-1]:
        if df[c].dtype != np.float64:
            raise TrainingTableError(f"{path}: column {c!r} must be float64, got {df[c].dtype}")
    X = df[features]
    y, w = df[TARGET].to_numpy(), df[WEIGHT].to_numpy()
    if not (np.isfinite(X.to_numpy()).all() and np.isfinite(y).all() and (w > 0).all()):
        raise TrainingTableError(f"{path}: rows with non-finite values or sample_weight <= 0 "
                                 "(a training table holds the rows a fit used)")
    if data_hash(X.to_numpy(), y, w) != meta["data_hash"]:
        raise TrainingTableError(f"{path}: the rows do not reproduce the recorded data hash: "
                                 "the table was modified or damaged")
    group = df[GROUP].astype(str).to_numpy()
    return TrainingTable(X=X, y=y, sample_weight=w, group=group, meta=meta, source=str(path))
