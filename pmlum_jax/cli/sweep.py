"""``pmlum sweep``: run a sweep definition (TOML) into a result folder, or ``--dry-run`` it."""

from __future__ import annotations

from pathlib import Path

from ..errors import UserError
from ..sweep import dry_run, load_definition, read_params, run_sweep, summarize


def register(sub):
    """Add ``pmlum sweep`` to the ``pmlum`` subparsers."""
    p = sub.add_parser("sweep", help="run a sweep definition (TOML) into a result folder")
    p.add_argument("file", help="sweep definition, e.g. sweeps/mc_aap1.toml")
    p.add_argument("--out", help="result folder (default results/<name>)")
    p.add_argument("--dry-run", action="store_true", help="print rows, chunking and a time estimate")
    p.add_argument("--chunk-size", type=int, help="rows per compiled call (default from the file)")
    p.add_argument("--executor", default="local", choices=("local", "dask"))
    p.add_argument("--scheduler", help="address of a dask.distributed scheduler (implies --executor dask)")
    p.add_argument("--overwrite", action="store_true", help="replace results of a different definition")
    p.add_argument("--params", help="TOML file whose [base] table overrides the definition's "
                   "(e.g. tuned.toml from 'pmlum tune')")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(a):
    d = load_definition(a.file, read_params(a.params) if a.params else None)
    if a.chunk_size is not None:
        if a.chunk_size < 1:
            raise UserError(f"'--chunk-size' must be >= 1, got {a.chunk_size}")
        d = dict(d, run=dict(d["run"], chunk_size=a.chunk_size))
    if a.dry_run:
        print(dry_run(d))
        return
    out = Path(a.out) if a.out else Path("results") / d["name"]
    df = run_sweep(d, out, scheduler=a.scheduler, executor=a.executor, overwrite=a.overwrite,
                   progress=not a.no_progress)
    print(summarize(df).to_markdown(index=False, floatfmt=".4g"))
    print(f"wrote {len(df)} rows to {out}")
