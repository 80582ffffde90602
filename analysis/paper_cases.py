"""The paper's 12 cases with the literal method (``profile="paper"``) and with every remedy
(``profile="robust"``), side by side, against the numbers the paper reports.

Runs :func:`pmlum_jax.paper.paper_table` for

* ``paper``: the literal method, case C's 0.002 N m on every joint (the paper's text, our
  default ``dist_joints = "all"``);
* ``robust``, ``dist_joints = "all"``: the same disturbance, every remedy on;
* ``robust``, ``dist_joints = "active"``: the disturbance only where the observer can cancel it;
* ``robust``, ``dist_joints = "active"`` with a longer horizon, for the runs still steering;

and the four case C runs with the torque on the passive joint alone (recorded trajectories,
:func:`pmlum_jax.simulate`). Writes ``paper_cases.md``, ``paper_cases/*.csv`` and two figures.

    python -m analysis.paper_cases [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pmlum_jax.cases import PAPER, paper_case
from pmlum_jax.controllers import closed_form_t1
from pmlum_jax.paper import paper_table
from pmlum_jax.params import resolve
from pmlum_jax.simulation import make_scenario, simulate

from ._common import Timer, fmt, footer, md, out_dir, parser, save

NAME = "paper_cases"
RUNS = {  # label: paper_table keywords
    "paper": dict(profile="paper", dist_joints="all"),
    "robust_all": dict(profile="robust", dist_joints="all"),
    "robust_active": dict(profile="robust", dist_joints="active"),
}


def threshold_for_paper_t1(preset: str, case: str, dt: float, t_final: float) -> float:
    """The S_a threshold e = e1 = e2 at which the closed-form stage-1 t1 of the case equals the
    paper's t1 most closely (log grid 1e-5 .. 1e-1)."""
    c = paper_case(preset, case)
    e0, v0 = (c["q0"] - c["q_d"])[:-1], c["qd0"][:-1]
    grid = np.geomspace(1e-5, 1e-1, 161)
    t1 = np.array([closed_form_t1(e0, v0, c["P"], c["D"], e, e, dt, t_final) for e in grid])
    return float(grid[np.nanargmin(np.abs(t1 - c["meta"]["paper_t1"]))])


def passive_torque_runs(t_final: float, dt: float, presets=tuple(PAPER)) -> tuple[pd.DataFrame, dict]:
    """Case C with the 0.002 N m on the passive joint only, robust profile: how the PL moves."""
    rows, traces = [], {}
    for name in presets:
        c = paper_case(name, "C", dist_joints="passive")
        c.pop("meta")
        scn = make_scenario(c.pop("arm"), c.pop("q0"), c.pop("q_d"), **c, profile="robust", dt=dt)
        r = simulate(scn, t_final)
        tr = r.trajectory
        qp, vp = tr["q"][:, -1], tr["qd"][:, -1]
        act = np.abs(tr["q"][:, :-1] - np.asarray(scn.q_d)[:-1]).max(axis=1)
        rows.append(
            dict(
                preset=name,
                status=r.metrics["status"],
                t1=r.metrics["t1"],
                t_switch=r.metrics["t_switch"],
                n_approach=r.metrics["n_approach"],
                pl_travel_rev=float((qp.max() - qp.min()) / (2 * np.pi)),
                pl_speed_final=float(abs(vp[-1])),
                pl_speed_max=float(np.abs(vp).max()),
                active_error_final=float(act[-1]),
                final_pl_error=r.metrics["final_q_error"][-1],
            )
        )
        traces[name] = (tr["t"], vp)
    return pd.DataFrame(rows), traces


def _t1_figure(tabs: dict):
    import matplotlib.pyplot as plt

    p = tabs["paper"]
    labels = [f"{a} {b}" for a, b in zip(p["preset"], p["case"])]
    x = np.arange(len(p))
    fig, ax = plt.subplots(figsize=(10, 3.8))
    w = 0.27
    ax.bar(x - w, p["paper_t1"], w, label="paper's t1 (its Table / figures)", color="0.55")
    ax.bar(x, p["t1"], w, label="literal method (profile paper, e1 = e2 = 1e-4)", color="C0")
    ax.bar(
        x + w,
        tabs["robust_active"]["t1"],
        w,
        label="robust profile (e1 = e2 = 1e-3), case C on active joints",
        color="C2",
    )
    for xi, (a, b) in enumerate(zip(p["t1"], tabs["robust_active"]["t1"])):
        if not np.isfinite(a):
            ax.text(xi, 0.3, "never", rotation=90, ha="center", va="bottom", fontsize=8, color="C0")
        if not np.isfinite(b):
            ax.text(xi + w, 0.3, "never", rotation=90, ha="center", va="bottom", fontsize=8, color="C2")
    ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("t1: first time S_a holds [s]")
    ax.set_title('Stage 1: t1 of the paper\'s 12 cases ("never": S_a does not hold within the horizon)', fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", ncol=3)
    ax.set_ylim(0, max(float(np.nanmax(p[["paper_t1", "t1"]].to_numpy(float))), 1) * 1.35)
    fig.tight_layout()
    return fig


def _passive_figure(traces: dict, t_final: float):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    for name, (t, v) in traces.items():
        # the envelope: largest |v| in each 1 s window (the raw trace oscillates with every cycle)
        k = max(1, int(round(1.0 / (t[1] - t[0]))))
        n = len(v) // k
        env = np.abs(v[: n * k]).reshape(n, k).max(axis=1)
        ax.step(t[: n * k : k], env, where="post", label=name, lw=1.3)
    ax.set_yscale("log")
    ax.set_xlim(0, t_final)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("largest |PL velocity| per second [rad/s]")
    ax.set_title("Case C, 0.002 N m on the passive joint only, robust profile: the PL is never at rest", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _list(df, mask) -> str:
    names = [f"{a} {b}" for a, b in zip(df.loc[mask, "preset"], df.loc[mask, "case"])]
    return ", ".join(names) if names else "none"


def page(tabs: dict, long: pd.DataFrame, passive: pd.DataFrame, thr: pd.DataFrame, t_final, t_long, dt) -> list[str]:
    p, ra, rc = tabs["paper"], tabs["robust_all"], tabs["robust_active"]
    ab = p["case"].isin(["A", "B"])
    dev = (p["t1"] - p["t1_closed_form"]).abs()[ab]
    late = (p["t1"] - p["paper_t1"])[ab]
    late_r = (rc["t1"] - rc["paper_t1"])[ab]
    sw = np.isfinite(p["t_switch"])
    n_c_never = int((~np.isfinite(p["t1"]) & (p["case"] == "C")).sum())
    m_e = {k: float(v) for k, v in resolve(2, "robust").items() if k in ("e1", "e2", "A_max", "sb_margin")}
    side = pd.DataFrame(
        {
            "preset": p["preset"],
            "case": p["case"],
            "paper t1": p["paper_t1"],
            "t1 (paper)": p["t1"],
            "t1 (robust)": rc["t1"],
            "A_first (paper)": p["A_first"],
            "A_first (robust)": rc["A_first"],
            "status (paper)": p["status"],
            "status (robust, C on all)": ra["status"],
            "status (robust, C on active)": rc["status"],
            "t_converged (robust, C on active)": rc["t_converged"],
        }
    )
    lines = [
        "# The paper's 12 cases: literal method and robust profile",
        "",
        "Each of the paper's four arms (AAP1, AAP2, AAAP1, AAAP2) in its three cases (A: at rest; B: PL "
        "moving at 0.01 rad/s; C: a constant 0.002 N m disturbance), run with `pmlum_jax.paper.paper_table` "
        f"(horizon {t_final:g} s, RK4 at dt = {dt:g} s, the paper's gains P, D). `paper` is the literal "
        "method ([method §3-§6](method.md)), `robust` turns every remedy on ([method §7](method.md)). The "
        "paper never says which joints carry case C's torque: its literal reading (and our default) is "
        'every joint, `dist_joints = "all"`; the observer of the robust profile can only cancel the '
        "torque on the active joints, so the robust profile runs case C both ways.",
        "",
        "![t1 per case](paper_cases/t1.png)",
        "",
        "## Side by side",
        "",
        md(side),
        "",
        "## What differs from the paper",
        "",
        "- **t1 is not the paper's.** With the literal method t1 equals the closed-form solution of "
        "`e'' + D e' + P e = 0` (eq. 16) "
        + ("to the step" if dev.max() <= dt * 1.01 else f"to {fmt(dev.max())} s")
        + " in the eight cases A and B, and lies "
        f"{fmt(late.min())} to {fmt(late.max())} s after the paper's t1. Under eq. 16 t1 depends only "
        f"on the gains, the initial errors and e1, e2, not on the arm; the thresholds e1 = e2 that "
        f"reproduce each paper t1 range from {fmt(thr['e_paper_t1'].min())} to {fmt(thr['e_paper_t1'].max())} "
        f"rad (table below), not the stated 1e-4, and no single value fits all eight. The robust profile's "
        f"S_a thresholds (e1 = e2 = {fmt(m_e['e1'])}) put t1 between {fmt(late_r.min())} and {fmt(late_r.max())} s "
        f"from the paper's (negative: earlier).",
        f"- **Case C with the literal method never reaches S_a** (t1 = n/a in {n_c_never} "
        f"of 4 presets): the PD law of eq. 16 has no integral action, so a constant torque leaves a steady "
        f"error above e1 = 1e-4 ([method §6](method.md)). The paper reports t1 of "
        f"{fmt(p.loc[p['case'] == 'C', 'paper_t1'].min())}-{fmt(p.loc[p['case'] == 'C', 'paper_t1'].max())} s.",
        "- **Case C with the robust profile** and the torque on every joint (the literal reading): "
        + "; ".join(
            f"{a} {s}" for a, s in zip(ra.loc[ra["case"] == "C", "preset"], ra.loc[ra["case"] == "C", "status"])
        )
        + ". With the torque on the active joints only, the observer cancels it: "
        + "; ".join(
            f"{a} {s}" + (f" at {fmt(t)} s" if np.isfinite(t) else "")
            for a, s, t in zip(
                rc.loc[rc["case"] == "C", "preset"],
                rc.loc[rc["case"] == "C", "status"],
                rc.loc[rc["case"] == "C", "t_converged"],
            )
        )
        + ".",
        f"- **The literal switch lands on the singular edge.** Where the PL drifts into S_b with the literal "
        f"method ({_list(p, sw)}) it enters through the quadrant edge +-pi/2, where sin 2q = 0, and the first "
        f"amplitude A (eq. 43) is "
        + ", ".join(f"{fmt(a)}" for a in p.loc[sw, "A_first"])
        + " rad/s^2: the PL is flung out of S_b "
        f"({', '.join(p.loc[sw, 'status'])}). The robust profile switches only {fmt(m_e['sb_margin'])} of the "
        f"way from the edge to q2d and caps A at {fmt(m_e['A_max'])} rad/s^2 (A_first "
        f"{fmt(rc['A_first'].min())} to {fmt(rc['A_first'].max())}).",
        f"- **Which converge.** The paper reports every case at q_d at rest by about 50 s. Literal method: "
        f"{_list(p, p['status'].eq('converged'))}; the others never switch "
        f"({_list(p, p['status'].eq('not_switched'))}) or fail after the switch "
        f"({_list(p, p['status'].isin(['steering_failed', 'timeout', 'diverged']))}). Robust profile, case C "
        f"on the active joints: {_list(rc, rc['status'].eq('converged'))} converge and hold within "
        f"{t_final:g} s; still steering at {t_final:g} s: {_list(rc, rc['status'].eq('timeout'))}; with a "
        f"{t_long:g} s horizon {_list(long, long['status'].eq('converged'))} converge "
        f"(not converged: {_list(long, ~long['status'].eq('converged'))}). The earliest convergence of the "
        f"robust profile is at {fmt(rc['t_converged'].min())} s, later than the paper's 50 s: it steers "
        f"with eta = 0.7 until the PL is at rest within 1e-6 rad and rad/s (the stop rule), and "
        f"{int((long['n_approach'] > 0).sum())} of the 12 runs need approach cycles to reach S_b at all "
        f"(n_approach in the {t_long:g} s table below).",
        "",
    ]
    lines += [
        "## Case C with the torque on the passive joint",
        "",
        "The observer acts on the active joints; a torque on the passive joint is not cancelled. Measured "
        "(robust profile, case C with 0.002 N m on the passive joint only, same horizon):",
        "",
        md(passive),
        "",
        "The PL is never brought to rest: "
        + "; ".join(
            f"{r.preset} ends at {fmt(r.pl_speed_final)} rad/s after {fmt(r.pl_travel_rev)} turns of travel"
            for r in passive.itertuples()
        )
        + ". "
        "This is structural, not a tuning matter: at rest at q_d the passive row of eq. 1 reads "
        "`sum_j M_pj(q_d) qdd_j = d_p` with every velocity zero, so the active links would need a constant "
        "acceleration forever; no equilibrium with the links at rest exists. Holding the PL against a "
        "passive torque needs a sustained motion of the active links (e.g. a centrifugal term of H_p from "
        "a spinning link) or a restoring force the plant lacks (friction, a spring, gravity).",
        "",
        "![PL speed under a passive torque](paper_cases/passive_torque.png)",
        "",
        "## Thresholds that reproduce the paper's t1",
        "",
        "The S_a threshold e = e1 = e2 at which the closed-form t1 of each undisturbed case equals the "
        "paper's t1 (nearest point of a log grid from 1e-5 to 1e-1):",
        "",
        md(thr),
        "",
        f"## Robust profile, case C on the active joints, {t_long:g} s",
        "",
        md(
            long[
                [
                    "preset",
                    "case",
                    "t1",
                    "t_switch",
                    "n_cycles",
                    "n_approach",
                    "t_converged",
                    "final_pl_error",
                    "max_abs_tau",
                    "status",
                ]
            ]
        ),
        "",
        "## Full tables",
        "",
    ]
    for label, t in tabs.items():
        kw = RUNS[label]
        lines += [
            f"### profile = {kw['profile']}, dist_joints = {kw['dist_joints']}",
            "",
            md(t),
            "",
            f"CSV: [paper_cases/{label}.csv](paper_cases/{label}.csv)",
            "",
        ]
    lines += [
        "Columns: `t1` first time S_a holds (eq. 21); `t1_closed_form` the closed-form t1 of eq. 16 with "
        "the run's gains and thresholds; `t_switch` S_1 = S_a and S_b; `n_cycles`, `n_approach` steering "
        "and approach cycles started; `t_first_entry` first entry into the tolerance box (1e-3 rad, "
        "1e-3 rad/s); `t_converged` start of the final stay in the box, `status = converged` in the box "
        "from then to the horizon; `A_first` the first steering amplitude (eq. 43).",
        "",
    ]
    return lines


def main(argv=None) -> dict:
    a = parser(__doc__).parse_args(argv)
    out = out_dir(a)
    (out / NAME).mkdir(exist_ok=True)
    clock = Timer()
    # quick: the long run has the same horizon (no second compilation), one preset under a passive torque
    t_final, dt, t_long = (20.0, 0.02, 20.0) if a.quick else (150.0, 1e-3, 400.0)
    tabs = {label: paper_table(t_final=t_final, dt=dt, **kw) for label, kw in RUNS.items()}
    long = paper_table(t_final=t_long, dt=dt, profile="robust", dist_joints="active")
    passive, traces = passive_torque_runs(t_final, dt, ("AAP1",) if a.quick else tuple(PAPER))
    p = tabs["paper"]
    ab = p[p["case"].isin(["A", "B"])]
    thr = pd.DataFrame(
        {
            "preset": ab["preset"],
            "case": ab["case"],
            "paper_t1": ab["paper_t1"],
            "t1 at 1e-4 (closed form)": ab["t1_closed_form"],
            "e_paper_t1": [threshold_for_paper_t1(x, y, dt, t_final) for x, y in zip(ab["preset"], ab["case"])],
        }
    )
    for label, t in tabs.items():
        t.to_csv(out / NAME / f"{label}.csv", index=False)
    long.to_csv(out / NAME / "robust_active_long.csv", index=False)
    passive.to_csv(out / NAME / "passive_torque.csv", index=False)
    save(_t1_figure(tabs), out / NAME / "t1.png")
    save(_passive_figure(traces, t_final), out / NAME / "passive_torque.png")
    lines = page(tabs, long, passive, thr, t_final, t_long, dt)
    lines += footer(NAME, a.quick, clock())
    (out / f"{NAME}.md").write_text("\n".join(lines))
    print(f"wrote {out / (NAME + '.md')} and {out / NAME}/ in {clock():.0f} s")
    return dict(tables=tabs, long=long, passive=passive, thresholds=thr, page=out / f"{NAME}.md")


if __name__ == "__main__":
    main()
