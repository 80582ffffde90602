"""The Monte Carlo robustness study of AAP1: ``sweeps/mc_aap1.toml`` (two remedies on the
literal method) and ``sweeps/mc_aap1_robust.toml`` (the same rows, ``profile = "robust"``).

Runs both sweeps with :func:`pmlum_jax.sweep.run_sweep` (full mode: into
``results/analysis/monte_carlo/``, so a re-run resumes), writes each report with
:func:`pmlum_jax.report.robustness_report` into ``mc_aap1/`` and ``mc_aap1_robust/``, and
``monte_carlo.md``: success per disturbance level with Wilson intervals against the target
(at least 90 % of the robust rows converge and hold at every level), and the failures.

    python -m analysis.monte_carlo [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pmlum_jax.report import robustness_report, status_counts, wilson_interval
from pmlum_jax.sweep import read_toml, run_sweep

from ._common import SWEEPS, Timer, fmt, footer, md, out_dir, parser, pct, save, work_dir

NAME = "monte_carlo"
STUDIES = ("mc_aap1", "mc_aap1_robust")
TARGET = 0.90  # issue 7: >= 90 % of the robust rows converge and hold, at every disturbance level


def definition(name: str, quick: bool) -> dict:
    """The shipped sweep file as a dict; ``quick``: 10 draws per level and a 40 s horizon."""
    d = read_toml(SWEEPS / f"{name}.toml")
    if quick:
        d["run"] = dict(d["run"], samples=10, t_final=40.0, chunk_size=64)
    return d


def by_level(df: pd.DataFrame) -> pd.DataFrame:
    """Success (status converged) per disturbance level, Wilson 95 % CI, and the status counts."""
    rows = []
    for lvl, g in df.groupby("dist", sort=True):
        k, n = int(g["status"].eq("converged").sum()), len(g)
        lo, hi = wilson_interval(k, n)
        counts = g["status"].value_counts()
        rows.append(
            {
                "dist [N m]": lvl,
                "rows": n,
                "converged": k,
                "rate": k / n,
                "95 % CI lo": lo,
                "95 % CI hi": hi,
                **{s: int(counts.get(s, 0)) for s in ("not_switched", "steering_failed", "timeout", "diverged")},
            }
        )
    return pd.DataFrame(rows)


def diagnose(df: pd.DataFrame) -> pd.DataFrame:
    """Each failed row by what it reached: the status plus where in the method it stopped."""
    f = df[~df["status"].eq("converged")]
    t1 = np.isfinite(f["t1"].to_numpy(float))
    entered = np.isfinite(f["t_first_entry"].to_numpy(float))
    appr = f["n_approach"].to_numpy(float) > 0
    why = np.select(
        [
            f["status"].eq("diverged"),
            f["status"].eq("not_switched") & ~t1,
            f["status"].eq("not_switched") & t1 & appr,
            f["status"].eq("not_switched") & t1,
            f["status"].eq("timeout") & entered,
            f["status"].eq("timeout"),
            f["status"].eq("steering_failed") & entered,
        ],
        [
            "diverged (non-finite state or |qd| >= 1e3 rad/s)",
            "not switched: S_a never held (stage-1 error stays above e1, e2)",
            "not switched: S_a held, approach cycles ran, S_b never reached",
            "not switched: S_a held, S_b never entered",
            "still steering at the horizon, inside the box earlier",
            "still steering at the horizon, never inside the box",
            "steering failed: inside the box at some step, out of it at the horizon",
        ],
        "steering failed: switched, never inside the box",
    )
    t = pd.DataFrame({"dist": f["dist"], "failure": why})
    out = t.groupby(["failure", "dist"]).size().unstack("dist", fill_value=0)
    out.columns = [f"dist {c:g}" for c in out.columns]
    out["total"] = out.sum(axis=1)
    return out.sort_values("total", ascending=False).reset_index()


def model_error_effect(df: pd.DataFrame, bins=4) -> pd.DataFrame:
    """Success by model-error bin (the plant's m, L, l, J scaled by 1 + model_error)."""
    e = pd.cut(
        df["model_error"], np.linspace(df["model_error"].min(), df["model_error"].max(), bins + 1), include_lowest=True
    )
    g = df.assign(bin=e, ok=df["status"].eq("converged")).groupby("bin", observed=True)["ok"]
    return pd.DataFrame(
        {"model_error": [str(i) for i in g.mean().index], "rows": g.size().to_numpy(), "rate": g.mean().to_numpy()}
    )


def replay(row: pd.Series, d: dict, t_final: float):
    """Re-simulate one row of an AAP1 case-A sweep file with its trajectory (the scenario built
    from the row's columns as the sweep builds it: initial state, disturbance on the active
    joints, the plant scaled by 1 + model_error, the controller keeping the nominal model)."""
    from pmlum_jax.cases import disturbance_vector, paper_case
    from pmlum_jax.model import scale_arm
    from pmlum_jax.simulation import make_scenario, simulate

    c = paper_case(d["preset"], d.get("case", "A"))
    n = len(c["q0"])
    base = {k: v for k, v in d["base"].items() if k not in ("dist_joints",)}
    q0 = [float(row[f"q0_{i + 1}"]) if f"q0_{i + 1}" in row else c["q0"][i] for i in range(n)]
    qd0 = [float(row[f"qd0_{i + 1}"]) if f"qd0_{i + 1}" in row else c["qd0"][i] for i in range(n)]
    e = 1 + float(row["model_error"])
    scn = make_scenario(
        c["arm"],
        q0,
        c["q_d"],
        qd0=qd0,
        arm_plant=scale_arm(c["arm"], e, e, e, e),
        dist=disturbance_vector(n, float(row["dist"]), d["base"].get("dist_joints", "all")),
        P=c["P"],
        D=c["D"],
        dt=d["run"]["dt"],
        **base,
    )
    return simulate(scn, t_final)


def _level_figure(levels: dict, t_final: float):
    """Success per disturbance level of each study; ``t_final`` the runs' horizon [s] (the
    y-label's 'held at'). Each study's rate labels sit on its own side of its points (the
    first study's on the left, the second's on the right), so equal rates never overlap."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    for i, (name, t) in enumerate(levels.items()):
        side = -1 if i % 2 == 0 else 1
        x = np.arange(len(t)) + side * 0.09
        yerr = np.clip(np.vstack([t["rate"] - t["95 % CI lo"], t["95 % CI hi"] - t["rate"]]), 0, None)
        ax.errorbar(x, t["rate"], yerr=yerr, fmt="o", capsize=4, ms=6, label=name)
        for xi, r in zip(x, t["rate"]):
            ax.annotate(
                f"{100 * r:.1f} %",
                (xi, r),
                textcoords="offset points",
                xytext=(8 * side, -3),
                ha="left" if side > 0 else "right",
                fontsize=8,
            )
    t = next(iter(levels.values()))
    ax.set_xticks(np.arange(len(t)), [f"{v:g}" for v in t["dist [N m]"]])
    ax.set_xlim(-0.6, len(t) - 0.4)  # room for the labels on both sides of the points
    ax.axhline(TARGET, color="k", ls="--", lw=1, label=f"target {TARGET:.0%} (robust rows)")
    ax.set_xlabel("disturbance on the active joints [N m]")
    ax.set_ylabel(f"converged and held at {t_final:g} s")
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_ylim(-0.03, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center left")
    ax.set_title("AAP1 Monte Carlo: success per disturbance level (95 % Wilson CI)", fontsize=10)
    fig.tight_layout()
    return fig


def main(argv=None) -> dict:
    a = parser(__doc__).parse_args(argv)
    out = out_dir(a)
    work = work_dir(a, out, NAME)
    clock = Timer()
    frames, levels, diags, me, walls = {}, {}, {}, {}, {}
    for name in STUDIES:
        d = definition(name, a.quick)
        t = Timer()
        df = run_sweep(d, out=None if work is None else work / name, progress=False)
        walls[name] = t()
        frames[name] = df
        robustness_report(df, list(d["axes"]), out / name)
        levels[name] = by_level(df)
        diags[name] = diagnose(df)
        me[name] = model_error_effect(df)
        levels[name].to_csv(out / name / "success_by_level.csv", index=False)
        diags[name].to_csv(out / name / "failures.csv", index=False)
    d0 = definition(STUDIES[0], a.quick)
    run = d0["run"]
    save(_level_figure(levels, float(run["t_final"])), out / "monte_carlo_levels.png")
    lines = [
        "# Monte Carlo robustness of AAP1",
        "",
        f"{len(frames[STUDIES[0]])} rows per study: AAP1 case A with random initial angles "
        "(q0_1 ~ U(0.4, 1.0), q0_2 ~ U(0.3, 0.9), q0_3 ~ U(0.5, 1.1) rad), PL velocity qd0_3 ~ N(0, 0.02^2) "
        "clipped to +-0.05 rad/s, a constant disturbance on the active joints (levels "
        + ", ".join(f"{v:g}" for v in d0["axes"]["dist"]["values"])
        + " N m; the paper's case C has 2e-3) "
        "and a model error: the plant's m, L, l, J scaled by 1 + U(-0.1, 0.1), the controller keeping "
        f"the nominal model. {run['samples']} draws per level, horizon {run['t_final']:g} s, dt = "
        f"{run['dt']:g} s. Success = status `converged`: every joint within 5 mrad and 5 mrad/s of its "
        "target from `t_converged` (the start of the final stay) to the horizon. The two studies draw the "
        "same rows (same seed and axes):",
        "",
        "- `sweeps/mc_aap1.toml`: the literal method with two remedies (S_b margin 0.3, link-m feedback);",
        '- `sweeps/mc_aap1_robust.toml`: `profile = "robust"`, every remedy '
        "([method §7](method.md), option table in the [README](../README.md#controller-options)).",
        "",
        "![success per level](monte_carlo_levels.png)",
        "",
    ]
    rob = levels["mc_aap1_robust"]
    meets = bool((rob["rate"] >= TARGET).all())
    worst = rob.loc[rob["rate"].idxmin()]
    lines += ["## Success per disturbance level", ""]
    for name in STUDIES:
        df = frames[name]
        k, n = int(df["status"].eq("converged").sum()), len(df)
        lo, hi = wilson_interval(k, n)
        lines += [
            f"### {name}",
            "",
            f"Overall {k} of {n} = {100 * k / n:.1f} % (95 % CI {100 * lo:.1f} to {100 * hi:.1f} %); "
            f"sweep wall time {walls[name]:.0f} s. Report: [{name}/report.md]({name}/report.md).",
            "",
            md(
                levels[name].assign(
                    **{
                        c: levels[name][c].map(lambda v: f"{100 * v:.1f} %")
                        for c in ("rate", "95 % CI lo", "95 % CI hi")
                    }
                )
            ),
            "",
        ]
    lines += [
        "## Against the target",
        "",
        f"Target (issue 7): at least {TARGET:.0%} of the rows of `mc_aap1_robust.toml` converge and hold, at "
        f"every disturbance level. **{'Met' if meets else 'Not met'}**: the lowest level rate is "
        f"{100 * worst['rate']:.1f} % at {worst['dist [N m]']:g} N m (95 % CI {100 * worst['95 % CI lo']:.1f} "
        f"to {100 * worst['95 % CI hi']:.1f} %); "
        + (
            "every level's CI lies above the target."
            if (rob["95 % CI lo"] >= TARGET).all()
            else "not every level's CI lies above the target."
        )
        + "",
        "",
    ]
    lines += [
        "## Failures and why",
        "",
        "Every failed row classified by how far it got (S_a, approach, S_b, the tolerance box):",
        "",
    ]
    for name in STUDIES:
        dg = diags[name]
        lines += [f"### {name}", ""]
        if dg.empty:
            lines += ["No failed rows.", ""]
            continue
        top = dg.iloc[0]
        lines += [
            md(dg),
            "",
            f"Dominant: **{top['failure']}**, {int(top['total'])} of {int(dg['total'].sum())} failed rows.",
            "",
        ]
        lines += ["Success by model error (the failures' other driver):", "", md(me[name]), ""]
    lines += _why(frames, a.quick)
    lines += ["## Statuses", ""]
    for name in STUDIES:
        lines += [f"### {name}", "", md(status_counts(frames[name])), ""]
    lines += footer(NAME, a.quick, clock())
    (out / f"{NAME}.md").write_text("\n".join(lines))
    print(f"wrote {out / (NAME + '.md')}, {', '.join(f'{s}/' for s in STUDIES)} in {clock():.0f} s")
    return dict(frames=frames, levels=levels, failures=diags, page=out / f"{NAME}.md", wall_s=walls)


def _why(frames: dict, quick: bool = False) -> list[str]:
    """What the numbers say about the causes, measured on the frames (and a few replayed rows)."""
    lit, rob = frames["mc_aap1"], frames["mc_aap1_robust"]
    lines = ["## What the failures say", ""]
    # literal + remedies: the stage-1 steady error under a disturbance, and S_b by chance
    dist = lit["dist"] > 0
    no_t1 = ~np.isfinite(lit["t1"].to_numpy(float))
    lines.append(
        f"- `mc_aap1`: of the {int(dist.sum())} disturbed rows, {int((no_t1 & dist).sum())} never reach "
        f"S_a (the PD law of eq. 16 leaves a steady error above e1 = e2 = 1e-4 under a constant torque); "
        f"of the {int((~dist).sum())} undisturbed rows, "
        f"{int((~dist & lit['status'].eq('not_switched')).sum())} never switch (after stage 1 the PL "
        f"drifts at the velocity stage 1 left, and enters S_b only by chance)."
    )
    fail = ~rob["status"].eq("converged")
    if fail.any():
        r = rob[fail]
        lines.append(
            f"- `mc_aap1_robust`: {int(fail.sum())} failed rows, statuses "
            + ", ".join(f"{k} {v}" for k, v in r["status"].value_counts().items())
            + "."
        )
        ns = r[r["status"].eq("not_switched")]
        if len(ns):
            lo = float(ns["model_error"].min())
            above = rob["model_error"] >= lo
            lines.append(
                f"- The {len(ns)} robust rows that never switch all have a model error of at least "
                f"{fmt(lo)} (the plant's links that much heavier and longer than the controller's model): of the "
                f"{int(above.sum())} rows with model_error >= {fmt(lo)}, {int((above & fail).sum())} fail "
                f"({pct(int((above & fail).sum()), int(above.sum()))}), against "
                f"{int((~above & fail).sum())} of the {int((~above).sum())} rows below it. They reach S_a "
                f"(median t1 {fmt(ns['t1'].median())} s) and run {fmt(ns['n_approach'].min())} to "
                f"{fmt(ns['n_approach'].max())} approach cycles (converged rows: median "
                f"{fmt(rob.loc[~fail, 'n_approach'].median())}), but the PL ends {fmt(ns['final_q_error_3'].min())} "
                f"to {fmt(ns['final_q_error_3'].max())} rad from q2d, never inside S_b. The disturbance level "
                f"plays no part (see the table above)."
            )
            lines += _replayed(ns.head(2 if quick else 6))
        to = r[r["status"].eq("timeout")]
        if len(to):
            lines.append(
                f"- {len(to)} robust rows are still steering at the horizon (switch at "
                + ", ".join(f"{fmt(x)}" for x in to["t_switch"])
                + " s): undecided, not failed."
            )
    else:
        lines.append("- `mc_aap1_robust`: no failed rows.")
    return lines + [""]


def _replayed(rows: pd.DataFrame) -> list[str]:
    """Replay failed robust rows with their trajectories: where the PL spends the second half."""
    d = read_toml(SWEEPS / "mc_aap1_robust.toml")
    t_final = float(rows.attrs.get("t_final", d["run"]["t_final"]))
    out, same = [], True
    for _, row in rows.iterrows():
        r = replay(row, d, t_final)
        same &= r.metrics["status"] == row["status"] and r.metrics["n_approach"] == row["n_approach"]
        tr = r.trajectory
        late = tr["t"] >= t_final / 2
        q = tr["q"][late, -1]
        out.append(
            dict(
                row=int(row["row"]),
                model_error=row["model_error"],
                q3_min=q.min(),
                q3_max=q.max(),
                speed_max=float(np.abs(tr["qd"][late, -1]).max()),
                n_approach=r.metrics["n_approach"],
            )
        )
    t = pd.DataFrame(out)
    edge = np.pi / 2
    near = bool(((t["q3_min"] > edge - 0.5) & (t["q3_max"] < edge + 0.5)).all())
    return [
        "",
        f"  Replayed with their trajectories ({len(t)} of them; the replay "
        f"{'reproduces' if same else 'does NOT reproduce'} the sweep's status and approach count), the PL "
        f"angle over the second half of the horizon:",
        "",
        md(t),
        "",
        (
            "  In every replayed row the PL swings back and forth across the quadrant edge +pi/2 "
            "(1.571 rad), reversed by one approach cycle after another, and never travels on to S_b of "
            "q2d = -1.846 rad (entered through -pi/2). A plausible reading, not verified here: near that edge "
            "sin 2q, which sets the sign of a cycle's velocity change (eq. 36), changes sign, so a cycle "
            "sized on one side of it acts the other way on the other side. Why only a plant heavier than the "
            "model by more than about 5 % ends in this loop is not established either."
            if near
            else "  The replayed rows do not all stay near the +pi/2 edge; see the table."
        ),
        "",
    ]


if __name__ == "__main__":
    main()
