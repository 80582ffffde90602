"""``pmlum report``: the Monte Carlo robustness report of a sweep result folder."""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import UserError
from ..io import prepare_out_dir
from ..report import completeness, robustness_report, status_counts
from ..sweep import load_results


def cmd_report(a):
    """``pmlum report DIR [--out OUT]``: the robustness report of a sweep result folder."""
    src = Path(a.dir)
    if src.is_file():
        raise UserError(
            f"'{src}' is a file, not a sweep result folder; pass the folder that "
            f"'pmlum sweep' wrote (its --out, default results/<name>)"
        )
    if not src.is_dir():
        raise UserError(f"sweep result folder '{src}' does not exist")
    if not any(src.rglob("*.parquet")):
        raise UserError(f"no parquet files in '{src}'")
    if a.bins < 1:
        raise UserError(f"'--bins' must be an integer >= 1, got {a.bins}")
    out = prepare_out_dir(Path(a.out) if a.out else src / "report", reuse=True)  # before any work
    df, manifest = load_results(src)
    incomplete = completeness(df, manifest)
    if incomplete:
        print(
            f"pmlum: warning: {incomplete}; the report covers the finished rows only "
            f"(re-run the sweep command to finish it)",
            file=sys.stderr,
        )
    axes = list(manifest.get("axes", []))
    paths = robustness_report(df, axes, out, bins=a.bins, incomplete=incomplete)
    if incomplete:
        print(incomplete)
    k = int(status_counts(df)["count"].iloc[0])
    print(f"{len(df)} trajectories, {k} converged; axes: {', '.join(axes) if axes else 'none'}")
    print(f"wrote {len(paths)} files to {paths['report.md'].parent}")


def register(sub):
    """Add ``pmlum report DIR [--out OUT] [--bins N]`` to the ``pmlum`` subparsers."""
    p = sub.add_parser("report", help="Monte Carlo robustness report of a sweep result folder")
    p.add_argument("dir", help="sweep result folder (parquet files and manifest)")
    p.add_argument("--out", help="output folder (default: DIR/report)")
    p.add_argument(
        "--bins",
        type=int,
        default=10,
        help="axes with more distinct values are binned into this many bins (default 10)",
    )
    p.set_defaults(func=cmd_report)
