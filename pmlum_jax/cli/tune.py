"""``pmlum tune SWEEP.toml --tune NAME ...``: tune controller options on a sweep's conditions."""

from __future__ import annotations

import shlex
import sys
import time

from ..cluster import executor_of
from ..errors import UserError
from ..io import new_out_dir, prepare_out_dir


def _settings(a):
    from ..tuning import Settings

    return Settings(
        iters=a.iters,
        train_rows=a.train_rows,
        rows=a.rows,
        pairs=a.pairs,
        sigma=a.sigma,
        lr=a.lr,
        check_every=a.check_every,
        check_rows=a.check_rows,
        seed=a.seed,
    )


def check_args(a):
    """Everything checkable before a rollout: the file, the names and ranges, the budget, the
    torque bound, the objective, the training and shifted rows (one line each, exit 2).
    Returns ``(definition, settings, ranges, methods, conditions)``, the last the keywords of
    :func:`~pmlum_jax.tuning.tune` for the objective and the rows."""
    import math

    from ..sweep import load_definition
    from ..tuning import METHODS, Pool, conditions, make_space, parse_ranges

    s = _settings(a)
    s.check()
    executor_of(a.executor, a.scheduler)
    if a.held_out_rows < 1:
        raise UserError(f"'--held-out-rows' must be an integer >= 1, got {a.held_out_rows}")
    if a.tau_max is not None and not (math.isfinite(a.tau_max) and a.tau_max > 0):
        raise UserError(f"'--tau-max' must be a finite torque > 0 N m, got {a.tau_max:g}")
    if not (math.isfinite(a.w_tau) and a.w_tau >= 0):
        raise UserError(f"'--w-tau' must be a finite number >= 0, got {a.w_tau:g}")
    if not (math.isfinite(a.w_fail) and a.w_fail >= 1):
        raise UserError(f"'--w-fail' must be a finite number >= 1, got {a.w_fail:g}")
    methods = METHODS if a.method == "all" else (a.method,)
    d = load_definition(a.file)
    if not d.random_axes:
        raise UserError(f"{a.file}: has no random axes (uniform or normal): no rows to hold out")
    ranges = parse_ranges(a.range)
    make_space(d, a.tune, ranges, Pool.draw(d, 1, d.seed + 1))
    example = "model_error=-0.2:0.2"
    rows = dict(
        objective=a.objective,
        train=a.train_file,
        widen=parse_ranges(a.widen, "--widen", example),
        shift=parse_ranges(a.shift, "--shift", example),
        shift_file=a.shift_file,
    )
    conditions(d, a.tune, ranges, **rows)
    return d, s, ranges, methods, rows


def cmd_tune(a):
    from ..tuning import ood_text, tune

    d, s, ranges, methods, rows = check_args(a)
    out = prepare_out_dir(a.out if a.out else new_out_dir(f"tune-{d.name}"), reuse=True)
    command = "pmlum " + " ".join(shlex.quote(x) for x in sys.argv[1:]) if sys.argv[1:2] == ["tune"] else ""
    t0 = time.perf_counter()
    try:
        res = tune(
            d,
            a.tune,
            ranges=ranges,
            methods=methods,
            settings=s,
            held_out_rows=a.held_out_rows,
            tau_max=a.tau_max,
            w_tau=a.w_tau,
            w_fail=a.w_fail,
            **rows,
            out=out,
            progress=not a.no_progress,
            command=command,
            executor=a.executor,
            scheduler=a.scheduler,
        )
    except KeyboardInterrupt:
        toml = out / "tuned.toml"
        saved = f"best parameters so far in {toml}" if toml.exists() else "no parameters tuned yet"
        raise KeyboardInterrupt(f"{saved}; re-run the same command to resume") from None
    print(f"tuned {', '.join(a.tune)} on {d.source} in {time.perf_counter() - t0:.0f} s")
    print(res["table"].to_markdown(index=False, floatfmt=".4g"))
    for m, v in res["values"].items():
        print(f"  {m}: " + ", ".join(f"{k} = {x}" for k, x in v.items()))
    if len(methods) > 1:
        print(f"tuned.toml holds {res['chosen']}'s result, the lowest validation objective")
    print(ood_text(res["pools"], res["ood"], res["bias"]))
    print(
        f"wrote {out}/tuned.toml, comparison.md, comparison.csv, ood.md, ood.csv, bias.csv, history.csv, "
        "checks.csv, progress.png"
    )


def register(sub):
    """Add ``pmlum tune`` to the ``pmlum`` subparsers."""
    from ..tuning import TUNABLE, Settings

    d = Settings()
    s = sub.add_parser(
        "tune",
        help="tune controller options on a sweep's conditions (ES, CMA-ES or random search on the real "
        "closed loop) and compare with the defaults on held-out rows",
        description="Tune continuous controller options on the rows of a sweep definition: training, "
        "validation and held-out rows are drawn from its axes with the seeds seed+1, +2, +3. The objective "
        "per row: t_converged / t_final if converged, else w_fail + a grade; plus w_tau * max(0, "
        "max_abs_tau / tau_max - 1); --objective says how a candidate's row scores become its objective. "
        "Training rows may come from a wider distribution (--widen, --train-file) than the one judged. Every "
        "run also judges the defaults and each result out of distribution, on shifted rows (--shift, "
        "--shift-file; default: twice each random axis's half-width around its centre, clipped to the values "
        "the axis accepts), side by side with the held-out rows (ood.md), and estimates the simulation "
        "optimization bias: each result's objective on fresh rows of its training distribution minus that on "
        "its training rows. Writes tuned.toml (for --params) to --out; re-running the same command resumes; "
        "Ctrl-C writes the best parameters so far.",
    )
    s.add_argument("file", help="sweep definition with random axes, e.g. sweeps/mc_aap1_robust.toml")
    s.add_argument(
        "--tune",
        nargs="+",
        required=True,
        metavar="NAME",
        help=f"options to tune: {', '.join(TUNABLE)}; P, D shared, or P_1, D_2, ... per link",
    )
    s.add_argument(
        "--range",
        action="append",
        metavar="NAME=LO:HI",
        help="search interval of one option, inside its declared range (default: the declared range "
        "where bounded, else [start/4, 4 start])",
    )
    s.add_argument("--method", default="es", choices=("es", "cma", "random", "all"), help="default es")
    s.add_argument("--iters", type=int, default=d.iters, help=f"iterations (default {d.iters})")
    s.add_argument("--train-rows", type=int, default=d.train_rows, help=f"training rows (default {d.train_rows})")
    s.add_argument("--rows", type=int, default=d.rows, help=f"training rows per iteration (default {d.rows})")
    s.add_argument("--pairs", type=int, default=d.pairs, help=f"perturbation pairs per iteration (default {d.pairs})")
    s.add_argument("--sigma", type=float, default=d.sigma, help="ES smoothing in the normalised space")
    s.add_argument("--lr", type=float, default=d.lr, help="Adam step in the normalised space")
    s.add_argument("--check-every", type=int, default=d.check_every, help="iterations between validation checks")
    s.add_argument("--check-rows", type=int, default=d.check_rows, help="validation rows")
    s.add_argument("--held-out-rows", type=int, default=1024, help="held-out rows of the comparison")
    s.add_argument("--tau-max", type=float, help="torque bound [N m] (default: the start's p95 on validation rows)")
    s.add_argument("--w-tau", type=float, default=1.0, help="weight of the torque excess (default 1)")
    s.add_argument("--w-fail", type=float, default=3.0, help="cost of a row that does not converge (default 3)")
    s.add_argument(
        "--objective",
        default="mean",
        metavar="KIND",
        help="mean (default: the mean row score), cvar:ALPHA (the mean of the worst ALPHA fraction of the rows' "
        "scores, 0 < ALPHA <= 1; EPOpt's CVaR) or worst:AXIS (the largest per-level mean score over the levels "
        "of a grid axis of the file, e.g. worst:dist)",
    )
    s.add_argument(
        "--train-file",
        metavar="FILE",
        help="draw the training rows from this sweep file instead (same [run] dt and t_final; its [base] "
        "sets the options not tuned); validation and held-out rows stay the file's",
    )
    s.add_argument(
        "--widen",
        action="append",
        metavar="AXIS=LO:HI",
        help="train on a random axis drawn uniform in [LO, HI) instead (training rows only; repeatable), "
        "e.g. model_error=-0.3:0.3",
    )
    s.add_argument(
        "--shift",
        action="append",
        metavar="AXIS=LO:HI",
        help="the shifted rows draw this random axis uniform in [LO, HI) (repeatable; the other axes as in "
        "the file); default: every random axis at twice its half-width",
    )
    s.add_argument(
        "--shift-file",
        metavar="FILE",
        help="draw the shifted rows from this sweep file (same [run] dt and t_final; --shift applies to it)",
    )
    s.add_argument("--seed", type=int, default=0, help="seed of the directions and the minibatches")
    s.add_argument("--out", help="output folder (default: a new folder under results/); resumes a run there")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument(
        "--executor",
        choices=("local", "dask"),
        help="local (default) or dask: each iteration's candidates are tasks on a Dask LocalCluster; the "
        "result is the local run's, bit for bit",
    )
    s.add_argument("--scheduler", help="address of a dask.distributed scheduler (implies --executor dask)")
    s.set_defaults(func=cmd_tune)
