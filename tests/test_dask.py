"""Sweeps on an existing Dask cluster (``--scheduler ADDRESS``, issue 27): real ``dask
scheduler`` and ``dask worker`` processes, reached only through the scheduler's address. A
sweep there gives the local run's rows, and so does one whose worker is killed (SIGKILL) with a
chunk in flight: a lost worker costs only time. An address where no scheduler answers is one
line and an exit at once. The sweep is tiny (16 rows of 5 s at dt = 0.01, a chunk per 2 rows):
the workers' start and compile dominate."""

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import pmlum_jax
from pmlum_jax.cli import main
from pmlum_jax.sweep import load_results, run_sweep

pytestmark = pytest.mark.filterwarnings("ignore")  # distributed's warnings on a lost worker

TOML = """
name = "dask"
seed = 2
preset = "AAP1"
[base]
sb_margin = 0.3
link_m_feedback = true
[run]
dt = 0.01
t_final = 5.0
chunk_size = 2
samples = 16
[axes.qd0_3]
uniform = [-0.05, 0.05]
"""
START_S = 60  # longest wait for the scheduler and its workers to start


def _spawn(tmp, name, *args):
    """A ``distributed`` command line in its own process, importing this checkout's pmlum_jax."""
    with open(tmp / f"{name}.log", "w") as log:
        return subprocess.Popen([sys.executable, "-m", *args], env=_env(), stdout=log, stderr=subprocess.STDOUT)


def _env():
    root = str(Path(pmlum_jax.__file__).resolve().parent.parent)
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """``(address, workers)``: a scheduler and two one-thread workers (no nanny, so a killed
    worker stays lost), stopped at the end."""
    from dask.distributed import Client

    tmp = tmp_path_factory.mktemp("cluster")
    info = tmp / "scheduler.json"
    scheduler = "distributed.cli.dask_scheduler --host 127.0.0.1 --port 0 --no-dashboard --scheduler-file"
    procs = [_spawn(tmp, "scheduler", *scheduler.split(), str(info))]
    try:
        deadline = time.monotonic() + START_S
        while not info.exists():
            assert procs[0].poll() is None and time.monotonic() < deadline, (tmp / "scheduler.log").read_text()
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        worker = f"distributed.cli.dask_worker {address} --nthreads 1 --no-nanny --no-dashboard --local-directory"
        procs += [_spawn(tmp, f"worker{i}", *worker.split(), str(tmp)) for i in range(2)]
        with Client(address, timeout=START_S) as c:
            c.wait_for_workers(2, timeout=START_S)
        yield address, procs[1:]
    finally:
        _stop(procs[1:])  # the workers first: without their scheduler they would wait for it
        _stop(procs[:1])


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The sweep file and the local run's rows."""
    path = tmp_path_factory.mktemp("def") / "dask.toml"
    path.write_text(TOML)
    return path, run_sweep(str(path), progress=False)


def test_sweep_on_an_external_scheduler_gives_the_local_rows(cluster, local):
    address, _ = cluster
    path, expected = local
    pd.testing.assert_frame_equal(run_sweep(str(path), scheduler=address, progress=False), expected)
    from distributed.client import _get_global_client

    assert _get_global_client() is None  # the sweep's client is closed, and no longer the default


def test_sweep_from_inside_a_running_event_loop(cluster, local):
    """As in a notebook, whose event loop runs while a cell calls the sweep."""
    address, _ = cluster
    path, expected = local

    async def cell():
        return run_sweep(str(path), scheduler=address, progress=False)

    pd.testing.assert_frame_equal(asyncio.run(cell()), expected)


def test_sweep_survives_a_worker_killed_mid_sweep(cluster, local, tmp_path):
    """The sweep runs as the command line does. The first worker the scheduler gives a chunk is
    stopped (SIGSTOP, so it can finish nothing); if the scheduler still counts a chunk on it,
    that chunk is lost with it (SIGKILL), else it goes on (SIGCONT) and the next one is tried."""
    from dask.distributed import Client

    address, workers = cluster
    path, expected = local
    out = tmp_path / "out"
    with Client(address, timeout=START_S) as c:
        pids = c.run(os.getpid)  # worker address -> its process
        assert len(pids) == 2, "a worker was lost before this test"
        sweep = subprocess.Popen(
            [sys.executable, "-m", "pmlum_jax", "sweep", str(path), "--out", str(out), "--scheduler", address],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            deadline, lost = time.monotonic() + START_S, ()
            while not lost:
                assert sweep.poll() is None, f"the sweep ended before a worker was lost: {sweep.communicate()}"
                assert time.monotonic() < deadline, "no worker received a chunk"
                busy = [w for w, keys in c.processing().items() if keys]
                if busy:
                    victim = next(p for p in workers if p.pid == pids[busy[0]])
                    victim.send_signal(signal.SIGSTOP)
                    time.sleep(0.2)  # what it sent before it stopped reaches the scheduler
                    lost = c.processing().get(busy[0], ())
                    victim.send_signal(signal.SIGKILL if lost else signal.SIGCONT)
                time.sleep(0.01)
            victim.wait(timeout=10)
            stdout, stderr = sweep.communicate(timeout=120)
        finally:
            if sweep.poll() is None:
                sweep.kill()
                sweep.communicate()
    assert sweep.returncode == 0, stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["executor"] == "dask"
    pd.testing.assert_frame_equal(load_results(out)[0], expected)


def test_an_address_without_a_scheduler_is_one_line_and_exits_at_once(tmp_path):
    """Nothing is left behind to close at exit: a ``Client`` whose connection failed held the
    exit 20 s, then printed a ``TimeoutError``."""
    path = tmp_path / "s.toml"
    path.write_text(TOML)
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "pmlum_jax", "sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler", "x"],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(
        "pmlum: error: --scheduler x: could not connect to a Dask scheduler there (ValueError: missing port number"
    ), r.stderr
    assert time.perf_counter() - t0 < 15
    assert not (tmp_path / "o" / "manifest.json").exists()


def test_a_worker_is_not_taken_for_a_scheduler(cluster, tmp_path, capsys):
    from dask.distributed import Client

    path = tmp_path / "s.toml"
    path.write_text(TOML)
    with Client(cluster[0], timeout=START_S) as c:
        worker = next(iter(c.scheduler_info()["workers"]))
    assert main(["sweep", str(path), "--scheduler", worker]) == 2
    err = capsys.readouterr().err
    assert err == f"pmlum: error: --scheduler {worker}: a Dask Worker answers there, not a scheduler\n"
