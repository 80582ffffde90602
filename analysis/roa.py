"""Where the iterative steering converges on AAP1: the region-of-attraction maps and the
one-cycle map, through :mod:`pmlum_jax.roa`.

* stage 2 from the ideal PVP start over (q2^0, v0), literal method, eta = (0.5, 0.5) and
  (0.7, 0.7) (:func:`~pmlum_jax.roa.roa_map`);
* the full two-stage run (case A) over the initial angles (q0_2, q0_3), literal method and
  robust profile (:func:`~pmlum_jax.roa.initial_angle_map`);
* one steering cycle against the nilpotent prediction, with and without the period
  correction (:func:`~pmlum_jax.roa.one_cycle_map`).

Writes ``roa.md``, ``roa/*.png`` and ``roa/*.csv``.

    python -m analysis.roa [--quick] [--out DIR] [--figures]

``--figures`` redraws the figures from the tables already in the output folder, without a simulation.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pmlum_jax.roa import (
    MIN_STEPS_PER_CYCLE,
    N_CYCLES_MAX,
    NOT_ADMISSIBLE,
    failure_table,
    initial_angle_map,
    one_cycle_map,
    pl_angle_grid,
    plot_one_cycle,
    plot_roa,
    roa_map,
    s_b_mask,
    summarize_one_cycle,
    summarize_roa,
    velocity_grid,
)

from ._common import Timer, fmt, footer, md, out_dir, parser, save, work_dir

NAME = "roa"
PRESET = "AAP1"
ETAS = [(0.5, 0.5), (0.7, 0.7)]


def settings(quick: bool) -> dict:
    if quick:
        return dict(nq=73, nv=9, vmax=0.2, dt=0.02, t_pvp=40.0, na=6, t_angles=40.0)
    return dict(nq=361, nv=41, vmax=0.2, dt=0.005, t_pvp=400.0, na=41, t_angles=200.0)


def _pct(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f} %"


def main(argv=None) -> dict:
    p = parser(__doc__)
    p.add_argument("--figures", action="store_true", help="only redraw the figures from the tables already written")
    a = p.parse_args(argv)
    out = out_dir(a)
    fig_dir = out / NAME
    fig_dir.mkdir(exist_ok=True)
    s = settings(a.quick)
    if a.figures:
        figures(fig_dir, s)
        print(f"wrote the figures of {fig_dir}/ from its tables")
        return {}
    work = work_dir(a, out, NAME)
    sub = lambda name: None if work is None else work / name  # noqa: E731
    clock = Timer()
    q, v = pl_angle_grid(s["nq"]), velocity_grid(s["nv"], s["vmax"])
    times = {}

    t = Timer()
    pvp = roa_map(PRESET, q, v, ETAS, N_CYCLES_MAX, s["dt"], s["t_pvp"], sub("pvp"), progress=False)
    times["pvp"] = t()
    t = Timer()
    angles = pl_angle_grid(s["na"])
    lit = initial_angle_map(
        PRESET,
        (2, 3),
        angles,
        angles,
        [(0.5, 0.5)],
        N_CYCLES_MAX,
        s["dt"],
        s["t_angles"],
        sub("angles_literal"),
        progress=False,
    )
    rob = initial_angle_map(
        PRESET,
        (2, 3),
        angles,
        angles,
        [(0.7, 0.7)],
        N_CYCLES_MAX,
        s["dt"],
        s["t_angles"],
        sub("angles_robust"),
        progress=False,
        profile="robust",
    )
    times["angles"] = t()
    t = Timer()
    oc = one_cycle_map(PRESET, q, v, ETAS, (False, True), s["dt"], sub("one_cycle"), progress=False)
    times["one_cycle"] = t()

    summ = summarize_roa(pvp)
    ft = failure_table(pvp)
    s_lit, s_rob = summarize_roa(lit), summarize_roa(rob)
    soc = summarize_one_cycle(oc)
    tables = (
        ("pvp_admissible", pvp[pvp["admissible"]]),
        ("initial_angles_literal", lit),
        ("initial_angles_robust", rob),
        ("one_cycle", oc),
    )  # pvp: the S_b cells, the others are not simulated
    for name, df in tables:
        df.to_csv(fig_dir / f"{name}.csv", index=False)
    for name, df in (
        ("pvp_summary", summ),
        ("pvp_by_position", ft),
        ("initial_angles_summary", pd.concat([s_lit.assign(profile="paper"), s_rob.assign(profile="robust")])),
        ("one_cycle_summary", soc),
    ):
        df.to_csv(fig_dir / f"{name}.csv", index=False)
    figures(fig_dir, s)

    lines = page(s, pvp, summ, ft, lit, rob, s_lit, s_rob, oc, soc, times)
    lines += footer(NAME, a.quick, clock())
    (out / f"{NAME}.md").write_text("\n".join(lines))
    print(f"wrote {out / (NAME + '.md')} and {fig_dir}/ in {clock():.0f} s")
    return dict(
        pvp=pvp, summary=summ, literal=lit, robust=rob, one_cycle=oc, one_cycle_summary=soc, page=out / f"{NAME}.md"
    )


def whole_plane(adm: pd.DataFrame, s: dict) -> pd.DataFrame:
    """The PVP map over its whole grid from the table of its admissible cells
    (``pvp_admissible.csv``): the other cells are not simulated, not admissible."""
    q, v = pl_angle_grid(s["nq"]), velocity_grid(s["nv"], s["vmax"])
    grid = pd.concat(
        pd.DataFrame(dict(eta1=e1, eta2=e2, q20=np.repeat(q, len(v)), v0=np.tile(v, len(q)))) for e1, e2 in ETAS
    )
    df = grid.merge(adm, on=["eta1", "eta2", "q20", "v0"], how="left", validate="one_to_one")
    if df["admissible"].notna().sum() != len(adm):
        raise ValueError("pvp_admissible.csv holds cells off the study's grid: other settings?")
    for c in ("q2d", "preset", "dt", "t_final", "n_cycles_max"):
        df[c] = adm[c].iloc[0]
    done = {"status": NOT_ADMISSIBLE, "outcome": NOT_ADMISSIBLE, "resolved": True}
    df = df.fillna(done | dict.fromkeys(("admissible", "simulated", "converged", "held", "reached"), False))
    df = df.infer_objects()
    if not np.array_equal(df["admissible"], s_b_mask(df["q20"], df["v0"], df["q2d"].iloc[0])):
        raise ValueError("pvp_admissible.csv: its admissible cells are not S_b's (eq. 45)")
    return df.assign(step_q20=q[1] - q[0], step_v0=v[1] - v[0])


def figures(fig_dir, s: dict):
    """Every figure of the page from the tables in ``fig_dir`` (no simulation)."""
    pvp = whole_plane(pd.read_csv(fig_dir / "pvp_admissible.csv"), s)
    save(plot_roa(pvp, value="cycles"), fig_dir / "pvp_circle.png")
    save(plot_roa(pvp, value="cycles", zoom=True), fig_dir / "pvp_zoom_cycles.png")
    save(plot_roa(pvp, value="log10_error", zoom=True), fig_dir / "pvp_zoom_error.png")
    for name, label in (("literal", "literal method (profile paper)"), ("robust", "robust profile")):
        title = (
            f"{PRESET} case A, full two-stage run, {label}\ndt {s['dt']:g} s, horizon {s['t_angles']:g} s\n"
            f"converged = in tolerance from t_converged to the horizon, <= {N_CYCLES_MAX} cycles"
        )
        df = pd.read_csv(fig_dir / f"initial_angles_{name}.csv")
        save(plot_roa(df, value="status", title=title), fig_dir / f"initial_angles_{name}.png")
    save(plot_one_cycle(pd.read_csv(fig_dir / "one_cycle.csv")), fig_dir / "one_cycle.png")


def _eta_row(summ, e):
    r = summ[(summ["eta1"] == e[0]) & (summ["eta2"] == e[1])]
    return r.iloc[0] if len(r) else None


def page(s, pvp, summ, ft, lit, rob, s_lit, s_rob, oc, soc, times) -> list[str]:
    q2d = float(pvp["q2d"].iloc[0])
    adm = summ.iloc[0]
    r5, r7 = _eta_row(summ, ETAS[0]), _eta_row(summ, ETAS[1])
    lines = [
        f"# Where the steering works: {PRESET}",
        "",
        "Maps of the outcome of the method cell by cell, through the sweep engine (`pmlum_jax.roa`; the "
        "same maps for any preset: `pmlum roa`).",
        "",
        f"**Criterion.** A cell *converged* when its run ends with status `converged`, i.e. every joint is "
        f"within the tolerance box (1e-3 rad, 1e-3 rad/s) from `t_converged`, the start of its final "
        f"uninterrupted stay, to the horizon, using at most {N_CYCLES_MAX} steering cycles. The maps used "
        f"to count a cell whose state only passed through the box; with the stop rule "
        f"([method §7.1](method.md)) the controller steers on until the PL is at rest within 1e-6 rad and "
        f"rad/s, so a pass no longer ends steering, and the 'held at the horizon' column the maps "
        f"carried beside 'converged' is gone (converged = held). The cycle budget counts every cycle "
        f"started, those after the box was entered included: the stop rule needs about "
        f"{fmt(r5['median_cycles']) if r5 is not None else 'n/a'} cycles at eta = 0.5 and "
        f"{fmt(r7['median_cycles']) if r7 is not None else 'n/a'} at 0.7 (medians), hence a budget of "
        f"{N_CYCLES_MAX}, not the former 30. *Failed* = admissible, not converged, no longer steering; "
        f"*still steering* = undecided at the horizon; *reached* = entered the box at some step.",
        "",
        "## Stage 2 from the ideal PVP start",
        "",
        f"The active links at their targets and at rest, the PL at q2^0 with velocity v0 ({s['nq']} angles over "
        f"(-pi, pi] x {s['nv']} velocities in [-{s['vmax']:g}, {s['vmax']:g}] rad/s), q2d = {q2d:.4f} rad; "
        f"literal method (profile `paper`); dt = {s['dt']:g} s, horizon {s['t_pvp']:g} s. Only the cells in "
        f"S_b (eq. 45) can start steering ('admissible'); the others are not simulated.",
        "",
        md(summ),
        "",
        f"- **Admissible: {_pct(adm['admissible_frac'])}** of the (q2^0, v0) plane ({int(adm['admissible'])} of "
        f"{int(adm['cells'])} cells): the strip between q2d and the quadrant edge, moving towards q2d.",
    ]
    for e, r in zip(ETAS, (r5, r7)):
        if r is not None:
            lines.append(
                f"- eta = ({e[0]:g}, {e[1]:g}): **converged {_pct(r['converged_frac'])}** of the admissible "
                f"cells, failed {_pct(r['failed_frac'])}, still steering at {s['t_pvp']:g} s "
                f"{_pct(r['still_steering_frac'])}; {_pct(r['reached_frac'])} entered the box at some "
                f"step; median {fmt(r['median_cycles'])} cycles; {int(r['unresolved'])} cells with a first "
                f"period under {MIN_STEPS_PER_CYCLE} steps."
            )
    conv = pvp[pvp["converged"]]
    if len(conv):
        lines.append(
            f"- t_converged of the converged cells: median {fmt(conv['t_converged'].median())} s, 90th "
            f"percentile {fmt(conv['t_converged'].quantile(0.9))} s, latest {fmt(conv['t_converged'].max())} "
            f"s (a cell that enters the box just before the horizon and stays counts as converged)."
        )
    if not ft.empty:
        lines += [
            "",
            "Converged fraction of the admissible cells by position in S_b (0 = the +-pi/2 edge, 1 = q2d) "
            "and |v0| [rad/s]: where in S_b the steering fails.",
            "",
            md(ft),
        ]
    lines += [
        "",
        f"![ROA over (q2^0, v0), full circle; S_b, {_pct(adm['admissible_frac'])} of the plane, enlarged in the "
        "inset](roa/pvp_circle.png)",
        "",
        "![ROA zoomed on S_b: cycles](roa/pvp_zoom_cycles.png)",
        "",
        "![ROA zoomed on S_b: final PL error](roa/pvp_zoom_error.png)",
        "",
    ]
    rl, rr = s_lit.iloc[0], s_rob.iloc[0]
    lines += [
        "## The full two-stage run over the initial angles",
        "",
        f"Paper case A with the initial angles q0_2, q0_3 over a {s['na']} x {s['na']} grid of (-pi, pi] (q0_1 = "
        f"0.7 rad, at rest), dt = {s['dt']:g} s, horizon {s['t_angles']:g} s. Here 'admissible' = switched to "
        f"stage 2 (S_1 = S_a and S_b). Literal method (profile `paper`, eta = (0.5, 0.5)) and robust profile "
        f"(eta = (0.7, 0.7), every remedy, approach cycles included).",
        "",
        md(pd.concat([s_lit.assign(profile="paper"), s_rob.assign(profile="robust")])),
        "",
        f"- **Literal method**: {_pct(rl['admissible_frac'])} of the initial angles reach the switch; of those "
        f"{_pct(rl['converged_frac'])} converge, i.e. {_pct(lit['converged'].mean())} of all cells. The switched "
        f"cells end "
        + ", ".join(f"{k} {v}" for k, v in lit.loc[lit["admissible"], "status"].value_counts().items())
        + f"; their first amplitude A_first (eq. 43) has median {fmt(lit.loc[lit['admissible'], 'A_first'].median())} "
        f"rad/s^2: the PL drifts into S_b through the quadrant edge, where sin 2q = 0 ([paper cases](paper_cases.md)).",
        f"- **Robust profile**: {_pct(rr['admissible_frac'])} switch, {_pct(rr['converged_frac'])} of those converge: "
        f"**{_pct(rob['converged'].mean())} of all cells**; "
        f"{int((rob['converged'] & (rob['n_approach'] > 0)).sum())} of the {int(rob['converged'].sum())} converged "
        f"cells needed approach cycles to reach S_b, and A_first has median "
        f"{fmt(rob.loc[rob['admissible'], 'A_first'].median())} rad/s^2 (capped at A_max). Not converged: "
        + ", ".join(f"{k} {v}" for k, v in rob.loc[~rob["converged"], "status"].value_counts().items())
        + ".",
        "",
        "![full two-stage run, literal method](roa/initial_angles_literal.png)",
        "",
        "![full two-stage run, robust profile](roa/initial_angles_robust.png)",
        "",
    ]
    lines += [
        "## One cycle against the nilpotent prediction",
        "",
        "One steering cycle from every admissible ideal PVP start: `ratio_q` = (q2d - q2^1)/(q2d - q2^0) against "
        "eta1 (corrected for the rounding of T to whole steps), `ratio_v` = v1/v0 against eta2; `dq_ratio` = "
        "Delta q / (v0 T) (eq. 27 predicts 1), `dv_ratio` = Delta v over eq. 36 (predicts 1). "
        "`period_correction` 1: eq. 41 with the mean velocity (1 + eta2) v0 / 2. Over the cells with "
        f"T >= {MIN_STEPS_PER_CYCLE} dt ({int(oc['resolved'].sum())} of {len(oc)}), dt = {s['dt']:g} s.",
        "",
        md(soc),
        "",
    ]
    for _, r in soc.iterrows():
        lines.append(
            f"- eta = ({r['eta1']:g}, {r['eta2']:g}), period correction {'on' if r['period_correction'] else 'off'}: "
            f"median ratio_q {fmt(r['ratio_q_median'])} (|misfit| {fmt(r['misfit_q_median_abs'])}), median "
            f"ratio_v {fmt(r['ratio_v_median'])}, Delta q / (v0 T) {fmt(r['dq_ratio_median'])}."
        )
    lines += [
        "",
        "The PL covers about (1 + eta2)/2 of `v0 T` in one cycle, because the cycle itself slows it; eq. 41 "
        "with the mean velocity (the period correction) brings the position ratio closer to eta1.",
        "",
        "![one-cycle misfit](roa/one_cycle.png)",
        "",
        f"Map wall times: PVP map {times['pvp']:.0f} s, initial-angle maps {times['angles']:.0f} s, one-cycle "
        f"map {times['one_cycle']:.0f} s. Tables: `roa/*.csv` (one row per cell; "
        "`pvp_admissible.csv`: the S_b cells, the others are not simulated).",
    ]
    return lines


if __name__ == "__main__":
    main()
