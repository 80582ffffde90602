"""Sweeps and tuning on an existing Dask cluster (``--scheduler ADDRESS``, issues 27 and 26):
real ``dask scheduler`` and ``dask worker`` processes, reached only through the scheduler's
address, and a ``LocalCluster``. A sweep there gives the local run's rows, and so does one whose
worker is killed (SIGKILL) with a chunk in flight: a lost worker costs only time. A tuning run
there writes the local run's tables and values bit for bit, and so does one whose worker is
killed while it runs one of an iteration's candidates. An address where no scheduler answers is
one line and an exit at once. The sweep is tiny (16 rows of 5 s at dt = 0.01, a chunk per 2
rows), and so is the tuning run on its rows (a task per candidate on 2 rows): the workers'
start and compile dominate."""

import asyncio
import json
import os
import pickle
import signal
import subprocess
import sys
import threading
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
ITERS = 12
TUNE = f"--tune P --iters {ITERS} --train-rows 4 --rows 2 --pairs 1 --check-every {ITERS} --check-rows 2"
TUNE += " --held-out-rows 2 --no-progress"  # checks only at the start and the end: in between, iterations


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


def _tune(path, out, *more) -> list[str]:
    """The tiny tuning run on the sweep's rows, into ``out``."""
    return ["tune", str(path), *TUNE.split(), "--out", str(out), *more]


def _written(out) -> dict:
    """What a tuning run wrote in ``out``, read back exactly, but its wall times and its command line."""
    tables = {n: pd.read_csv(out / n, float_precision="round_trip") for n in ("history.csv", "checks.csv")}
    tables["comparison.csv"] = pd.read_csv(out / "comparison.csv", float_precision="round_trip").drop(columns="wall_s")
    toml = [line for line in (out / "tuned.toml").read_text().splitlines() if not line.startswith("command = ")]
    return dict(tables, toml=toml)


def _assert_same_run(found, expected):
    assert found["toml"] == expected["toml"]
    for name in ("history.csv", "checks.csv", "comparison.csv"):
        pd.testing.assert_frame_equal(found[name], expected[name], check_exact=True)


def _kill_a_worker_with_a_task(c, running, ready=lambda: True):
    """Stop (SIGSTOP, so it can finish nothing) the first worker the scheduler gives a task once
    ``ready()`` is not None; if the scheduler still counts a task on it, that task is lost with
    it (SIGKILL), else it goes on (SIGCONT) and the next one is tried. ``running()`` asserts the
    run has not ended. Returns the killed worker's process id and what ``ready()`` said while
    that worker held its task."""
    pids = c.run(os.getpid)  # worker address -> its process
    assert len(pids) >= 2, "no worker left to take over a lost task"
    deadline = time.monotonic() + START_S
    while True:
        running()
        assert time.monotonic() < deadline, "no worker received a task"
        busy = [w for w, keys in c.processing().items() if keys] if ready() is not None else []
        if busy:
            pid = pids[busy[0]]
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.2)  # what it sent before it stopped reaches the scheduler
            lost, seen = c.processing().get(busy[0], ()), ready()
            os.kill(pid, signal.SIGKILL if lost else signal.SIGCONT)
            if lost:
                return pid, seen
        time.sleep(0.01)


def _tune_killing_a_worker(c, address, path, out) -> int:
    """The tiny tuning run on ``address`` as the command line runs it (in a thread), a worker
    killed with one of an iteration's candidates: once the checkpoint holds the start's check,
    the tasks are iterations' until the last. Returns the iteration that lost its task."""
    checkpoint = out / "checkpoint_es.pkl"

    def iteration():  # the iteration in flight (the checkpoint is replaced atomically)
        if checkpoint.exists():
            with open(checkpoint, "rb") as f:
                return pickle.load(f)[1].iterations

    def running():
        assert run.is_alive(), f"the run ended (exit {rc}) before a worker was lost"

    rc = []
    run = threading.Thread(target=lambda: rc.append(main(_tune(path, out, "--scheduler", address))))
    run.start()
    try:
        _, it = _kill_a_worker_with_a_task(c, running, iteration)
    finally:
        run.join(timeout=120)
    assert rc == [0]
    return it


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """``(address, workers)``: a scheduler and three one-thread workers (no nanny, so a killed
    worker stays lost: one for the sweep's kill, one for tuning's, one to finish), stopped at the end."""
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
        procs += [_spawn(tmp, f"worker{i}", *worker.split(), str(tmp)) for i in range(3)]
        with Client(address, timeout=START_S) as c:
            c.wait_for_workers(3, timeout=START_S)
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


@pytest.fixture(scope="module")
def tuned_locally(local, tmp_path_factory):
    """What the tiny tuning run writes when it runs in this process."""
    out = tmp_path_factory.mktemp("tune") / "local"
    assert main(_tune(local[0], out)) == 0
    return _written(out)


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_sweep_on_an_external_scheduler_gives_the_local_rows(cluster, local):
    address, _ = cluster
    path, expected = local
    pd.testing.assert_frame_equal(run_sweep(str(path), scheduler=address, progress=False), expected)
    from distributed.client import _get_global_client

    assert _get_global_client() is None  # the sweep's client is closed, and no longer the default


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_sweep_from_inside_a_running_event_loop(cluster, local):
    """As in a notebook, whose event loop runs while a cell calls the sweep."""
    address, _ = cluster
    path, expected = local

    async def cell():
        return run_sweep(str(path), scheduler=address, progress=False)

    pd.testing.assert_frame_equal(asyncio.run(cell()), expected)


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_tuning_on_an_external_scheduler_equals_the_local_run(cluster, local, tuned_locally, tmp_path):
    assert main(_tune(local[0], tmp_path / "o", "--scheduler", cluster[0])) == 0
    _assert_same_run(_written(tmp_path / "o"), tuned_locally)


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_sweep_survives_a_worker_killed_mid_sweep(cluster, local, tmp_path):
    """The sweep runs as the command line does. The first worker the scheduler gives a chunk is
    stopped (SIGSTOP, so it can finish nothing); if the scheduler still counts a chunk on it,
    that chunk is lost with it (SIGKILL), else it goes on (SIGCONT) and the next one is tried."""
    from dask.distributed import Client

    address, workers = cluster
    path, expected = local
    out = tmp_path / "out"
    with Client(address, timeout=START_S) as c:
        sweep = subprocess.Popen(
            [sys.executable, "-m", "pmlum_jax", "sweep", str(path), "--out", str(out), "--scheduler", address],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

        def running():
            assert sweep.poll() is None, f"the sweep ended before a worker was lost: {sweep.communicate()}"

        try:
            pid, _ = _kill_a_worker_with_a_task(c, running)
            next(p for p in workers if p.pid == pid).wait(timeout=10)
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


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_a_worker_is_not_taken_for_a_scheduler(cluster, tmp_path, capsys):
    from dask.distributed import Client

    path = tmp_path / "s.toml"
    path.write_text(TOML)
    with Client(cluster[0], timeout=START_S) as c:
        worker = next(iter(c.scheduler_info()["workers"]))
    assert main(["sweep", str(path), "--scheduler", worker]) == 2
    err = capsys.readouterr().err
    assert err == f"pmlum: error: --scheduler {worker}: a Dask Worker answers there, not a scheduler\n"


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_tuning_survives_a_worker_killed_mid_iteration(cluster, local, tuned_locally, tmp_path):
    from dask.distributed import Client

    with Client(cluster[0], timeout=START_S) as c:
        assert _tune_killing_a_worker(c, cluster[0], local[0], tmp_path / "o") < ITERS
    _assert_same_run(_written(tmp_path / "o"), tuned_locally)


@pytest.mark.slow  # a LocalCluster of its own: its start, its workers' compile, the new worker's (20 s here)
def test_tuning_on_a_local_cluster_survives_a_killed_worker(local, tuned_locally, tmp_path):
    """A ``LocalCluster``'s worker killed: its nanny starts a new one, which the run uses too."""
    from dask.distributed import Client, LocalCluster

    with (
        LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc,
        Client(lc) as c,
    ):
        assert _tune_killing_a_worker(c, lc.scheduler_address, local[0], tmp_path / "o") < ITERS
    _assert_same_run(_written(tmp_path / "o"), tuned_locally)


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_tuning_on_dask_stops_on_sigterm_in_one_line_and_resumes(cluster, local, tuned_locally, tmp_path):
    """SIGTERM while the run waits for an iteration's tasks: exit 143, one line, the best so far
    written (an interrupted ``client.gather`` printed the tracebacks of its pending tasks); the
    same command resumes and ends where the local run does."""
    out = tmp_path / "o"
    args = _tune(local[0], out, "--scheduler", cluster[0])
    run = subprocess.Popen(
        [sys.executable, "-m", "pmlum_jax", *args],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + START_S
        while not (out / "checkpoint_es.pkl").exists():  # the start's check is done: iterations run
            assert run.poll() is None, f"the run ended before its first checkpoint: {run.communicate()}"
            assert time.monotonic() < deadline, "no checkpoint"
            time.sleep(0.01)
        run.send_signal(signal.SIGTERM)
        stderr = run.communicate(timeout=60)[1]
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 143 and stderr.count("\n") == 1, stderr
    assert stderr.startswith("pmlum: terminated: best parameters so far in "), stderr
    assert main(args) == 0
    _assert_same_run(_written(out), tuned_locally)


@pytest.mark.slow  # the external cluster's processes (their start and compile: ~10 s)
def test_tuning_refuses_an_address_without_a_scheduler(cluster, local, tmp_path, capsys):
    from dask.distributed import Client

    with Client(cluster[0], timeout=START_S) as c:
        worker = next(iter(c.scheduler_info()["workers"]))
    for address, why in (
        ("x", "could not connect to a Dask scheduler there (ValueError: missing port number"),
        (worker, "a Dask Worker answers there, not a scheduler"),
    ):
        assert main(_tune(local[0], tmp_path / "o", "--scheduler", address)) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"pmlum: error: --scheduler {address}: {why}") and err.count("\n") == 1, err
        assert not (tmp_path / "o" / "run.json").exists()  # refused before anything was written


@pytest.mark.parametrize("command", ["sweep", "tune"])
def test_executor_local_with_a_scheduler_is_one_line(command, local, tmp_path, capsys):
    args = (
        _tune(local[0], tmp_path / "o") if command == "tune" else ["sweep", str(local[0]), "--out", str(tmp_path / "o")]
    )
    assert main([*args, "--executor", "local", "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err
    assert (
        err == "pmlum: error: '--scheduler' tcp://127.0.0.1:8786 runs on Dask: it cannot go with '--executor local'\n"
    )
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # a LocalCluster of its own, started by the run, and its workers' compile (15 s here)
def test_tuning_on_a_local_cluster_equals_the_local_run(local, tuned_locally, tmp_path):
    assert main(_tune(local[0], tmp_path / "o", "--executor", "dask")) == 0
    _assert_same_run(_written(tmp_path / "o"), tuned_locally)
