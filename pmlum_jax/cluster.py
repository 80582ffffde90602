"""Dask for sweeps and tuning: which executor a command runs on (:func:`executor_of`), a client
of a running scheduler (``--scheduler ADDRESS``) or of a new ``LocalCluster`` (``--executor
dask``; :func:`dask_client`), and a map over it that keeps the order (:func:`dask_map`)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import os

from .errors import UserError

DASK_CONNECT_TIMEOUT = 10.0  # seconds a Dask scheduler has to answer (--scheduler)
EXECUTORS = ("local", "dask")


def executor_of(executor, scheduler) -> str:
    """The executor a command runs on: ``executor`` (``local`` or ``dask``; None: ``dask``
    with a ``scheduler``, else ``local``). One-line refusals: another name, or ``local``
    with a scheduler (whose address would be ignored)."""
    if executor is None:
        return "local" if scheduler is None else "dask"
    if executor not in EXECUTORS:
        raise UserError(f"'--executor' must be local or dask, got {executor!r}")
    if executor == "local" and scheduler is not None:
        raise UserError(f"'--scheduler' {scheduler} runs on Dask: it cannot go with '--executor local'")
    return executor


def dask_client(scheduler):
    """A ``dask.distributed`` client of ``scheduler`` (an address; ``None``: a new
    ``LocalCluster``) and the cluster it started, or a one-line :class:`UserError` when no
    scheduler answers there within :data:`DASK_CONNECT_TIMEOUT` (whatever answers instead).

    The client is ``distributed``'s default one while it is open (``as_completed`` looks the
    default up). The scheduler is asked who it is before the client is built: a client whose
    connection failed would hold the interpreter's exit for twice the timeout, then print a
    ``TimeoutError``."""
    import logging

    from dask.distributed import Client, LocalCluster

    if scheduler is None:
        cluster = LocalCluster(
            n_workers=min(2, os.cpu_count() or 1), threads_per_worker=1, processes=True, dashboard_address=None
        )
        return Client(cluster), cluster
    quiet = [logging.getLogger(n) for n in ("distributed", "tornado", "asyncio")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.CRITICAL + 1)  # a failed connect logs tracebacks of its own
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as pool:  # its own event loop, beside any running one
            kind = pool.submit(asyncio.run, _identity(scheduler)).result().get("type")
        client = Client(scheduler, timeout=DASK_CONNECT_TIMEOUT) if kind == "Scheduler" else None
    except Exception as e:  # OSError, TimeoutError, and whatever a foreign server's bytes raise
        msg = " ".join(str(e).split())[:200] or "no reason given"
        raise UserError(
            f"--scheduler {scheduler}: could not connect to a Dask scheduler there "
            f"({type(e).__name__}: {msg}; waited at most {DASK_CONNECT_TIMEOUT:g} s)"
        ) from None
    finally:
        for q, level in zip(quiet, levels):
            q.setLevel(level)
    if client is None:
        raise UserError(f"--scheduler {scheduler}: a Dask {kind} answers there, not a scheduler")
    return client, None


async def _identity(address) -> dict:
    """What the ``distributed`` server at ``address`` says it is (``type``: ``Scheduler``, ...),
    asked with the security settings (TLS) a client would use."""
    from distributed.comm import connect
    from distributed.security import Security

    comm = await connect(address, timeout=DASK_CONNECT_TIMEOUT, **Security().get_connection_args("client"))
    try:
        await comm.write({"op": "identity", "reply": True})
        reply = await asyncio.wait_for(comm.read(), DASK_CONNECT_TIMEOUT)
    finally:
        comm.abort()
    return reply if isinstance(reply, dict) else {"type": type(reply).__name__}


def dask_map(client, fn, items, **kwargs) -> list:
    """``[fn(x, **kwargs) for x in items]`` as tasks of ``client``, in the order of ``items``.
    A task whose worker is lost is run again on another (Dask's own retry), so ``fn`` must be
    pure: the same input gives the same result wherever it runs. Ctrl-C or SIGTERM while it
    waits stops it with nothing printed."""
    from dask.distributed import as_completed

    futures = client.map(fn, items, pure=False, **kwargs)
    place = {fut.key: i for i, fut in enumerate(futures)}
    out = [None] * len(futures)
    for fut in as_completed(futures):  # not client.gather: interrupted, it leaves tasks that print tracebacks
        out[place[fut.key]] = fut.result()
    return out
