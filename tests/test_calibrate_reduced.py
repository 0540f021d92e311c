"""Reduced tables (bsm_ml.calibrate.reduced): per-field sums on disk give the catalogue's numbers
bit for bit, and files of another kind or version are refused with a clear error."""

import numpy as np
import pytest

from bsm_ml.calibrate import Selection, bias, boost, paired_bias_replicates, reduce_catalogue
from bsm_ml.calibrate import reduced as reduced_module
from bsm_ml.calibrate.reduced import (
    is_reduced,
    read_reduced,
    read_reduced_metadata,
    stack_sums,
    write_reduced,
)
from bsm_ml.catalog import CatalogueError
from bsm_ml.testing import synthetic_catalogue

SELECTION = Selection(mag_ramp=0.2, snr_ramp=0.2)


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
    assert meta["schema"] == "bsm-reduced" and meta["version"] == 1
    assert meta["selection"] == SELECTION.to_dict() and meta["provenance"] == {"note": "test"}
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
    monkeypatch.setattr(reduced_module, "SCHEMA_VERSION", 2)
    write_reduced(reduce_catalogue(catalogue, selection=SELECTION), tmp_path / "v2.parquet")
    monkeypatch.undo()
    with pytest.raises(CatalogueError, match="version 2; this bsm_ml reads 'bsm-reduced' "
                                             "version 1"):
        read_reduced(tmp_path / "v2.parquet")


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
