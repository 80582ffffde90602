"""Running sweeps and storing their results.

Rows are cut into chunks of at most ``chunk_size``, of equal sizes; each chunk is one call of
:func:`~pmlum_jax.simulation.rollout_batch` (padded to one size, so the function is
compiled once per sweep shape, and sharded across the devices). Metrics accumulate in the
scan carry, nothing is stored per step. Results are written as one Parquet file per chunk,
atomically, beside a ``manifest.json``; re-running the same definition on the same folder
skips finished chunks, and an interrupted sweep is marked so in its manifest.

A result folder describes itself: each chunk file records, in its Parquet key-value metadata
(key ``pmlum_jax``), the hash of its definition, its chunk number and row count, and holds its
row ids in the ``row`` column. A run refuses a folder whose chunks belong to another definition
or hold rows other than the ones the definition assigns to them, with or without a manifest;
:func:`load_results` refuses duplicate or foreign rows (missing chunks, an unfinished sweep,
are allowed). A lock file (:data:`LOCK_NAME`) keeps a second sweep out of a folder in use.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from .. import __version__
from ..cluster import dask_client, executor_of
from ..errors import UserError
from ..io import folder_lock, lock_held
from ..simulation import STATUSES, rollout_batch
from ..stats import outcome_summary
from . import timing
from .definition import SweepDefinition, load_definition
from .rows import chunk_rows, plan_chunks, rows_scenario

METRICS = (
    "t1",
    "t_switch",
    "n_cycles",
    "n_approach",
    "t_first_entry",
    "t_converged",
    "final_endpoint_error",
    "max_abs_tau",
    "A_first",
    "T_first",
    "q_pl_cycle1",
    "v_pl_cycle1",
)
CALIBRATION_STEPS = 200  # fewest steps of the dry run's timing of each compiled shape (dry_run)
CALIBRATION_ROW_STEPS = 10**6  # row-steps of that timing, if the horizon has them
CACHE_LOAD = 0.25  # a compiled rollout's load from the compilation cache over its compile (README: 1.5 s / 6.7 s)
SWEEP_OVERHEAD_S = 0.1  # a sweep's own work besides its chunks: manifest, versions, reading the chunks back
LAYOUT = "balanced"  # how rows are cut into chunks (plan_chunks); a result folder records it
LOCK_NAME = ".sweep.lock"  # in a result folder: held (an OS file lock) while a sweep writes there
META_KEY = b"pmlum_jax"  # a chunk file's Parquet key-value metadata: definition hash, chunk, rows


def run_chunk(d: SweepDefinition, rows: pd.DataFrame, size: int | None = None) -> pd.DataFrame:
    """Metrics of one chunk of rows: one call of the compiled, vmapped rollout.

    The batch is padded to ``size`` rows (default ``run.chunk_size``; at least 2), repeating
    its last row, so every chunk has one shape; :func:`~pmlum_jax.simulation.rollout_batch`
    shards it across the devices.
    """
    return _collect(*_launch(d, rows, d.run.chunk_size if size is None else size))


def _launch(d: SweepDefinition, rows: pd.DataFrame, size: int):
    """Start a chunk: JAX dispatches asynchronously, so this returns while it runs."""
    batch, B = rows_scenario(d, rows)
    pad = np.concatenate([np.arange(B), np.full(max(size, 2) - B, B - 1)])
    return rows, B, rollout_batch(jax.tree.map(lambda x: x[pad], batch), d.run.n_steps)


def _collect(rows: pd.DataFrame, B: int, met) -> pd.DataFrame:
    """The table of a chunk started by :func:`_launch` (waits for it)."""
    met = jax.tree.map(lambda x: np.asarray(x)[:B], met)
    out = rows.reset_index(drop=True).copy()
    for k in METRICS:
        out[k] = met[k]
    for i in range(met["final_q_error"].shape[1]):
        out[f"final_q_error_{i + 1}"] = met["final_q_error"][:, i]
    out["status"] = np.asarray(STATUSES)[met["status"]]
    return out


def _run_local(d, rows, chunks, pending, finish):
    """The chunks one after another, each started before the previous one's table is built
    and written, so the host's work overlaps the next chunk's computation. What each compiled
    shape cost is recorded for the dry run (:mod:`.timing`)."""
    running, size = None, chunk_rows(chunks)
    compiled, done_at = [], []  # per pending chunk: compile seconds of its launch, time it was written
    with timing.CompileClock() as clock:
        t0 = time.perf_counter()
        for i in pending:
            c = clock.seconds
            started = (i, _launch(d, rows.loc[chunks[i]], size))
            compiled.append(clock.seconds - c)
            if running is not None:
                finish(running[0], _collect(*running[1]))
                done_at.append(time.perf_counter())
            running = started
        if running is not None:
            finish(running[0], _collect(*running[1]))
            done_at.append(time.perf_counter())
    _record(d, rows, chunks, pending, size, compiled, np.diff([t0] + done_at))


def _record(d, rows, chunks, pending, size, compiled, intervals):
    """Each link count's compile seconds and seconds per step (host work included) of a local
    run: chunk j's interval holds its run and the launch (compile) of chunk j + 1."""
    if not len(pending):
        return
    nxt = list(compiled[1:]) + [0.0]
    run_s = [iv - c for iv, c in zip(intervals, nxt)]
    run_s[0] -= compiled[0]
    by_links: dict[int, list[int]] = {}
    for j, i in enumerate(pending):
        by_links.setdefault(_links(d, rows.loc[chunks[i][:1]]), []).append(j)

    def compile_s(key, js):  # nothing compiled: the process had it already; keep the machine's figure
        seen = max(compiled[j] for j in js)
        old = timing.read(key) if seen < 0.01 else None
        return round(old["compile_s"] if old else seen, 4)

    timing.write(
        {
            (key := timing.shape_key(d, links, size)): {
                "compile_s": compile_s(key, js),
                "step_s": float(np.median([max(run_s[j], 0.0) for j in js])) / d.run.n_steps,
                "chunks": len(js),
                "source": "sweep",
            }
            for links, js in by_links.items()
        }
    )


def _write_atomic(df: pd.DataFrame, path: Path, meta: dict | None = None):
    """``df`` as a Parquet file, written under a temporary name and renamed; ``meta`` goes into
    the file's key-value metadata under :data:`META_KEY` (the table's columns are unchanged)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    table = pa.Table.from_pandas(df, preserve_index=False)
    if meta is not None:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), META_KEY: json.dumps(meta).encode()})
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def chunk_meta(path) -> dict | None:
    """What a chunk file records of its sweep (``hash``, ``chunk``, ``rows``, ``layout``,
    ``pmlum_jax``), read from its Parquet footer; ``None`` for a chunk written before chunk
    files recorded it."""
    import pyarrow.parquet as pq

    try:
        meta = pq.read_schema(path).metadata or {}
    except Exception as e:  # pyarrow's errors for a truncated or foreign file
        raise UserError(f"{path} is not a readable Parquet file ({' '.join(str(e).split())[:200]})") from None
    return json.loads(meta[META_KEY]) if META_KEY in meta else None


def _chunk_files(folder: Path) -> dict[int, Path]:
    """The chunk files of a result folder by chunk number (its file name)."""
    files = {}
    for f in sorted((folder / "chunks").glob("chunk_*.parquet")):
        m = re.fullmatch(r"chunk_(\d+)\.parquet", f.name)
        if m is None:
            raise UserError(f"{f} is not a chunk file of a sweep (chunk_NNNNNN.parquet)")
        files[int(m.group(1))] = f
    return files


def _ids(ids) -> str:
    """Row ids as short ranges, e.g. ``0-7, 16``."""
    ids = np.asarray(ids)
    if len(ids) == 0:
        return "none"
    breaks = np.flatnonzero(np.diff(ids) != 1) + 1
    parts = [f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in np.split(ids, breaks)]
    return ", ".join(parts[:4]) + (", ..." if len(parts) > 4 else "")


def _check_chunks(folder: Path, d: SweepDefinition, chunks: list[np.ndarray], ids_of=None) -> dict:
    """Check every chunk file of ``folder`` against the definition ``d`` and its chunk plan:
    each holds exactly the rows ``d`` assigns to its chunk number, and records ``d``'s hash.

    Returns ``{chunk: Path}`` of the files; raises :class:`UserError` (one line) for a chunk of
    another definition or with other rows, and returns ``None`` in place of the dict when every
    file is of the older kind that records no hash (the caller decides). ``ids_of(path)`` reads
    a file's row ids (default: its ``row`` column).
    """
    import pyarrow.parquet as pq

    files = _chunk_files(folder)
    h, row_ids = d.hash, d.rows["row"].to_numpy()
    legacy = []
    for i, f in files.items():
        meta = chunk_meta(f)
        if meta is None:
            legacy.append(f)
        elif meta.get("hash") != h:
            raise UserError(f"{f} holds results of a different sweep definition (hash {meta.get('hash')} != {h})")
        if i >= len(chunks):
            raise UserError(f"{f} is chunk {i}, but the sweep definition has {len(chunks)} chunks")
        ids = ids_of(f) if ids_of is not None else pq.read_table(f, columns=["row"]).column("row").to_numpy()
        want = row_ids[chunks[i]]
        if not np.array_equal(np.asarray(ids), want):
            raise UserError(
                f"{f} holds rows {_ids(ids)}, not the rows {_ids(want)} the definition assigns to chunk {i}"
            )
    if legacy and len(legacy) < len(files):
        raise UserError(f"{legacy[0]} records no sweep definition, unlike the other chunks of {folder}")
    return None if legacy else files


def _write_json(obj, path: Path):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


def _chunk_path(out: Path, i: int) -> Path:
    return out / "chunks" / f"chunk_{i:06d}.parquet"


def _versions() -> dict:
    import importlib.metadata as md

    return {p: md.version(p) for p in ("jax", "jaxlib", "numpy", "pandas", "pyarrow")} | {"pmlum_jax": __version__}


def run_sweep(
    definition,
    out=None,
    *,
    chunk_size=None,
    scheduler=None,
    executor=None,
    overwrite=False,
    progress=True,
    max_bytes=None,
) -> pd.DataFrame:
    """Run a sweep and return its results, one row per trajectory.

    definition: a TOML path, a dict, a manifest's ``definition`` or a :class:`SweepDefinition`
    (see :func:`load_definition`; ``max_bytes`` bounds its size there). out: result folder
    (``None``: keep everything in memory). executor: ``local`` (in-process) or ``dask``
    (``scheduler`` an address of a running ``dask.distributed`` scheduler, or ``None`` to
    start a ``LocalCluster``); ``None``: ``dask`` with a scheduler, else ``local``
    (:func:`~pmlum_jax.cluster.executor_of`). A folder holding chunks of a different definition (by its
    manifest or by the hash each chunk records), chunks with other rows than the definition
    assigns them, or chunks of a pmlum_jax that recorded no hash, is refused unless
    ``overwrite`` (its chunks are then deleted); a folder another sweep is writing to is
    refused at once (:data:`LOCK_NAME`).
    """
    d = load_definition(definition, max_bytes=max_bytes)
    if chunk_size is not None:
        if int(chunk_size) < 1:
            raise UserError(f"'--chunk-size' must be >= 1, got {chunk_size}")
        d = d.with_run(chunk_size=int(chunk_size))
    executor = executor_of(executor, scheduler)
    if out is None:
        return _run(d, None, executor, scheduler, overwrite, progress)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"'--out' {out}: cannot create this folder ({e.strerror or e})") from None
    with folder_lock(out, LOCK_NAME, "sweep"):
        return _run(d, out, executor, scheduler, overwrite, progress)


def _prepare_folder(d: SweepDefinition, out: Path, chunks, overwrite: bool):
    """Refuse (or with ``overwrite`` empty) a folder holding results that are not ``d``'s."""
    h = d.hash
    manifest_path = out / "manifest.json"
    why = None
    if manifest_path.exists():
        try:
            old = read_manifest(manifest_path)
        except UserError as e:
            if not overwrite:
                raise UserError(f"{e}; use --overwrite or another --out") from None
            old = {}
        if old.get("hash") != h:
            why = f"results of a different sweep definition (hash {old.get('hash')} != {h})"
        elif old.get("layout") != LAYOUT:
            why = "results of chunks of an older layout (rows were cut into chunks differently)"
    if why is None:
        try:
            if _check_chunks(out, d, chunks) is None:
                why = "chunks written before chunk files recorded their sweep definition (an older pmlum_jax)"
        except UserError as e:
            if not overwrite:
                raise UserError(f"{e}; use --overwrite or another --out") from None
            why = str(e)
    if why is not None:
        if not overwrite:
            raise UserError(f"{out} holds {why}; use --overwrite or another --out")
        shutil.rmtree(out / "chunks", ignore_errors=True)


def _run(d: SweepDefinition, out: Path | None, executor, scheduler, overwrite, progress) -> pd.DataFrame:
    rows = d.rows
    chunks = plan_chunks(d, rows)
    h = d.hash
    t_start = time.time()
    done: dict[int, pd.DataFrame] = {}
    if out is not None:
        _prepare_folder(d, out, chunks, overwrite)
    client = cluster = None
    if executor == "dask":
        client, cluster = dask_client(scheduler)
    try:
        if out is not None:
            (out / "chunks").mkdir(parents=True, exist_ok=True)
            manifest = dict(
                definition=d.to_dict(),
                hash=h,
                versions=_versions(),
                seed=d.seed,
                rows=len(rows),
                chunks=len(chunks),
                chunk_size=d.run.chunk_size,
                chunk_rows=chunk_rows(chunks),
                layout=LAYOUT,
                axes=list(d.axes),
                devices=[str(x) for x in jax.devices()],
                executor=executor,
                status="running",
                started=time.strftime("%Y-%m-%dT%H:%M:%S"),
            )
            _write_json(manifest, out / "manifest.json")
            pending = [i for i in range(len(chunks)) if not _chunk_path(out, i).exists()]
        else:
            pending = list(range(len(chunks)))
        skipped = sum(len(chunks[i]) for i in range(len(chunks)) if i not in pending)
        bar = _progress(len(rows), skipped, progress)

        def finish(i, frame):
            if out is not None:
                meta = {"hash": h, "chunk": i, "rows": len(frame), "layout": LAYOUT, "pmlum_jax": __version__}
                _write_atomic(frame, _chunk_path(out, i), meta)
            else:
                done[i] = frame
            bar.update(len(frame))

        try:
            if executor == "local":
                _run_local(d, rows, chunks, pending, finish)
            else:
                _run_dask(client, d, rows, chunks, pending, finish)
        except KeyboardInterrupt:  # finished chunks are on disk; the ones in flight are dropped
            bar.close()
            if out is not None:
                for tmp in (out / "chunks").glob(f".chunk_*.{os.getpid()}.tmp"):
                    tmp.unlink(missing_ok=True)
                rows_done = sum(len(c) for i, c in enumerate(chunks) if _chunk_path(out, i).exists())
                manifest.update(
                    status="interrupted",
                    rows_done=rows_done,
                    wall_s=round(time.time() - t_start, 3),
                    interrupted=time.strftime("%Y-%m-%dT%H:%M:%S"),
                )
                _write_json(manifest, out / "manifest.json")
            raise
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    bar.close()
    if out is None:
        return pd.concat([done[i] for i in sorted(done)], ignore_index=True)
    manifest.update(
        status="complete",
        wall_s=round(time.time() - t_start, 3),
        rows_done=len(rows),
        rows_computed=len(rows) - skipped,
        rows_skipped=skipped,
    )
    _write_json(manifest, out / "manifest.json")
    return _load(out, manifest, d, chunks)[0]


def _run_dask(client, d, rows, chunks, pending, finish):
    from dask.distributed import as_completed

    size = chunk_rows(chunks)
    futures = {client.submit(run_chunk, d, rows.loc[chunks[i]], size, pure=False): i for i in pending}
    for fut in as_completed(futures):
        finish(futures[fut], fut.result())


def _progress(total, initial, enabled):
    from tqdm.auto import tqdm

    return tqdm(
        total=total, initial=initial, unit="row", unit_scale=True, disable=not enabled, desc="sweep", smoothing=0.1
    )


def load_results(path) -> tuple[pd.DataFrame, dict]:
    """A result folder as one DataFrame (sorted by ``row``) and its manifest.

    The rows are checked first: every chunk file must hold exactly the rows its manifest's
    definition assigns to it and record that definition's hash, and no row id may appear twice
    (a folder whose manifest holds no definition is checked for duplicates only). Chunks may be
    missing from an unfinished sweep (``pmlum report`` says so), not from one its manifest
    calls complete; anything else is refused with a one-line
    :class:`~pmlum_jax.errors.UserError`. A manifest that says ``running`` though no sweep
    holds the folder's lock (:data:`LOCK_NAME`; the sweep was killed) is returned as
    ``interrupted``.
    """
    path = Path(path)
    manifest_path = path / "manifest.json"
    if not manifest_path.exists():
        raise UserError(f"{path} is not a sweep result folder (no manifest.json)")
    manifest = read_manifest(manifest_path)
    if manifest.get("status") == "running" and lock_held(path / LOCK_NAME) is False:
        manifest["status"] = "interrupted"  # no sweep holds the folder's lock: it was killed
    d = chunks = None
    if "definition" in manifest:
        try:
            d = load_definition(manifest["definition"], max_bytes=math.inf)  # its rows exist: no size bound
        except UserError as e:
            raise UserError(f"{manifest_path}: its definition is not valid ({e})") from None
        if manifest.get("hash") not in (None, d.hash):
            raise UserError(f"{manifest_path}: hash {manifest.get('hash')} is not its definition's ({d.hash})")
        chunks = plan_chunks(d, d.rows)
    return _load(path, manifest, d, chunks)


def read_manifest(path: Path) -> dict:
    """A result folder's ``manifest.json``; a one-line :class:`UserError` naming it when it is
    not a JSON object (not JSON, not UTF-8 text, cut short)."""
    try:
        manifest = json.loads(path.read_text())
    except ValueError as e:
        raise UserError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise UserError(f"{path} is not valid JSON for a manifest (not an object)")
    return manifest


def _load(path: Path, manifest: dict, d, chunks) -> tuple[pd.DataFrame, dict]:
    files = _chunk_files(path)
    if not files:
        raise UserError(f"{path} holds no finished chunks yet")
    frames = {i: pd.read_parquet(f) for i, f in files.items()}
    if d is not None:
        _check_chunks(path, d, chunks, ids_of=lambda f: frames[int(f.stem[6:])]["row"].to_numpy())
        missing = [i for i in range(len(chunks)) if i not in files]
        if missing and manifest.get("status") == "complete":
            raise UserError(
                f"{_chunk_path(path, missing[0])} is missing ({len(missing)} of {len(chunks)} chunks), though "
                f"{path / 'manifest.json'} says the sweep is complete; re-run the sweep command to compute them again"
            )
    df = pd.concat([frames[i] for i in sorted(frames)], ignore_index=True)
    if "row" in df:
        dup = df["row"].duplicated(keep=False)
        if dup.any():
            raise UserError(
                f"{path}: row ids are not unique ({len(df)} rows, {df['row'].nunique()} distinct ids; "
                f"row {df['row'][dup].iloc[0]} appears {int((df['row'] == df['row'][dup].iloc[0]).sum())} times)"
            )
    return df.sort_values("row", kind="stable").reset_index(drop=True), manifest


def rerun_row(definition, row: int) -> dict:
    """Re-run one row of a sweep alone; its metrics equal the sweep's row bit for bit.

    definition: the sweep's TOML path, or what its result folder's manifest holds
    (``load_results(folder)[1]["definition"]``), or anything else :func:`load_definition`
    takes. row: the row id (the ``row`` column).
    """
    d = load_definition(definition)
    rows = d.rows
    if not 0 <= row < len(rows):
        raise UserError(f"'row' must be in [0, {len(rows) - 1}], got {row}")
    return run_chunk(d, rows.iloc[[row]], 2).iloc[0].to_dict()


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """The sweep's summary table (from :func:`pmlum_jax.stats.outcome_summary`): success
    rate, quantiles of t_converged and final endpoint error, counts per status (the counts as
    integers: the ``value`` column holds Python ints and floats)."""
    o = outcome_summary(df)
    rows = [("rows", o["n"]), ("success rate", o["success_rate"])]
    rows += [(f"t_converged p{p}", o[f"t_converged_p{p}"]) for p in (10, 50, 90)]
    rows += [(f"final_endpoint_error p{p}", o[f"final_endpoint_error_p{p}"]) for p in (10, 50, 90)]
    rows += [(f"status {s}", o[f"status_{s}"]) for s in STATUSES]
    return pd.DataFrame(rows, columns=["quantity", "value"], dtype=object)


def dry_run(d: SweepDefinition) -> str:
    """Row count, chunking and a time estimate for this machine, in seconds.

    Each compiled shape of the sweep (one per link count: every chunk is padded to one size)
    is costed from what this machine recorded of it (:mod:`.timing`: the last sweep or dry run
    of the same shape), without compiling anything. A shape without a record is timed here and
    recorded: the first chunk of its rows runs at the sweep's padded size, twice, for
    :data:`CALIBRATION_ROW_STEPS` row-steps (at least :data:`CALIBRATION_STEPS` steps, at most
    the horizon), so that the call's fixed cost is small against its steps; the first call
    compiles (or loads from the compilation cache) and runs, the second only runs. A timing
    over the whole horizon has compiled the sweep's own shape into the compilation cache, so
    the sweep's compile is then costed at :data:`CACHE_LOAD` of it. A chunk's
    host work (its scenario and table) is timed too: the sweep overlaps it with the next
    chunk's computation, so a chunk takes the longer of the two.

    The estimate: each link count's compile seconds plus its chunks' steps at the step time,
    plus :data:`SWEEP_OVERHEAD_S`.
    """
    rows = d.rows
    chunks = plan_chunks(d, rows)
    n_steps = d.run.n_steps
    size = chunk_rows(chunks)
    k = min(n_steps, max(CALIBRATION_STEPS, CALIBRATION_ROW_STEPS // size))
    by_links: dict[int, list[int]] = {}
    for i, c in enumerate(chunks):
        by_links.setdefault(_links(d, rows.loc[c[:1]]), []).append(i)
    est, compile_s, sources, new = SWEEP_OVERHEAD_S, [], [], {}
    for links, group in by_links.items():
        key = timing.shape_key(d, links, size)
        rec = timing.read(key)
        if rec is None:
            rec = new[key] = _calibrate(d, rows.loc[chunks[group[0]]], size, k)
            sources.append(f"timed now over {k} steps")
        else:
            sources.append(f"the {rec.get('source', 'sweep')} of {rec.get('when', '?')}")
        compile_s.append(rec["compile_s"])
        est += rec["compile_s"] + len(group) * n_steps * rec["step_s"]
    timing.write(new)
    rate = len(chunks) * size * n_steps / max(est - sum(compile_s) - SWEEP_OVERHEAD_S, 1e-9)
    return (
        f"{d.source}: {len(rows)} rows ({', '.join(d.axes) or 'no axes'}), "
        f"{len(chunks)} chunks of {size} rows (<= {d.run.chunk_size}), {n_steps} steps of "
        f"{d.run.dt} s each; estimated {est:.{1 if est < 100 else 0}f} s here ({rate:.2g} trajectory-steps/s, compile "
        f"{' + '.join(f'{c:.1f}' for c in compile_s)} s for {len(by_links)} link "
        f"count{'s' if len(by_links) > 1 else ''}; from {', '.join(dict.fromkeys(sources))})"
    )


def _calibrate(d: SweepDefinition, rows: pd.DataFrame, size: int, k: int) -> dict:
    """Compile seconds and seconds per step (host work included) of one chunk's shape, timed
    over ``k`` steps (see :func:`dry_run`)."""
    import io

    times, host = [], []
    for _ in range(2):  # the second of each: no first-call costs
        t = time.perf_counter()
        batch, B = rows_scenario(d, rows)
        pad = np.concatenate([np.arange(B), np.full(max(size, 2) - B, B - 1)])
        batch = jax.tree.map(lambda x, pad=pad: x[pad], batch)
        t1 = time.perf_counter()
        met = jax.block_until_ready(rollout_batch(batch, k))
        t2 = time.perf_counter()
        _collect(rows, B, met).to_parquet(io.BytesIO(), index=False)
        times.append(t2 - t1)
        host.append(time.perf_counter() - t2 + t1 - t)
    host = host[1]
    compile_s = max(times[0] - times[1], 0.0)
    if k == d.run.n_steps and jax.config.jax_compilation_cache_dir:
        compile_s *= CACHE_LOAD  # this compiled the sweep's own shape: the sweep loads it from the cache
    return {
        "compile_s": round(compile_s, 4),
        "step_s": max(times[1] / k, host / d.run.n_steps),  # the sweep overlaps the two
        "source": "dry run",
    }


def _links(d: SweepDefinition, rows: pd.DataFrame) -> int:
    """The link count of a chunk's rows (one preset per chunk)."""
    from ..model import PRESETS

    preset = rows["preset"].iloc[0] if "preset" in rows else d.preset
    return len(PRESETS[preset]) if preset is not None else len(d.arm["m"])
