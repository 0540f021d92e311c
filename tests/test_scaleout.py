"""Scale-out: Dask gives the local results bit for bit, a killed run resumes to the same
catalogue, ``bsm-ml status`` counts correctly, and metadetect memory does not grow with the
image (cells are processed one at a time)."""

import os
import shutil
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from bsm_ml.catalog import empty_catalogue, read_catalogue, write_catalogue
from bsm_ml.cli import main
from bsm_ml.metadetect.pipeline import run as metadetect
from bsm_ml.sim.config import SimConfig
from bsm_ml.sim.scene import simulate_field
from bsm_ml.status import status

SMALL = {"setup": "euclid", "image_size": 200, "layout": "grid", "variants": ["shear_sign"],
         "psf_e1": 0.05, "seed": 11}


def _write_exposures(directory, n_fields):
    """The small Euclid-like exposures of ``n_fields`` fields (x shear sign) as FITS files."""
    for fid, seed, fcfg in SimConfig.from_dict({**SMALL, "n_fields": n_fields}).field_configs():
        for exp in simulate_field(fcfg, np.random.default_rng(seed), fid, seed=seed):
            exp.write(directory / f"{exp.exposure_id}.fits")
    return directory


@pytest.fixture(scope="module")
def exposures(tmp_path_factory):
    """Six small Euclid-like exposures (3 fields x shear sign) as FITS files."""
    return _write_exposures(tmp_path_factory.mktemp("exposures"), 3)


@pytest.fixture(scope="module")
def reference(exposures, tmp_path_factory):
    """The uninterrupted single-process catalogue of all six exposures."""
    out = tmp_path_factory.mktemp("ref") / "cat.parquet"
    assert main(["metadetect", str(exposures), "-o", str(out), "--jobs", "1"]) == 0
    return out


def _sorted(path):
    cat = read_catalogue(path)
    return cat.sort_values(["exposure_id", "mcal_type", "x"]).reset_index(drop=True)


def _parts(d):
    return sorted(p.name for p in d.glob("part-*.parquet"))


def _children(pid):
    """Live (not zombie) processes whose parent is ``pid``, from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


#: ``bsm-ml`` as a terminal starts a foreground job: SIGINT at Python's default handler. A
#: process inherits an ignored SIGINT (a test runner's worker may pass one on), and Python then
#: keeps it ignored, as ``nohup`` intends; a Ctrl-C test must not depend on that.
BSM_ML_IN_A_TERMINAL = [sys.executable, "-c",
                        "import signal, sys; signal.signal(signal.SIGINT, "
                        "signal.default_int_handler); from bsm_ml.cli import main; "
                        "sys.exit(main(sys.argv[1:]))"]


def _start_with_workers(exposures, out, **popen):
    """Start ``metadetect --jobs 2`` in a subprocess; return it and its worker pids."""
    proc = subprocess.Popen([*BSM_ML_IN_A_TERMINAL, "metadetect", str(exposures),
                             "-o", str(out), "--jobs", "2", "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, **popen)
    deadline = time.time() + 60
    while len(workers := _children(proc.pid)) < 2:
        assert proc.poll() is None and time.time() < deadline, "no workers started"
        time.sleep(0.01)
    return proc, workers


def test_dask_local_cluster_matches_local_backend(exposures, reference, tmp_path):
    pytest.importorskip("dask.distributed")
    files = sorted(exposures.glob("*.fits"))[:3]
    out = tmp_path / "dask.parquet"
    assert main(["metadetect", *map(str, files), "-o", str(out), "--jobs", "2",
                 "--backend", "dask", "--scheduler", "local-dask"]) == 0
    dask = _sorted(out)
    local = _sorted(reference)
    local = local[local.exposure_id.isin([f.stem for f in files])].reset_index(drop=True)
    assert len(dask) > 30 and dask.exposure_id.nunique() == 3
    pd.testing.assert_frame_equal(dask, local, check_exact=True)


def test_killed_run_resumes_to_the_uninterrupted_catalogue(exposures, reference, tmp_path):
    out = tmp_path / "cat.parquet"
    proc = subprocess.Popen([sys.executable, "-m", "bsm_ml.cli", "metadetect", str(exposures),
                             "-o", str(out), "--jobs", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not (out.is_dir() and list(out.glob("part-*.parquet"))):
        assert proc.poll() is None and time.time() < deadline, "no part written"
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=30)
    finished = _parts(out)
    assert 1 <= len(finished) < 6, f"kill came too late to test resumption: {finished}"
    for name in finished:  # every visible part is complete (atomic writes)
        read_catalogue(out / name)
    # A temporary file left by a write killed midway is hidden: readers and resume ignore it.
    (out / ".part-x.parquet.999999.tmp").write_bytes(b"truncated parquet")
    prog = status(out, inputs=[exposures])
    assert (prog.done, prog.expected, prog.remaining) == (len(finished), 6, 6 - len(finished))
    assert prog.leftover_tmp == 1
    mtimes = {n: os.stat(out / n).st_mtime_ns for n in finished}
    assert main(["metadetect", str(exposures), "-o", str(out), "--jobs", "1"]) == 0
    assert all(os.stat(out / n).st_mtime_ns == t for n, t in mtimes.items())  # not redone
    assert _parts(out) == _parts(reference)
    pd.testing.assert_frame_equal(_sorted(out), _sorted(reference), check_exact=True)
    assert status(out, inputs=[exposures]).complete


def test_status_of_simulate_and_experiment_directories(tmp_path, capsys):
    cfg = {**SMALL, "image_size": 64, "n_fields": 2}
    (tmp_path / "sim.yaml").write_text(yaml.safe_dump(cfg))
    sim = tmp_path / "sim"
    assert main(["simulate", str(tmp_path / "sim.yaml"), "-o", str(sim), "--no-progress"]) == 0
    fits = sorted(sim.glob("*.fits"))
    assert len(fits) == 4
    fits[2].unlink()
    prog = status(sim)
    assert (prog.kind, prog.done, prog.expected) == ("simulate", 3, 4)
    assert any(fits[2].stem in n for n in prog.notes)

    exp = {"name": "tiny", "sim": cfg, "scan": {"key": "psf_e1", "values": [0.0, 0.05]},
           "quick": {"n_fields": 3}}
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(exp))
    run_dir = tmp_path / "runs" / "tiny_quick"
    for point, fields in (("psf_e1_0.0", ["f000000", "f000001", "f000002"]),
                          ("psf_e1_0.05", ["f000001"])):
        (run_dir / point).mkdir(parents=True)
        for fid in fields:
            write_catalogue(empty_catalogue(), run_dir / point / f"part-{fid}.parquet")
    prog = status(run_dir, experiment=str(tmp_path / "tiny.yaml"), quick=True)
    assert (prog.kind, prog.done, prog.expected) == ("experiment", 4, 6)
    assert prog.points == {"psf_e1_0.0": (3, 3), "psf_e1_0.05": (1, 3)}
    assert main(["status", str(run_dir), "--experiment", str(tmp_path / "tiny.yaml"),
                 "--quick"]) == 0
    text = capsys.readouterr().out
    assert "4 of 6 fields done, 2 remaining" in text and "psf_e1_0.05: 1 of 3" in text
    assert main(["status", str(tmp_path / "nothing")]) == 2  # named error, no traceback


def _grid_exposure(n):
    cfg = {**SMALL, "image_size": n, "n_fields": 1, "variants": []}
    fid, seed, fcfg = SimConfig.from_dict(cfg).field_configs()[0]
    return simulate_field(fcfg, np.random.default_rng(seed), fid, seed=seed)[0]


def test_metadetect_memory_does_not_grow_with_image_area(monkeypatch):
    """Cells are MetaCalibrated one at a time, so the traced peak (Python and numpy
    allocations) grows with the image by a few float64 copies per extra pixel at most (the
    seed detection on the unsheared image and the noise-fix field are image-sized); holding
    the whole image's five sheared images and their noise images costs ~26 copies (208 bytes
    per pixel, measured with one cell covering the image). Stamps are measured in batches of
    a fixed number and cells MetaCalibrated in batches of a fixed number; both batches are made
    small here so that both images fill several (a 300-pixel image has fewer cells than one
    default batch, so its peak would be lower by a batch's arrays, not by its area)."""
    import importlib
    run_module = importlib.import_module("bsm_ml.metadetect.pipeline")  # the module, not run()
    monkeypatch.setattr(run_module, "_STAMPS_PER_BATCH", 32)
    monkeypatch.setattr(run_module, "_CELLS_PER_BATCH", 2)
    metadetect(_grid_exposure(300))  # warm the cached MetaCalibration kernels
    peaks = {}
    for n in (300, 500):
        exposure = _grid_exposure(n)
        tracemalloc.start()
        metadetect(exposure)
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    growth_per_pixel = (peaks[500] - peaks[300]) / (500**2 - 300**2)
    assert growth_per_pixel < 4 * 8, (peaks, growth_per_pixel)


def test_detection_pixel_stack_grows_on_demand_with_the_same_detections():
    """sep's pixel stack is sized by need (memory), not by the image: a field whose active
    pixels overflow the first stack is retried with a larger one and gives the detections a
    stack sized for the whole image gives."""
    import sep

    from bsm_ml.metadetect.detection import detect

    y, x = np.mgrid[:600, :600]
    rng = np.random.default_rng(2)
    image = 50.0 * np.exp(-((x - 300.0)**2 + (y - 300.0)**2) / (2 * 200.0**2))  # > 300000 px
    image += 20.0 * np.exp(-((x - 80.0)**2 + (y - 520.0)**2) / 8.0) + rng.normal(size=x.shape)
    got = detect(image, 1.0, pixel_scale=0.1, zero_point=30.0)
    assert len(got) >= 1
    original = sep.set_extract_pixstack
    try:  # the same call with the whole-image stack the code used to allocate
        sep.set_extract_pixstack = lambda n: original(2 * image.size)
        expected = detect(image, 1.0, pixel_scale=0.1, zero_point=30.0)
    finally:
        sep.set_extract_pixstack = original
    pd.testing.assert_frame_equal(got, expected, check_exact=True)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_no_worker_outlives_a_killed_parent(exposures, tmp_path, sig):
    proc, workers = _start_with_workers(exposures, tmp_path / "cat.parquet")
    proc.send_signal(sig)
    proc.wait(timeout=30)
    deadline = time.time() + 10
    while any(_alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers), "a worker survived its parent"


def test_ctrl_c_stops_workers_at_once_without_traceback(exposures, tmp_path):
    proc, workers = _start_with_workers(exposures, tmp_path / "cat.parquet",
                                        start_new_session=True)
    t0 = time.time()
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal sends: the whole process group
    _, err = proc.communicate(timeout=30)
    # About 1.7 s on an idle machine; the bound leaves room for a loaded one.
    assert time.time() - t0 < 10 and proc.returncode == 130
    assert b"Traceback" not in err and b"interrupted" in err
    assert not any(_alive(w) for w in workers)
    assert not list((tmp_path / "cat.parquet").glob(".*.tmp"))


def test_ctrl_c_while_the_workers_are_forked_is_not_lost(exposures, tmp_path):
    """A Ctrl-C that lands while a worker is being forked ran inside the fork's at-fork hooks,
    where Python ignores exceptions: it was lost and the run finished with exit 0 (2 of 3
    tries here hit the window). Each try signals as soon as the first worker exists."""
    for attempt in range(3):
        out = tmp_path / f"cat{attempt}.parquet"
        proc = subprocess.Popen([*BSM_ML_IN_A_TERMINAL, "metadetect",
                                 str(exposures), "-o", str(out), "--jobs", "2", "--no-progress"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                start_new_session=True)
        deadline = time.time() + 60
        while not _children(proc.pid):
            assert proc.poll() is None and time.time() < deadline, "no worker started"
            time.sleep(0.0005)
        time.sleep(0.001 * attempt)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, (attempt, err.decode()[-300:])
        assert b"Traceback" not in err


@pytest.mark.parametrize("change", [["--boost", "0"], ["--seed", "3"], ["--config", "cfg"]])
def test_resume_with_other_settings_is_refused(exposures, tmp_path, capsys, change):
    files = sorted(exposures.glob("*.fits"))[:1]
    out = tmp_path / "cat.parquet"
    (tmp_path / "cfg").write_text("step: 0.02\n")
    change = [str(tmp_path / c) if c == "cfg" else c for c in change]
    assert main(["metadetect", *map(str, files), "-o", str(out), "--no-progress"]) == 0
    first = read_catalogue(out)
    assert main(["metadetect", *map(str, files), "-o", str(out), *change]) == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "--overwrite" in err and "Traceback" not in err
    pd.testing.assert_frame_equal(read_catalogue(out), first)  # nothing mixed in
    assert main(["metadetect", *map(str, files), "-o", str(out), *change, "--overwrite"]) == 0
    redone = read_catalogue(out)
    assert len(redone) and not redone[["chi_corr1"]].equals(first[["chi_corr1"]])
    # The same settings again: a resume, nothing redone.
    assert main(["metadetect", *map(str, files), "-o", str(out), *change]) == 0


def test_a_changed_exposure_file_is_refused_then_redone_on_request(exposures, reference,
                                                                    tmp_path, capsys):
    """A simulate directory re-run after one exposure file changed: the run stops before any
    work, naming the exposure; --redo-changed redoes that exposure alone."""
    files = sorted(exposures.glob("*.fits"))[:2]
    d, out = tmp_path / "sims", tmp_path / "cat.parquet"
    d.mkdir()
    for f in files:
        shutil.copy2(f, d / f.name)
    shutil.copytree(reference, out, ignore=lambda _, names: [
        n for n in names if n.startswith("part-") and n[5:-8] not in {f.stem for f in files}])
    assert main(["metadetect", str(d), "-o", str(out), "--no-progress"]) == 0   # resumed
    assert "2 of 2 exposures already done" in capsys.readouterr().err
    mtimes = {p.name: os.stat(p).st_mtime_ns for p in out.glob("part-*.parquet")}
    from astropy.io import fits
    with fits.open(d / files[0].name, mode="update") as h:
        h[0].header["REPROC"] = 2                       # other bytes, the same pixels
    assert main(["metadetect", str(d), "-o", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{files[0].stem}: exposure file {files[0].name} changed (sha256 " in err
    assert "--redo-changed" in err and files[1].stem not in err
    assert {p.name: os.stat(p).st_mtime_ns for p in out.glob("part-*.parquet")} == mtimes
    assert main(["metadetect", str(d), "-o", str(out), "--no-progress", "--redo-changed"]) == 0
    now = {p.name: os.stat(p).st_mtime_ns for p in out.glob("part-*.parquet")}
    first, second = (f"part-{f.stem}.parquet" for f in files)
    assert now[second] == mtimes[second] and now[first] != mtimes[first]
    pd.testing.assert_frame_equal(read_catalogue(out / first), read_catalogue(reference / first),
                                  check_exact=True)


def test_parts_without_a_settings_record_are_not_resumed(exposures, tmp_path, capsys):
    files = sorted(exposures.glob("*.fits"))[:1]
    out = tmp_path / "cat.parquet"
    assert main(["metadetect", *map(str, files), "-o", str(out), "--no-progress"]) == 0
    (out / "metadetect_settings.yaml").unlink()
    assert main(["metadetect", *map(str, files), "-o", str(out)]) == 2
    assert "no record of their settings" in capsys.readouterr().err


def test_status_counts_the_exposures_of_a_manifest(tmp_path, capsys):
    """``--inputs`` given the manifest of a ``--manifest`` run: its rows' exposure ids name
    the parts (it was read as one exposure file, "0 of 1 done")."""
    manifest = tmp_path / "night.csv"
    manifest.write_text("image,weight,psf,zp_key,exposure_id\n"
                        "a.fits[1],a_wht.fits,a.psf,MAGZP,v1\nb.fits[1],b_wht.fits,b.psf,MAGZP,v2\n")
    out = tmp_path / "night.parquet"
    out.mkdir()
    write_catalogue(empty_catalogue(), out / "part-v1.parquet")
    prog = status(out, inputs=[manifest])
    assert (prog.done, prog.expected) == (1, 2) and prog.notes == ["to do: v2"]
    assert main(["status", str(out), "--inputs", str(manifest)]) == 0
    assert "1 of 2 parts done, 1 remaining" in capsys.readouterr().out


def test_a_failed_first_run_does_not_lock_the_output_to_its_settings(tmp_path):
    """A run that wrote its settings record but no part (its only exposure failed, e.g. a
    sigma_w too wide for the PSF stamp) leaves nothing to mix with: the corrected re-run goes
    ahead; once a part exists, other settings are refused."""
    from bsm_ml.metadetect.catalogues import SETTINGS_FILE, prepare_output

    out = tmp_path / "cat.parquet"
    prepare_output(out, {"sigma_w": "0.5"})
    prepare_output(out, {"sigma_w": "0.4"})
    assert yaml.safe_load((out / SETTINGS_FILE).read_text()) == {"sigma_w": "0.4"}
    write_catalogue(empty_catalogue(), out / "part-e1.parquet")
    with pytest.raises(ValueError, match=r"other settings \(sigma_w: '0.4' -> '0.5'\)"):
        prepare_output(out, {"sigma_w": "0.5"})


def test_disk_full_is_one_line_and_leaves_no_temporary_file(exposures, tmp_path, capsys,
                                                            monkeypatch):
    files = sorted(exposures.glob("*.fits"))[:1]
    out = tmp_path / "cat.parquet"

    def full(table, path, *args, **kwargs):
        Path(path).write_bytes(b"half a file")
        raise OSError(28, "No space left on device", str(path))

    import pyarrow.parquet as pq
    monkeypatch.setattr(pq, "write_table", full)
    assert main(["metadetect", *map(str, files), "-o", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    # One line for the failed exposure, naming the part it could not write.
    (line,) = [ln for ln in err.splitlines() if "No space left on device" in ln]
    assert "part-f000000" in line and ".tmp" not in line
    assert not list(out.glob("part-*")) and not list(out.glob(".*.tmp"))


def _descendants(pid):
    out = []
    for child in _children(pid):
        out += [child] + _descendants(child)
    return out


@pytest.fixture(scope="module")
def many_exposures(tmp_path_factory):
    """40 small exposures: enough work that a run is still going well after its first unit."""
    return _write_exposures(tmp_path_factory.mktemp("many"), 20)


@pytest.mark.slow   # a LocalCluster takes 5-50 s to start on a busy 2-core machine
@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM", "Ctrl-C"])
def test_no_dask_worker_outlives_a_killed_parent(many_exposures, tmp_path, how):
    """`metadetect --scheduler local-dask`: once its workers run units, killing the parent
    (SIGKILL, SIGTERM, or Ctrl-C to the whole process group) leaves no process behind within a
    few seconds, and SIGTERM and Ctrl-C stop with the one-line message, no traceback."""
    pytest.importorskip("dask.distributed")
    out = tmp_path / "cat.parquet"
    proc = subprocess.Popen([sys.executable, "-m", "bsm_ml.cli", "metadetect",
                             str(many_exposures), "-o", str(out), "--jobs", "2", "--scheduler",
                             "local-dask", "--no-progress"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 180
    while not list(out.glob("part-*.parquet")):           # the workers are running units
        assert proc.poll() is None and time.time() < deadline, "no unit finished"
        time.sleep(0.05)
    workers = _descendants(proc.pid)
    assert len(workers) >= 2
    t0 = time.time()
    if how == "Ctrl-C":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(getattr(signal, how))
    _, err = proc.communicate(timeout=60)
    stop_s = time.time() - t0
    deadline = time.time() + 10
    while any(_alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers), "a worker survived its parent"
    assert len(_parts(out)) < 40, "the run finished before it was killed: nothing was tested"
    if how != "SIGKILL":
        # About 2 s on a machine at load 15; the bound leaves room for a busier one.
        assert proc.returncode == 130 and stop_s < 15, (proc.returncode, stop_s)
        assert b"Traceback" not in err and b"interrupted" in err, err.decode()[-2000:]


@pytest.mark.slow   # starts a Dask cluster (5-30 s on a busy 2-core machine)
def test_killed_client_of_an_external_scheduler_leaves_no_queued_work(many_exposures, tmp_path):
    """`metadetect --scheduler tcp://...` (the multi-machine path): the workers belong to the
    cluster and stay up when the command is killed, but the scheduler forgets the killed run's
    units at once; only the unit already running finishes (and writes its part atomically)."""
    import logging

    dd = pytest.importorskip("dask.distributed")
    cluster = dd.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                              dashboard_address=None, silence_logs=logging.CRITICAL)
    client = dd.Client(cluster)
    try:
        out = tmp_path / "cat.parquet"
        proc = subprocess.Popen([sys.executable, "-m", "bsm_ml.cli", "metadetect",
                                 str(many_exposures), "-o", str(out), "--scheduler",
                                 cluster.scheduler_address, "--no-progress"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 180
        while not list(out.glob("part-*.parquet")):
            assert proc.poll() is None and time.time() < deadline, "no unit finished"
            time.sleep(0.05)
        workers = list(client.scheduler_info()["workers"])
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        n_killed = len(_parts(out))

        def n_tasks():
            return client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))

        def n_running():
            return sum(client.run(lambda dask_worker: len(dask_worker.state.executing)).values())

        deadline = time.time() + 10
        while n_tasks() and time.time() < deadline:
            time.sleep(0.05)
        assert n_tasks() == 0, "the scheduler kept the killed run's units"
        deadline = time.time() + 120
        while n_running() and time.time() < deadline:    # the unit in flight runs to its end
            time.sleep(0.1)
        n_done = len(_parts(out))
        time.sleep(5)                                    # a queued unit would start and finish
        assert len(_parts(out)) == n_done <= n_killed + 1 < 40
        assert list(client.scheduler_info()["workers"]) == workers   # the cluster's, still up
    finally:
        client.close()
        cluster.close()
