"""A sweep's result folder (issue 18): chunks that record their definition, refused foreign or
duplicate rows with or without a manifest, unfinished sweeps still read, the folder's lock,
re-running a row from the manifest, the size check before any row is built, Dask schedulers
that do not answer. One tiny sweep shape (AAP1, 6 rows a chunk, 1 500 steps) serves every test,
the shape tests/test_sweep.py compiles too."""

import json
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pmlum_jax import cluster
from pmlum_jax.cli import main
from pmlum_jax.errors import UserError
from pmlum_jax.io import folder_lock
from pmlum_jax.sweep import dry_run, load_definition, load_results, rerun_row, run_sweep
from pmlum_jax.sweep import run as sweep_run

TOML = """
name = "folder"
seed = 5
preset = "AAP1"
[base]
sb_margin = 0.3
link_m_feedback = true
[run]
dt = 0.02
t_final = 30.0
chunk_size = 6
samples = 12
[axes.qd0_3]
uniform = [{lo}, 0.05]
"""


def sweep_file(folder, lo=-0.05):
    path = folder / f"s{lo}.toml"
    path.write_text(TOML.format(lo=lo))
    return path


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A finished sweep of 12 rows in 2 chunks: (definition file, folder, results)."""
    base = tmp_path_factory.mktemp("folder")
    path = sweep_file(base)
    df = run_sweep(str(path), base / "out", progress=False)
    return path, base / "out", df


@pytest.fixture
def copy(done, tmp_path):
    """A copy of the finished folder to tamper with."""
    shutil.copytree(done[1], tmp_path / "out")
    return tmp_path / "out"


def one_error_line(capsys):
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err.strip()


def test_chunks_record_their_definition_and_the_table_is_unchanged(done):
    path, out, df = done
    manifest = json.loads((out / "manifest.json").read_text())
    for i in range(2):
        f = out / "chunks" / f"chunk_{i:06d}.parquet"
        meta = sweep_run.chunk_meta(f)
        assert meta["hash"] == manifest["hash"] == load_definition(str(path)).hash
        assert meta["chunk"] == i and meta["rows"] == 6
        assert pq.read_table(f, columns=["row"]).column("row").to_pylist() == list(range(6 * i, 6 * i + 6))
    # the same rows, columns and bits as a sweep kept in memory: nothing here changes a result
    pd.testing.assert_frame_equal(df, run_sweep(str(path), progress=False))
    assert "hash" not in df.columns and "chunk" not in df.columns


def test_other_definition_is_refused_without_manifest(done, copy):
    (copy / "manifest.json").unlink()
    other = sweep_file(copy.parent, lo=-0.04)
    with pytest.raises(UserError, match="different sweep definition .*--overwrite") as e:
        run_sweep(str(other), copy, progress=False)
    assert "\n" not in str(e.value)
    # the same definition resumes from its chunks without computing any
    run_sweep(str(done[0]), copy, progress=False)
    assert load_results(copy)[1]["rows_skipped"] == 12
    new = run_sweep(str(other), copy, progress=False, overwrite=True)
    assert sweep_run.chunk_meta(copy / "chunks" / "chunk_000001.parquet")["hash"] == load_definition(str(other)).hash
    assert new["qd0_3"].min() >= -0.04


def test_chunks_of_an_older_pmlum_jax_are_refused_by_a_run_and_read(done, copy):
    for f in (copy / "chunks").glob("chunk_*.parquet"):
        pd.read_parquet(f).to_parquet(f, index=False)  # as written before chunks recorded their sweep
    assert sweep_run.chunk_meta(f) is None
    with pytest.raises(UserError, match="recorded their sweep definition.*--overwrite"):
        run_sweep(str(done[0]), copy, progress=False)
    pd.testing.assert_frame_equal(load_results(copy)[0], done[2])  # their rows are checked, and right


def test_a_chunk_replaced_by_another_is_refused_by_load_report_and_run(done, copy, capsys):
    shutil.copy(copy / "chunks" / "chunk_000000.parquet", copy / "chunks" / "chunk_000001.parquet")
    with pytest.raises(UserError, match=r"chunk_000001.parquet holds rows 0-5, not the rows 6-11"):
        load_results(copy)
    assert main(["report", str(copy)]) == 2
    line = one_error_line(capsys)
    assert line.startswith("pmlum: error: ") and "chunk_000001.parquet holds rows 0-5, not the rows 6-11" in line
    with pytest.raises(UserError, match="holds rows 0-5.*--overwrite"):
        run_sweep(str(done[0]), copy, progress=False)


def test_an_unfinished_sweep_still_loads_and_reports(done, copy, capsys):
    (copy / "chunks" / "chunk_000001.parquet").unlink()
    manifest = json.loads((copy / "manifest.json").read_text())
    (copy / "manifest.json").write_text(json.dumps(dict(manifest, status="interrupted", rows_done=6)))
    df, _ = load_results(copy)
    pd.testing.assert_frame_equal(df, done[2].iloc[:6])
    (copy / "manifest.json").write_text(json.dumps(manifest))  # a missing chunk of a sweep called complete
    with pytest.raises(UserError, match="chunk_000001.parquet is missing .1 of 2 chunks., though .* complete"):
        load_results(copy)
    (copy / "manifest.json").write_text(json.dumps(dict(manifest, status="interrupted", rows_done=6)))
    assert main(["report", str(copy)]) == 0
    assert capsys.readouterr().err.startswith("pmlum: warning: incomplete: 6 of 12 rows (sweep status 'interrupted')")


def test_duplicate_rows_are_refused_without_a_definition(tmp_path, capsys):
    (tmp_path / "chunks").mkdir()
    frame = pd.DataFrame({"row": np.arange(4), "status": "timeout", "t_converged": np.nan})
    for i in range(2):
        frame.to_parquet(tmp_path / "chunks" / f"chunk_{i:06d}.parquet", index=False)
    (tmp_path / "manifest.json").write_text(json.dumps({"rows": 8, "status": "complete", "axes": []}))
    with pytest.raises(UserError, match="row ids are not unique .8 rows, 4 distinct"):
        load_results(tmp_path)
    assert main(["report", str(tmp_path)]) == 2
    assert "row ids are not unique" in one_error_line(capsys)


def test_rerun_row_takes_the_manifest_definition(done):
    _, out, df = done
    d = load_results(out)[1]["definition"]
    again = rerun_row(d, 7)
    for k in ("t1", "t_converged", "final_q_error_3", "max_abs_tau", "status", "qd0_3"):
        assert again[k] == df.iloc[7][k] or (pd.isna(again[k]) and pd.isna(df.iloc[7][k])), k
    assert load_definition(d).hash == load_results(out)[1]["hash"]


def test_a_second_sweep_on_a_folder_in_use_stops_at_once(done, copy):
    with folder_lock(copy, sweep_run.LOCK_NAME, "sweep"):
        t0 = time.perf_counter()
        with pytest.raises(UserError, match="in use by another sweep") as e:
            run_sweep(str(done[0]), copy, progress=False)
        assert time.perf_counter() - t0 < 2 and "\n" not in str(e.value)
    # a holder that dies (SIGKILL: no clean-up) leaves its lock file, which the next sweep takes over
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time, filelock; lock = filelock.FileLock(sys.argv[1]); lock.acquire(); "
            "print('held', flush=True); time.sleep(60)",
            str(copy / sweep_run.LOCK_NAME),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(UserError, match="in use by another sweep"):
            run_sweep(str(done[0]), copy, progress=False)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
        holder.stdout.close()
    assert (copy / sweep_run.LOCK_NAME).exists()
    run_sweep(str(done[0]), copy, progress=False)
    assert load_results(copy)[1]["status"] == "complete"


def test_a_sweep_larger_than_memory_is_refused_before_building_rows(tmp_path, capsys):
    big = tmp_path / "big.toml"
    big.write_text(TOML.format(lo=-0.05).replace("samples = 12", "samples = 1000000000"))
    t0 = time.perf_counter()
    with pytest.raises(UserError, match=r"'run.samples' makes 1,000,000,000 rows, about 592 GB") as e:
        load_definition(str(big))
    assert time.perf_counter() - t0 < 1 and "--max-memory" in str(e.value)
    assert main(["sweep", str(big), "--dry-run"]) == 2
    assert one_error_line(capsys).startswith(f"pmlum: error: {big}: 'run.samples' makes 1,000,000,000 rows")
    grid = {"name": "g", "preset": "AAP1", "axes": {"eta1": {"linspace": [0.1, 0.9, 10**9]}}}
    with pytest.raises(UserError, match="'axes.eta1' makes 1,000,000,000 rows"):
        load_definition(grid)
    small = sweep_file(tmp_path)
    with pytest.raises(UserError, match="more than the 1e-06 GB allowed"):
        load_definition(str(small), max_bytes=1000)
    assert len(load_definition(str(small), max_bytes=10**6).rows) == 12


def _garbage_server():
    """A TCP server on a free local port that answers every connection with bytes that are
    not Dask's protocol; returns its port."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()

    def serve():
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            try:
                conn.sendall(b"\xff" * 64 + b"HTTP/1.1 400 Bad Request\r\n\r\n")
                time.sleep(0.2)
            finally:
                conn.close()

    threading.Thread(target=serve, daemon=True).start()
    return srv


def test_dask_scheduler_that_does_not_answer_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cluster, "DASK_CONNECT_TIMEOUT", 1.0)
    path = sweep_file(tmp_path)
    srv = _garbage_server()
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    free_port = closed.getsockname()[1]
    closed.close()  # nothing listens there now
    try:
        for address in (f"tcp://127.0.0.1:{srv.getsockname()[1]}", f"tcp://127.0.0.1:{free_port}"):
            t0 = time.perf_counter()
            assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler", address]) == 2
            line = one_error_line(capsys)
            assert line.startswith(
                f"pmlum: error: --scheduler {address}: could not connect to a Dask scheduler there ("
            ), line
            assert time.perf_counter() - t0 < 15
    finally:
        srv.close()
    assert not (tmp_path / "o" / "manifest.json").exists()  # refused before anything was written


def test_dry_run_estimate_is_within_2x_of_the_sweep_and_a_second_needs_no_compile(done, tmp_path, monkeypatch):
    monkeypatch.setenv("PMLUM_JAX_TIMINGS", str(tmp_path / "timings.json"))  # no record of this machine yet
    path = tmp_path / "many.toml"
    path.write_text(TOML.format(lo=-0.05).replace("samples = 12", "samples = 240"))  # 40 chunks of the shared shape
    d = load_definition(str(path))

    def estimate():
        line = dry_run(d)
        return float(re.search(r"estimated ([\d.e+]+) s here", line).group(1)), line

    est, line = estimate()  # calibrated: the shape's compile is this process's (the fixture compiled it)
    assert "timed now over 1500 steps" in line
    walls = []
    for out in ("out", "again"):  # the faster of two: the machine may be shared
        t0 = time.perf_counter()
        run_sweep(d, tmp_path / out, progress=False)
        walls.append(time.perf_counter() - t0)
    wall = min(walls)
    assert 0.5 <= est / wall <= 2, (line, wall)
    t0 = time.perf_counter()
    again, line = estimate()  # from the sweep's own record: nothing compiled or run
    assert "from the sweep of" in line and time.perf_counter() - t0 < 0.5
    assert 0.5 <= again / wall <= 2, (line, wall)
