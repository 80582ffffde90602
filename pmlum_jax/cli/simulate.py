"""``pmlum simulate`` (one paper case with overrides) and ``pmlum paper`` (the 12 cases)."""

from __future__ import annotations

import argparse

import numpy as np

from ..errors import UserError
from ..io import new_out_dir, prepare_out_dir
from ..sweep import read_params
from .options import add_control_options, control_from_args, floats, horizon_steps

PAPER_SKIP = ("P", "D")  # each paper case has its own gains
PARAMS_RULE = (
    "an option that both a flag and the file set takes the flag's value, --profile included; "
    "one that neither sets takes the profile's (paper by default)"
)


def add_case_options(p: argparse.ArgumentParser):
    """Options shared by commands that build a paper case with overrides."""
    p.add_argument("--preset", default="AAP1", help="AAP1, AAP2, AAAP1 or AAAP2 (default AAP1)")
    p.add_argument("--case", default="A", help="A (zero velocity), B (PL velocity), C (disturbance)")
    p.add_argument("--q0", type=floats, help="initial angles, e.g. '0.7 0.6 0.8' [rad]")
    p.add_argument("--qd0", type=floats, help="initial velocities [rad/s]")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--qd", type=floats, help="target angles [rad]")
    g.add_argument("--target", type=floats, help="target endpoint 'x y' [m], solved by DE IK")
    p.add_argument("--ik-seed", type=int, default=0, help="seed of the DE IK (with --target)")
    add_control_options(p, hardware=True)
    p.add_argument("--q0-signs", type=floats, help="signs of the printed initial angles, e.g. '1 -1 1'")
    p.add_argument("--vel-sign", type=float, default=1.0, help="sign of case B's PL velocity (+1/-1)")
    p.add_argument("--dist", type=float, help="disturbance torque level [N m] (case C: 0.002)")
    p.add_argument(
        "--dist-joints", default="all", help="joints carrying the disturbance: all, active, passive, or '1,3' (1-based)"
    )
    p.add_argument("--t-final", type=float, default=150.0, help="horizon [s] (default 150)")
    p.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    p.add_argument("--float32", action="store_true", help="single precision (default float64)")
    p.add_argument(
        "--params",
        help=f"TOML file with a [base] table of controller options (e.g. pmlum tune's tuned.toml); {PARAMS_RULE}",
    )


def case_from_args(a) -> tuple:
    """(scenario, meta) of a paper case with the command-line overrides applied.

    Each controller option, ``profile`` included, comes from its flag if given, else from the
    ``--params`` file, else from the profile (:data:`PARAMS_RULE`).
    """
    import jax.numpy as jnp

    from ..cases import disturbance_vector, paper_case
    from ..ik import solve_ik
    from ..model import endpoint
    from ..simulation import make_scenario

    ctrl = dict(read_params(a.params) if a.params else {}, **control_from_args(a))  # a flag wins
    profile = a.profile or ctrl.pop("profile", None) or "paper"
    ctrl.pop("profile", None)
    c = paper_case(a.preset, a.case, q0_signs=a.q0_signs, vel_sign=a.vel_sign, dist_joints=_dist_joints(a.dist_joints))
    meta = c.pop("meta")
    n = len(c["q0"])
    if a.target is not None:
        res = solve_ik(c["arm"], a.target, seed=a.ik_seed)
        c["q_d"], meta["q_d_source"] = res.q, f"IK (seed {a.ik_seed})"
    elif a.qd is not None:
        c["q_d"], meta["q_d_source"] = np.asarray(a.qd), "--qd"
    for key in ("q0", "qd0"):
        if getattr(a, key) is not None:
            c[key] = np.asarray(getattr(a, key))
    if a.dist is not None:
        c["dist"] = disturbance_vector(n, a.dist, _dist_joints(a.dist_joints))
    arm = c.pop("arm")
    ctrl = {"P": c.pop("P"), "D": c.pop("D"), **ctrl}
    meta["profile"] = profile
    scn = make_scenario(
        arm,
        c.pop("q0"),
        c.pop("q_d"),
        **c,
        profile=meta["profile"],
        **ctrl,
        dt=a.dt,
        dtype=jnp.float32 if a.float32 else None,
    )
    meta["target"] = [float(x) for x in np.asarray(endpoint(arm, scn.q_d))]
    return scn, meta


def _dist_joints(s):
    s = str(s)
    return s if s in ("all", "active", "passive") else [int(x) for x in s.replace(",", " ").split()]


def _print_metrics(m: dict):
    for k, v in m.items():
        if isinstance(v, list):
            v = "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
        elif isinstance(v, float):
            v = f"{v:.6g}"
        print(f"  {k:22s} {v}")


def cmd_simulate(a):
    import pandas as pd

    from .. import __version__
    from ..io import write_json
    from ..plots import plot_trajectory
    from ..simulation import simulate

    n_steps = horizon_steps(a.t_final, a.dt)  # first: a t_final that is not a whole number of steps is refused
    scn, meta = case_from_args(a)
    _check_trajectory_memory(n_steps, len(np.asarray(scn.q0)))
    out = prepare_out_dir(
        a.out if a.out else new_out_dir(f"simulate-{meta['preset']}-{meta['case']}"), overwrite=a.overwrite
    )
    res = simulate(scn, a.t_final)
    m = res.metrics
    print(f"{meta['preset']} case {meta['case']}  (paper t1 = {meta['paper_t1']} s, q_d from {meta['q_d_source']})")
    _print_metrics(m)
    summary = dict(
        m,
        preset=meta["preset"],
        case=meta["case"],
        paper_t1=meta["paper_t1"],
        q_d=np.asarray(scn.q_d),
        target=meta["target"],
        q_d_source=meta["q_d_source"],
        t_final=a.t_final,
        dt=a.dt,
        n_steps=n_steps,
        settings=_resolved_settings(a, scn, meta, n_steps),
        options={k: v for k, v in vars(a).items() if k != "func"},
        pmlum_jax_version=__version__,
        null_means="NaN (undefined, e.g. t_converged of a run that did not converge) or inf "
        "(A_max: no cap); JSON has neither",
    )
    write_json(summary, out / "summary.json")
    tr = res.trajectory
    cols = {"t": tr["t"], "mode": tr["mode"]}
    for name in ("q", "qd", "tau"):
        for i in range(tr[name].shape[1]):
            cols[f"{name}{i + 1}"] = tr[name][:, i]
    cols["x"], cols["y"] = tr["endpoint"][:, 0], tr["endpoint"][:, 1]
    pd.DataFrame(cols).to_parquet(out / "trajectory.parquet", index=False)
    fig = plot_trajectory(
        tr,
        np.asarray(scn.q_d),
        meta["target"],
        m["t_switch"],
        title=f"{meta['preset']} case {meta['case']}"
        f"{' (' + meta['profile'] + ' profile)' if meta.get('profile') else ''}: "
        f"{m['status']}",
        t1=m["t1"],
        t_converged=m["t_converged"],
        tol_q=float(np.asarray(scn.ctrl.tol_q)),
        status=m["status"],
    )
    fig.savefig(out / "trajectory.png", dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    print(f"wrote {out}/summary.json, trajectory.parquet, trajectory.png")


# Bytes per recorded value of a step (q, qd, tau of each joint; t, mode, cycle, x, y): the
# trajectory's copies on its way to Parquet and the figure. Peak resident memory measured over
# 2e6 more steps at dt = 1 ms: 564 B a step for AAP1 (3 joints; this gives 672), 769 for AAAP1
# (4 joints; 816).
TRAJECTORY_VALUE_BYTES = 48


def _check_trajectory_memory(n_steps: int, n_links: int):
    """Refuse (one line) a trajectory too large to record in the memory available now."""
    from ..sweep.definition import available_memory

    need = TRAJECTORY_VALUE_BYTES * (3 * n_links + 5) * (n_steps + 1)
    limit = available_memory()
    if limit is not None and need > limit:
        raise UserError(
            f"'--t-final' / '--dt' make {n_steps:,} steps; recording their trajectory takes about "
            f"{need / 1e9:.3g} GB, more than the {limit / 1e9:.3g} GB available on this machine; use a shorter "
            f"--t-final or a larger --dt"
        )


def _resolved_settings(a, scn, meta, n_steps) -> dict:
    """Everything the run used, resolved (defaults, --params, profile and flags applied)."""
    from .. import __version__
    from ..params import BY_NAME

    ctrl = {}
    for k, v in scn.ctrl._asdict().items():
        v = np.asarray(v)
        p = BY_NAME.get(k)
        ctrl[k] = bool(v) if p is not None and p.kind == "switch" else v
    arm = scn.arm._asdict() if hasattr(scn.arm, "_asdict") else {}
    s = dict(preset=meta["preset"], case=meta["case"])
    profile = meta.get("profile") or getattr(a, "profile", None)
    if profile is not None:
        s["profile"] = profile
    s.update(
        q0=np.asarray(scn.q0),
        qd0=np.asarray(scn.qd0),
        q_d=np.asarray(scn.q_d),
        q_d_source=meta["q_d_source"],
        target=meta["target"],
        **ctrl,
        dist=np.asarray(scn.dist),
        dist_t0=np.asarray(scn.dist_t0),
        dist_joints=a.dist_joints,
        dt=a.dt,
        t_final=a.t_final,
        n_steps=n_steps,
        float32=bool(a.float32),
        params_file=a.params,
        arm={k: np.asarray(v) for k, v in arm.items()},
        pmlum_jax_version=__version__,
    )
    return s


def cmd_paper(a):
    from ..paper import paper_table, table_markdown

    horizon_steps(a.t_final, a.dt)
    ctrl = control_from_args(a, skip=PAPER_SKIP)
    out = prepare_out_dir(a.out if a.out else new_out_dir("paper"), overwrite=a.overwrite)
    df = paper_table(
        t_final=a.t_final,
        dt=a.dt,
        dist_joints=_dist_joints(a.dist_joints),
        profile=a.profile or "paper",
        **ctrl,
    )
    df.to_csv(out / "paper_table.csv", index=False)
    md = table_markdown(df)
    (out / "paper_table.md").write_text(md + "\n")
    print(md)
    print(f"wrote {out}/paper_table.csv, paper_table.md")


def add_out_options(p: argparse.ArgumentParser):
    """``--out`` (default: a new folder under results/) and ``--overwrite``."""
    p.add_argument(
        "--out",
        help="output folder (default: a new folder under results/); "
        "a folder that holds files is refused unless --overwrite",
    )
    p.add_argument("--overwrite", action="store_true", help="replace the results in an existing --out folder")


def register(sub):
    """Add ``pmlum simulate`` and ``pmlum paper`` to the ``pmlum`` subparsers."""
    s = sub.add_parser("simulate", help="run one paper case (with overrides), write summary, trajectory, figure")
    add_case_options(s)
    add_out_options(s)
    s.set_defaults(func=cmd_simulate)
    s = sub.add_parser("paper", help="run the paper's 12 cases and write the comparison table")
    s.add_argument("--t-final", type=float, default=150.0, help="horizon [s] (default 150)")
    s.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    add_control_options(s, skip=PAPER_SKIP)
    s.add_argument(
        "--dist-joints", default="all", help="joints carrying case C's torque: all, active, passive, or '1,3' (1-based)"
    )
    add_out_options(s)
    s.set_defaults(func=cmd_paper)
