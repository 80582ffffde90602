"""``pmlum sweep``: run a sweep definition (TOML) into a result folder, or ``--dry-run`` it.

The folder is locked while the sweep writes to it (a second sweep there stops at once), and a
sweep larger than the memory available (``--max-memory``) is refused before any row is built."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import UserError
from ..sweep import dry_run, load_definition, read_params, run_sweep, summarize


def register(sub):
    """Add ``pmlum sweep`` to the ``pmlum`` subparsers."""
    p = sub.add_parser("sweep", help="run a sweep definition (TOML) into a result folder")
    p.add_argument("file", help="sweep definition, e.g. sweeps/mc_aap1.toml")
    p.add_argument("--out", help="result folder (default results/<name>)")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print rows, chunking and a time estimate (from this machine's record of the sweep's compiled shapes, "
        "or a short timing of each)",
    )
    p.add_argument("--chunk-size", type=int, help="rows per compiled call (default from the file)")
    p.add_argument("--executor", choices=("local", "dask"), help="local (default) or dask (a LocalCluster)")
    p.add_argument("--scheduler", help="address of a dask.distributed scheduler (implies --executor dask)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace results of a different definition (or of chunks that are not this definition's)",
    )
    p.add_argument(
        "--params", help="TOML file whose [base] table overrides the definition's (e.g. tuned.toml from 'pmlum tune')"
    )
    p.add_argument(
        "--max-memory",
        type=float,
        metavar="GB",
        help="memory the sweep's rows and results may take (default: what this machine has available now); "
        "a larger sweep is refused before any row is built",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(a):
    params = read_params(a.params) if a.params else None
    if a.max_memory is not None and not a.max_memory > 0:
        raise UserError(f"'--max-memory' must be a number of GB > 0, got {a.max_memory:g}")
    d = load_definition(a.file, params, max_bytes=None if a.max_memory is None else a.max_memory * 1e9)
    for key in params or ():
        shadow = [ax for ax in d.axes if ax == key or (key in ("P", "D") and ax.startswith(key + "_"))]
        if shadow:
            print(
                f"pmlum: warning: --params: '{key}' is an axis of {a.file}"
                f"{' (' + ', '.join(shadow) + ')' if shadow != [key] else ''}, the file's value is not used",
                file=sys.stderr,
            )
    if a.chunk_size is not None:
        if a.chunk_size < 1:
            raise UserError(f"'--chunk-size' must be >= 1, got {a.chunk_size}")
        d = d.with_run(chunk_size=a.chunk_size)
    if a.dry_run:
        print(dry_run(d))
        return
    out = Path(a.out) if a.out else Path("results") / d.name
    try:
        df = run_sweep(
            d, out, scheduler=a.scheduler, executor=a.executor, overwrite=a.overwrite, progress=not a.no_progress
        )
    except KeyboardInterrupt:
        raise KeyboardInterrupt(_interrupted(out)) from None
    print(summary_markdown(df))
    print(f"wrote {len(df)} rows to {out}")


def summary_markdown(df) -> str:
    """The sweep's summary table (:func:`~pmlum_jax.sweep.summarize`), counts as integers."""
    table = summarize(df)
    table["value"] = [f"{v:d}" if isinstance(v, int) else f"{v:.4g}" for v in table["value"]]
    return table.to_markdown(index=False, disable_numparse=True, colalign=("left", "right"))


def _interrupted(out: Path) -> str:
    """What an interrupted sweep left in ``out``, as the one line ``pmlum`` prints."""
    try:
        m = json.loads((out / "manifest.json").read_text())
        return f"{m['rows_done']} of {m['rows']} rows done; re-run the same command to resume"
    except (OSError, ValueError, KeyError):
        return "re-run the same command to resume"
