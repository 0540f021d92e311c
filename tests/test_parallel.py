import numpy as np
import pytest

from bsm_ml.parallel import map_units


def _draw(seed):
    return np.random.default_rng(seed).normal(size=4).tolist()


def _fail(x):
    if x == 2:
        raise RuntimeError("unit 2 failed")
    return x


def test_results_independent_of_worker_count():
    units = list(range(6))
    serial = dict(map_units(_draw, units, jobs=1))
    pooled = dict(map_units(_draw, units, jobs=2))
    assert serial == pooled and sorted(serial) == units


def test_dask_local_cluster_matches_local():
    pytest.importorskip("dask.distributed")
    units = list(range(5))
    local = dict(map_units(_draw, units, jobs=1))
    dask = dict(map_units(_draw, units, jobs=2, backend="dask", scheduler="local-dask"))
    assert dask == local


def test_failure_propagates_and_bad_arguments_are_named():
    with pytest.raises(RuntimeError, match="unit 2"):
        list(map_units(_fail, range(4), jobs=1))
    with pytest.raises(ValueError, match="backend"):
        list(map_units(_draw, [1], backend="spark"))
    with pytest.raises(ValueError, match="jobs"):
        list(map_units(_draw, [1], jobs=0))
