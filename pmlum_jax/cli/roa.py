"""``pmlum roa``: maps of where the iterative steering converges (ROA, one-cycle map)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

from ..cases import PAPER
from ..io import new_out_dir
from ..params import BY_NAME
from ..roa import (
    MIN_STEPS_PER_CYCLE,
    N_CYCLES_MAX,
    failure_table,
    initial_angle_map,
    one_cycle_map,
    pl_angle_grid,
    plot_one_cycle,
    plot_roa,
    roa_map,
    summarize_one_cycle,
    summarize_roa,
    velocity_grid,
)
from .options import add_control_options, control_from_args, horizon_steps

_SKIP = ("P", "D", "eta1", "eta2")  # the maps keep the preset's gains; its --eta takes pairs


def register(sub):
    """Add ``pmlum roa`` to the ``pmlum`` subparsers."""
    p = sub.add_parser("roa", help="maps of where the iterative steering converges (ROA, one-cycle map)")
    p.add_argument("--preset", default="AAP1", help="AAP1, AAP2, AAAP1 or AAAP2 (default AAP1)")
    p.add_argument(
        "--eta",
        nargs=2,
        type=float,
        action="append",
        metavar=("ETA1", "ETA2"),
        help="convergence coefficients; repeat for several panels (default: the profile's, 0.5 0.5 for paper, "
        "0.7 0.7 for robust)",
    )
    p.add_argument(
        "--nq",
        type=int,
        help="PL angles over (-pi, pi] (default 361; with --over-initial-angles: angles per axis, default 41)",
    )
    p.add_argument("--nv", type=int, default=41, help="PL velocities in [-vmax, vmax] (default 41)")
    p.add_argument("--vmax", type=float, default=0.2, help="largest |v0| [rad/s] (default 0.2)")
    p.add_argument("--q2d", type=float, help="replace the PL target angle [rad]")
    p.add_argument(
        "--over-initial-angles",
        action="store_true",
        help="map the full two-stage run over two initial angles instead (--angles)",
    )
    p.add_argument(
        "--angles",
        nargs=2,
        type=int,
        default=[2, 3],
        metavar=("I", "J"),
        help="1-based joints for --over-initial-angles (default 2 3)",
    )
    p.add_argument("--case", default="A", help="paper case for --over-initial-angles (default A)")
    p.add_argument(
        "--one-cycle", action="store_true", help="also the one-cycle map, with and without --period-correction"
    )
    p.add_argument(
        "--n-cycles-max",
        type=int,
        default=N_CYCLES_MAX,
        help=f"cycle budget of 'converged' (default {N_CYCLES_MAX})",
    )
    p.add_argument(
        "--dt", type=float, default=0.005, help="RK4 step [s] (default 0.005; 0.01 misjudges ~5 %% of AAP1's cells)"
    )
    p.add_argument("--t-final", type=float, help="horizon [s] (default 400; 150 with --over-initial-angles)")
    add_control_options(p, skip=_SKIP)
    p.add_argument(
        "--out",
        help="output folder (default: a new folder under results/); the same "
        "command on the same folder resumes, other results there are refused unless --overwrite",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="remove the results of another roa command from --out first"
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_roa)


ARGS_FILE = "roa_args.json"  # the defining arguments of the run in an --out folder
_NOT_DEFINING = ("out", "overwrite", "no_progress", "func")
_RESULT_FILES = ("roa", "initial_angles", "one_cycle")  # .parquet, .csv
_FIGURES = (
    "roa.png",
    "roa_zoom_cycles.png",
    "roa_zoom_error.png",
    "initial_angles_status.png",
    "initial_angles_cycles.png",
    "one_cycle.png",
    "summary.md",
)
_SWEEPS = ("sweep_roa", "sweep_initial_angles", "sweep_one_cycle")


def _prepare_out(a, out: Path) -> Path:
    """Check ``--out`` before computing: a new or empty folder, or one holding the results of
    this very command (resumed); anything else is refused unless ``--overwrite``, which first
    removes the files a roa run writes (so no stale map stays beside the new ones)."""
    import json
    import shutil

    from ..errors import UserError
    from ..io import json_safe, prepare_out_dir, write_json

    args = json.loads(json.dumps(json_safe({k: v for k, v in vars(a).items() if k not in _NOT_DEFINING})))
    if out.is_dir() and any(out.iterdir()):
        try:
            old = json.loads((out / ARGS_FILE).read_text())
        except (OSError, ValueError):
            old = None
        if old != args and not a.overwrite:
            if old is None:
                why = f"holds other files ({', '.join(sorted(x.name for x in out.iterdir())[:3])}, ...)"
            else:
                diff = sorted(k for k in set(old) | set(args) if old.get(k) != args.get(k))
                why = f"holds the results of a roa run with other arguments ({', '.join(diff)})"
            raise UserError(f"'--out' {out} {why}; use --overwrite to replace them, or another --out")
        if a.overwrite:
            for stem in _RESULT_FILES:
                for ext in (".parquet", ".csv"):
                    (out / f"{stem}{ext}").unlink(missing_ok=True)
            for name in _FIGURES + (ARGS_FILE,):
                (out / name).unlink(missing_ok=True)
            for name in _SWEEPS:
                if (out / name / "manifest.json").exists():
                    shutil.rmtree(out / name)
    prepare_out_dir(out, reuse=True)
    write_json(args, out / ARGS_FILE)
    return out


def _save(fig, path: Path):
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _md(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False, floatfmt=".3g").replace(" nan ", " n/a ")


def _check_args(a) -> float:
    """Every flag checked before anything is compiled or written, one line naming the flag
    (as the sweep checks its keys); fills the defaults of ``--nq``; **returns** the horizon."""
    import math

    from ..errors import UserError
    from ..params import check_values

    if a.preset.upper() not in PAPER:
        raise UserError(f"unknown preset '{a.preset}'; accepted: {', '.join(PAPER)}")
    if a.nq is None:
        a.nq = 41 if a.over_initial_angles else 361
    for flag, v in (("--nq", a.nq), ("--nv", a.nv)):
        if v < 2:
            raise UserError(f"'{flag}' must be an integer >= 2, got {v}")
    if not (math.isfinite(a.vmax) and a.vmax > 0):
        raise UserError(f"'--vmax' must be a finite number > 0 rad/s, got {a.vmax:g}")
    if a.q2d is not None and not math.isfinite(a.q2d):
        raise UserError(f"'--q2d' must be a finite angle [rad], got {a.q2d:g}")
    if a.n_cycles_max < 1:
        raise UserError(f"'--n-cycles-max' must be an integer >= 1, got {a.n_cycles_max}")
    n = len(PAPER[a.preset.upper()]["q0"])
    i, j = a.angles
    if a.over_initial_angles and not (1 <= i <= n and 1 <= j <= n and i != j):
        raise UserError(f"'--angles' must be two different joints in 1..{n}, got {i} {j}")
    for e in a.eta or []:
        for name, v in zip(("eta1", "eta2"), e):
            try:
                check_values(name, v)
            except UserError:
                raise UserError(f"'--eta' must be {BY_NAME[name].accepted()} (eta1 and eta2), got {v:g}") from None
    for name in control_from_args(a, skip=_SKIP):
        try:
            check_values(name, getattr(a, name))
        except UserError as err:
            raise UserError(str(err).replace(f"'{name}'", f"'{BY_NAME[name].flag}'")) from None
    t_final = (150.0 if a.over_initial_angles else 400.0) if a.t_final is None else a.t_final
    try:  # the horizon and the step as a sweep's run.t_final and run.dt are checked
        horizon_steps(t_final, a.dt)
    except UserError as err:
        default = a.t_final is None and str(err).startswith("'--t-final'")
        raise UserError(f"{err}{' (the default horizon)' if default else ''}") from None
    return float(t_final)


def cmd_roa(a):
    t_final = _check_args(a)
    profile = a.profile or "paper"
    etas = [tuple(e) for e in a.eta] if a.eta else [(BY_NAME["eta1"].value(profile), BY_NAME["eta2"].value(profile))]
    options = control_from_args(a, skip=_SKIP) | ({"profile": a.profile} if a.profile else {})
    out = _prepare_out(a, Path(a.out) if a.out else new_out_dir(f"roa-{a.preset.upper()}"))
    progress = not a.no_progress
    t0 = time.time()
    crit = (
        f"converged = status converged (all joints within the tolerance box, 1e-3 rad and 1e-3 rad/s "
        f"by default, from t_converged, the start of their final stay, to the horizon), with at most "
        f"{a.n_cycles_max} steering cycles; failed = admissible, not converged, no longer steering; "
        f"still steering = undecided at the horizon"
    )
    figs, tables, lines = {}, {}, [f"# Where the steering works: {a.preset.upper()}", ""]
    if a.over_initial_angles:
        i, j = a.angles
        df = initial_angle_map(
            a.preset,
            a.angles,
            pl_angle_grid(a.nq),
            pl_angle_grid(a.nq),
            etas,
            a.n_cycles_max,
            a.dt,
            t_final,
            out / "sweep_initial_angles",
            case=a.case,
            progress=progress,
            **options,
        )
        tables["initial_angles"] = df
        lines += [
            f"Full two-stage run (paper case {a.case}) over the initial angles q0_{i}, q0_{j} "
            f"({a.nq} x {a.nq} in (-pi, pi]); dt {a.dt} s, horizon {t_final} s. 'admissible' here = "
            f"switched to stage 2 (S_1 = S_a and S_b); {crit}.",
            "",
        ]
        figs["initial_angles_status.png"] = plot_roa(df, value="status")
        figs["initial_angles_cycles.png"] = plot_roa(df, value="cycles")
    else:
        df = roa_map(
            a.preset,
            pl_angle_grid(a.nq),
            velocity_grid(a.nv, a.vmax),
            etas,
            a.n_cycles_max,
            a.dt,
            t_final,
            out / "sweep_roa",
            q2d=a.q2d,
            progress=progress,
            **options,
        )
        tables["roa"] = df
        lines += [
            f"Stage 2 from the ideal PVP start (active links at target, at rest) over q2^0 "
            f"({a.nq} in (-pi, pi]) x v0 ({a.nv} in [-{a.vmax:g}, {a.vmax:g}] rad/s), q2d = "
            f"{df['q2d'].iloc[0]:.4f}; dt {a.dt} s, horizon {t_final} s. Admissible = S_b (eq. 45); "
            f"{crit}. Unresolved = first period shorter than {MIN_STEPS_PER_CYCLE} steps.",
            "",
        ]
        figs["roa.png"] = plot_roa(df, value="cycles")
        figs["roa_zoom_cycles.png"] = plot_roa(df, value="cycles", zoom=True)
        figs["roa_zoom_error.png"] = plot_roa(df, value="log10_error", zoom=True)
    summ = summarize_roa(df)
    empty = summ[summ["admissible"] == 0]
    if len(empty):
        which = (
            ""
            if len(empty) == len(summ)
            else " for eta " + ", ".join(f"({e1:g}, {e2:g})" for e1, e2 in zip(empty["eta1"], empty["eta2"]))
        )
        if a.over_initial_angles:
            msg = (
                f"no cell of the {a.nq} x {a.nq} grid of initial angles switched to stage 2{which}, so the "
                f"outcome fractions are undefined (n/a); try another --case or a longer --t-final"
            )
        else:
            msg = (
                f"no cell of the --nq {a.nq} x --nv {a.nv} grid lies in S_b (eq. 45){which}, so the outcome "
                f"fractions are undefined (n/a); the grid misses S_b: use a finer one, e.g. --nq 361 --nv 41"
            )
        print(f"pmlum: warning: {msg}", file=sys.stderr)
        lines += [f"**Warning: {msg}.**", ""]
    lines += ["## Outcome", "", _md(summ), ""]
    if summ["unresolved"].sum():
        lines += [
            f"{int(summ['unresolved'].sum())} admissible cells have a first period shorter than "
            f"{MIN_STEPS_PER_CYCLE} steps (dotted in the figures): their outcome is not resolved at "
            f"dt = {a.dt}; rerun with a smaller --dt to check them.",
            "",
        ]
    ft = failure_table(df) if not a.over_initial_angles else pd.DataFrame()
    if not ft.empty:
        lines += [
            "Converged fraction of the admissible cells by position in S_b (0 = the +-pi/2 edge, "
            "1 = q2d) and |v0| [rad/s]:",
            "",
            _md(ft),
            "",
        ]
    if a.one_cycle:
        oc = one_cycle_map(
            a.preset,
            pl_angle_grid(a.nq),
            velocity_grid(a.nv, a.vmax),
            etas,
            (False, True),
            a.dt,
            out / "sweep_one_cycle",
            q2d=a.q2d,
            progress=progress,
            **{k: v for k, v in options.items() if k != "period_correction"},
        )
        tables["one_cycle"] = oc
        figs["one_cycle.png"] = plot_one_cycle(oc)
        lines += [
            "## One steering cycle vs the nilpotent prediction",
            "",
            "ratio_q = (q2d - q2^1)/(q2d - q2^0) against eta1 (corrected for the rounding of T to "
            "whole steps), ratio_v = v1/v0 against eta2; dq_ratio = Delta q / (v0 T) (eq. 27 "
            "predicts 1), dv_ratio = Delta v over eq. 36 (predicts 1). period_correction 1: eq. 41 "
            f"with the mean velocity (1 + eta2) v0 / 2. Over the cells with T >= {MIN_STEPS_PER_CYCLE} dt "
            f"({int(oc['resolved'].sum())} of {len(oc)}).",
            "",
            _md(summarize_one_cycle(oc)),
            "",
        ]
    written = []
    for stem, t in tables.items():
        t.to_parquet(out / f"{stem}.parquet", index=False)
        t.to_csv(out / f"{stem}.csv", index=False)
        written += [f"{stem}.parquet", f"{stem}.csv"]
    for name, fig in figs.items():
        _save(fig, out / name)
        written.append(name)
    lines += [f"Wall time {time.time() - t0:.1f} s."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    written.append("summary.md")
    print("\n".join(lines))
    print(f"wrote {', '.join(written)} to {out}")
