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


def test_simulate_metadetect_experiment_share_the_parallel_options():
    from bsm_ml.cli import build_parser
    from bsm_ml.cli.options import parallel_options

    parser = build_parser()
    opts = ["--jobs", "3", "--backend", "dask", "--scheduler", "tcp://node1:8786"]
    for argv in (["simulate", "c.yaml", "-o", "d"], ["metadetect", "d", "-o", "cat"],
                 ["experiment", "name"]):
        args = parser.parse_args(argv + opts)
        assert parallel_options(args) == {"jobs": 3, "backend": "dask",
                                          "scheduler": "tcp://node1:8786"}, argv[0]
        assert parallel_options(parser.parse_args(argv)) == {"jobs": 1, "backend": "local",
                                                             "scheduler": None}


def test_simulate_on_dask_writes_the_same_files_as_one_process(tmp_path):
    pytest.importorskip("dask.distributed")
    import yaml

    from bsm_ml.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"image_size": 64, "n_fields": 2, "layout": "random",
                                   "density_factor": 0.3, "variants": ["shear_sign"],
                                   "seed": 5}))
    common = ["simulate", str(cfg), "--no-progress", "-o"]
    assert main(common + [str(tmp_path / "one"), "--jobs", "1"]) == 0
    assert main(common + [str(tmp_path / "dask"), "--jobs", "2", "--backend", "dask",
                          "--scheduler", "local-dask"]) == 0
    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert len([n for n in names if n.endswith(".fits")]) == 4
    assert names == sorted(p.name for p in (tmp_path / "dask").iterdir())
    for name in names:
        one, dask = (tmp_path / "one" / name).read_bytes(), (tmp_path / "dask" / name).read_bytes()
        assert one == dask, name


def test_ctrl_c_while_units_are_submitted_is_raised_after_the_submissions(monkeypatch):
    """The workers are forked during the submissions, where a KeyboardInterrupt raised in a
    fork's at-fork hooks is lost. Blocking SIGINT in the main thread does not hold it: any
    other thread without the block (OpenBLAS's, started at import) takes it and Python runs
    the handler in the main thread all the same (here: a Python thread, signalled directly).
    It must be raised once every unit is submitted, not inside a submission."""
    import concurrent.futures as cf
    import signal
    import threading
    import time

    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)    # SIGINT not blocked there
    other.start()
    submitted = []
    real_submit = cf.ProcessPoolExecutor.submit

    def submit(self, fn, *args, **kwargs):
        if not submitted:
            signal.pthread_kill(other.ident, signal.SIGINT)
            time.sleep(0.2)            # the main thread runs the Python handler meanwhile
        submitted.append(args)
        return real_submit(self, fn, *args, **kwargs)

    monkeypatch.setattr(cf.ProcessPoolExecutor, "submit", submit)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            list(map_units(_draw, range(3), jobs=2))
    finally:
        signal.signal(signal.SIGINT, previous)
        stop.set()
    assert len(submitted) == 3
