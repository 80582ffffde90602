"""``pmlum bench``: throughput of the closed loop against NumPy and SciPy baselines."""

from __future__ import annotations

from ..bench import run


def register(sub):
    """Add ``pmlum bench`` to the ``pmlum`` subparsers."""
    p = sub.add_parser("bench", help="throughput of the closed loop against NumPy and SciPy baselines")
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke test, not a measurement)")
    p.set_defaults(func=cmd_bench)


def cmd_bench(a):
    df, extra = run(quick=a.quick)
    df = df.rename(columns={"rate": "traj-steps/s", "run_s": "run s (median)", "compile_s": "compile s"})
    print(df.to_markdown(index=False, floatfmt=".3g"))
    for k, v in extra.items():
        print(f"{k}: {v if not isinstance(v, float) else f'{v:.3g}'}")
