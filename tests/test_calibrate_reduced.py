"""Reduced tables (bsm_ml.calibrate.reduced): per-field sums on disk give the catalogue's numbers
bit for bit, and files of another kind or version are refused with a clear error."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bsm_ml.calibrate import Selection, bias, boost, paired_bias_replicates, reduce_catalogue
from bsm_ml.calibrate import reduced as reduced_module
from bsm_ml.calibrate.reduced import (
    METADATA_KEY,
    is_reduced,
    read_reduced,
    read_reduced_metadata,
    stack_sums,
    write_reduced,
)
from bsm_ml.catalog import CatalogueError
from bsm_ml.testing import synthetic_catalogue

SELECTION = Selection(mag_ramp=0.2, snr_ramp=0.2)
#: Two round-Airy grid fields as bsm_ml wrote them until 2026-12-17 (schema version 1, commit
#: 946693d, results/round_airy_grid/fields/all/), which the readers must keep reading.
V1_TABLES = Path(__file__).parent / "data" / "reduced_v1"


@pytest.fixture(scope="module")
def catalogue():
    # Fields sheared along g1 or along g2 (as in the round-Airy grid): each field holds only
    # some of the variant classes, so stacking must fill the others with zeros.
    rng = np.random.default_rng(8)
    shear = np.array([(0.01, 0.0), (0.0, 0.01)] * 4)
    return synthetic_catalogue(rng, 8, 120, shear=shear, psf_e=(0.05, 0.02))


def _write_fields(cat, directory):
    for field, rows in cat.groupby("field_id"):
        write_reduced(reduce_catalogue(rows, selection=SELECTION), directory / f"{field}.parquet",
                      provenance={"note": "test"})


def _same(a: dict, b: dict):
    """Equal, NaN equal to NaN (estimators the variants do not allow)."""
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), k


def test_per_field_tables_give_the_catalogue_numbers_exactly(catalogue, tmp_path):
    _write_fields(catalogue, tmp_path)
    sums = read_reduced(tmp_path)
    full = reduce_catalogue(catalogue, selection=SELECTION)
    np.testing.assert_array_equal(sums.data, full.data)
    assert list(sums.fields) == list(full.fields) and sums.classes.equals(full.classes)
    assert sums.n_exposures == full.n_exposures
    # 2 shear axes x 2 shear signs x 2 PSF signs; each field holds 4 of the 8 classes.
    assert len(sums.classes) == 8
    assert ((sums.component("n", mcal="noshear")[..., 0] > 0).sum(axis=1) == 4).all()
    for b in (None, 0.0, 1.0, 1.17):
        _same(bias(catalogue, b=b, selection=SELECTION, n_boot=30,
                   rng=np.random.default_rng(1)).to_dict(),
              bias(sums, b=b, n_boot=30, rng=np.random.default_rng(1)).to_dict())
    a = boost(catalogue, selection=SELECTION, n_boot=30, rng=np.random.default_rng(2))
    r = boost(sums, n_boot=30, rng=np.random.default_rng(2))
    assert repr(a.to_dict()) == repr(r.to_dict())
    ra, rr = (paired_bias_replicates([c, c], b=[1.0, 1.1], selection=SELECTION if c is
                                     catalogue else None, n_boot=10,
                                     rng=np.random.default_rng(3)) for c in (catalogue, sums))
    for x, y in zip(ra, rr):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_sums_refuse_what_they_cannot_give(catalogue, tmp_path):
    _write_fields(catalogue, tmp_path)
    sums = read_reduced(tmp_path)
    with pytest.raises(ValueError, match="per-row boost needs the catalogue"):
        bias(sums, b=np.ones(10), n_boot=0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="reduced with the selection"):
        bias(sums, selection=Selection(), n_boot=0, rng=np.random.default_rng(0))
    with pytest.raises(CatalogueError, match="more than one table"):
        stack_sums([sums, sums])
    with pytest.raises(CatalogueError, match="different selection"):
        stack_sums([sums, reduce_catalogue(catalogue, selection=Selection())])


def test_format_metadata_and_bad_files(catalogue, tmp_path, monkeypatch):
    _write_fields(catalogue, tmp_path)
    first = sorted(tmp_path.glob("*.parquet"))[0]
    meta = read_reduced_metadata(first)
    assert meta["schema"] == "bsm-reduced" and meta["version"] == 2
    assert meta["selection"] == SELECTION.to_dict() and meta["provenance"] == {"note": "test"}
    assert meta["classes"] == read_reduced(first).classes.to_numpy().tolist()
    assert is_reduced(tmp_path) and is_reduced(first)
    # A catalogue is not a reduced table; neither is a text file.
    cat_file = tmp_path / "cat" / "part-0.parquet"
    cat_file.parent.mkdir()
    catalogue.head(10).to_parquet(cat_file)
    assert not is_reduced(cat_file.parent)
    with pytest.raises(CatalogueError, match="not a reduced table"):
        read_reduced(cat_file)
    (tmp_path / "junk.parquet").write_text("no")
    with pytest.raises(CatalogueError, match="junk.parquet: not a readable Parquet"):
        read_reduced(tmp_path / "junk.parquet")
    monkeypatch.setattr(reduced_module, "SCHEMA_VERSION", 3)
    write_reduced(reduce_catalogue(catalogue, selection=SELECTION), tmp_path / "v3.parquet")
    monkeypatch.undo()
    with pytest.raises(CatalogueError, match=r"v3.parquet: reduced-table schema and version "
                                             r"\('bsm-reduced', 3\); this bsm_ml reads "
                                             r"'bsm-reduced' versions 1, 2"):
        read_reduced(tmp_path / "v3.parquet")


def test_a_field_without_selected_rows_has_no_sums(catalogue, tmp_path):
    """As in the reduction of the whole catalogue, a field whose rows all fail the cut is
    absent; its table is empty, not an error."""
    cat = catalogue.copy()
    cat.loc[cat.field_id == "f0000", "mag_w"] = 40.0
    for field, rows in cat.groupby("field_id"):
        write_reduced(reduce_catalogue(rows, selection=SELECTION, require=False),
                      tmp_path / f"{field}.parquet")
    sums = read_reduced(tmp_path)
    full = reduce_catalogue(cat, selection=SELECTION)
    assert "f0000" not in list(sums.fields) and list(sums.fields) == list(full.fields)
    np.testing.assert_array_equal(sums.data, full.data)
    assert sums.n_exposures == full.n_exposures


def _v1_by_hand(path):
    """A version-1 table decoded without the reader: {(field, g1, g2, psf, type, bin): sums}."""
    rows = pq.read_table(path).to_pylist()
    return {(r["field_id"], r["g1_sign"], r["g2_sign"], r["psf_sign"], r["mcal_type"], r["bin"]):
            r["sums"] for r in rows}


def test_version_1_tables_are_read_and_rewritten_without_change(tmp_path):
    files = sorted(V1_TABLES.glob("*.parquet"))
    assert [read_reduced_metadata(f)["version"] for f in files] == [1, 1]
    old = read_reduced(V1_TABLES)
    # Every cell of the reader's array is the file's row (decoded here by hand).
    for path in files:
        for (field, g1, g2, psf, mcal, b), values in _v1_by_hand(path).items():
            f = list(old.fields).index(field)
            c = old.classes.index[(old.classes.g1_sign == g1) & (old.classes.g2_sign == g2)
                                  & (old.classes.psf_sign == psf)][0]
            t = ["noshear", "1p", "1m", "2p", "2m"].index(mcal)
            assert old.data[f, c, t, b].tolist() == values
    # Rewritten as the current version: the same sums bit for bit, a 40% smaller file.
    meta = read_reduced_metadata(files[1])
    write_reduced(read_reduced(files[1]), tmp_path / files[1].name,
                  provenance=meta["provenance"])
    new = tmp_path / files[1].name
    assert read_reduced_metadata(new)["version"] == 2
    assert read_reduced_metadata(new)["provenance"] == meta["provenance"]
    assert new.stat().st_size < 0.65 * files[1].stat().st_size
    # A directory holding both versions (a run continued with a newer bsm_ml) reads as one.
    shutil.copy(files[0], tmp_path / files[0].name)
    mixed = read_reduced(tmp_path)
    np.testing.assert_array_equal(mixed.data, old.data)
    assert list(mixed.fields) == list(old.fields) and mixed.classes.equals(old.classes)
    assert (mixed.n_exposures, mixed.selection, mixed.step) == (old.n_exposures, old.selection,
                                                                old.step)


def test_version_2_layout_errors_name_the_file(catalogue, tmp_path):
    path = tmp_path / "f.parquet"
    write_reduced(reduce_catalogue(catalogue, selection=SELECTION), path)
    table = pq.read_table(path)
    meta = json.loads(pq.ParquetFile(path).metadata.metadata[METADATA_KEY.encode()])
    bad = tmp_path / "bad.parquet"

    def rewrite(t, m):
        pq.write_table(t.replace_schema_metadata({METADATA_KEY: json.dumps(m)}), bad)

    rewrite(table, {**meta, "classes": meta["classes"][:-1]})
    with pytest.raises(CatalogueError, match=r"bad.parquet: column 'sums' must hold 315 values "
                                             r"per field \(7 classes"):
        read_reduced(bad)
    rewrite(table, {**meta, "classes": "many"})
    with pytest.raises(CatalogueError, match="bad.parquet: metadata 'classes' must be a list"):
        read_reduced(bad)
    rewrite(table.drop_columns(["field_id"]), meta)
    with pytest.raises(CatalogueError, match=r"bad.parquet: reduced table without column\(s\) "
                                             r"\['field_id'\]"):
        read_reduced(bad)
