"""Gradient tuning of the stage-1 gains of AAP1 case A against the paper's gains and a grid,
judged on held-out conditions with the real hybrid controller (what ``pmlum tune`` runs).

:func:`pmlum_jax.tuning.tune` (optax Adam on the smooth surrogate loss), then
:func:`pmlum_jax.tuning.compare` (paper gains, best point of a shared-gain grid, tuned gains,
each on the same held-out conditions through ``rollout_batch``). Writes ``tuning.md`` and
``tuning/`` (``tuned.toml``, ``loss.png``, ``comparison.csv``/``.md``, ``grid.csv``,
``comparison.png``).

    python -m analysis.tuning [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pmlum_jax.report import wilson_interval
from pmlum_jax.tuning import compare, comparison_markdown, tune

from ._common import Timer, fmt, footer, md, out_dir, parser, save

NAME = "tuning"


def settings(quick: bool) -> dict:
    if quick:
        return dict(iters=3, batch=2, n_eval=4, grid_n=2, t_final=20.0, dt=0.02)
    return dict(iters=150, batch=16, n_eval=64, grid_n=4, t_final=300.0, dt=0.01)


def _figure(cmp: pd.DataFrame):
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    n = cmp["n"].to_numpy()
    k = np.round(cmp["success_rate"].to_numpy() * n).astype(int)
    lo, hi = wilson_interval(k, n)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4.0), layout="constrained")
    x = np.arange(len(cmp))
    ax.bar(x, cmp["success_rate"], color=["0.6", "C1", "C0"][: len(cmp)])
    ax.errorbar(
        x,
        cmp["success_rate"],
        yerr=np.clip(np.vstack([cmp["success_rate"] - lo, hi - cmp["success_rate"]]), 0, None),
        fmt="none",
        ecolor="k",
        capsize=5,
    )
    for xi, (kk, nn) in enumerate(zip(k, n)):
        ax.text(xi, 0.01, f"{kk} / {nn}", ha="center", va="bottom", fontsize=9)
    ax.set_xticks(x, cmp["gains"], fontsize=9)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_ylim(0, max(0.1, float(np.nanmax(hi)) * 1.15))
    ax.set_ylabel("converged on held-out conditions")
    ax.set_title("success (95 % Wilson CI)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    bx.bar(x - 0.2, cmp["t1_median"], 0.4, label="median t1 [s]", color="C2")
    bx.bar(x + 0.2, cmp["t_converged_median"], 0.4, label="median t_converged [s] (converged rows)", color="C4")
    bx2 = bx.twinx()
    bx2.plot(x, cmp["max_abs_tau"], "kD", label="max |tau| [N m] (right)")
    bx2.set_ylabel("max |tau| [N m]")
    bx.set_xticks(x, cmp["gains"], fontsize=9)
    bx.set_ylabel("time [s]")
    bx.set_title("speed and effort", fontsize=10)
    h1, l1 = bx.get_legend_handles_labels()
    h2, l2 = bx2.get_legend_handles_labels()
    bx.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
    bx.grid(axis="y", alpha=0.3)
    return fig


def _mostly_timeout(cmp: pd.DataFrame) -> bool:
    """Whether, for every setting, timeout is the most frequent failure status."""
    for text in cmp["statuses"]:
        counts = {k: int(v) for k, v in (x.rsplit(" ", 1) for x in text.split(", "))}
        fails = {k: v for k, v in counts.items() if k != "converged"}
        if fails and max(fails, key=fails.get) != "timeout":
            return False
    return True


def main(argv=None) -> dict:
    a = parser(__doc__).parse_args(argv)
    out = out_dir(a)
    d = out / NAME
    d.mkdir(exist_ok=True)
    s = settings(a.quick)
    clock = Timer()
    t = Timer()
    res = tune("AAP1", "A", iters=s["iters"], batch=s["batch"], seed=0, progress=False)
    t_tune = t()
    t = Timer()
    cmp = compare(res, n_eval=s["n_eval"], t_final=s["t_final"], dt=s["dt"], grid_n=s["grid_n"])
    t_cmp = t()
    res.write(d)
    grid = pd.DataFrame(cmp.attrs["grid"])
    grid.to_csv(d / "grid.csv", index=False)
    save(_figure(cmp), d / "comparison.png")
    by = cmp.set_index("gains")
    paper, tuned = by.loc["paper"], by.loc["tuned"]
    gname = [g for g in cmp["gains"] if g.startswith("grid")][0]
    grid_best = by.loc[gname]
    o = res.options
    show = cmp[
        [
            "gains",
            "P",
            "D",
            "n",
            "success_rate",
            "success_95ci",
            "t_converged_median",
            "t_converged_p95",
            "t1_median",
            "endpoint_error_median",
            "max_abs_tau",
            "only_this",
            "only_paper",
            "mcnemar_p",
            "statuses",
        ]
    ]
    lines = [
        "# Tuning the stage-1 gains (AAP1 case A)",
        "",
        "`pmlum_jax.tuning.tune` minimises a smooth surrogate of the closed loop with optax Adam (stage-1 "
        "settling ITSE + effort + the PL error after 8 steering cycles from ideal PVP starts; the loss, the "
        "smoothing of the discrete events and the sampling of conditions are described in the module's "
        "docstring and `pmlum tune --help`), starting from the paper's gains. `compare` then runs the paper's "
        "gains, the best point of a shared (P, D) grid and the tuned gains on the same held-out conditions "
        "with the real hybrid controller. This is what `pmlum tune --preset AAP1 --case A` does.",
        "",
        f"Settings: {s['iters']} Adam iterations on {s['batch']} training conditions (seed 0), {s['n_eval']} "
        f"held-out conditions (seed [0, 1]), a {s['grid_n']} x {s['grid_n']} grid, comparison horizon "
        f"{s['t_final']:g} s at dt = {s['dt']:g} s, controller = literal method with sb_margin = {o['sb_margin']} "
        f"and link_m_feedback = {o['link_m_feedback']} (eta = {o['eta']}), success tolerance 1e-3 rad and "
        f"rad/s held to the horizon. Tuning took {t_tune:.0f} s (compile included), the comparison {t_cmp:.0f} s.",
        "",
        "## Result",
        "",
        f"- Loss {fmt(res.history[0])} -> {fmt(res.final_loss)}; P {fmt(res.initial['P'][0])} -> "
        f"{fmt(res.params['P'][0])}, D {fmt(res.initial['D'][0])} -> {fmt(res.params['D'][0])}.",
        f"- Converged on the held-out conditions: paper {int(round(paper['success_rate'] * paper['n']))} / "
        f"{int(paper['n'])}, grid best (P {grid_best['P']}, D {grid_best['D']}) "
        f"{int(round(grid_best['success_rate'] * grid_best['n']))} / {int(grid_best['n'])}, tuned "
        f"{int(round(tuned['success_rate'] * tuned['n']))} / {int(tuned['n'])}.",
        f"- Paired against the paper's gains on the same conditions: the tuned gains bring in "
        f"{int(tuned['only_this'])} conditions the paper's miss and lose {int(tuned['only_paper'])} "
        f"(exact McNemar p = {fmt(tuned['mcnemar_p'])}); the grid point {int(grid_best['only_this'])} / "
        f"{int(grid_best['only_paper'])} (p = {fmt(grid_best['mcnemar_p'])}).",
        f"- Median t1 {fmt(paper['t1_median'])} s (paper) -> {fmt(tuned['t1_median'])} s (tuned); largest "
        f"|tau| {fmt(paper['max_abs_tau'])} -> {fmt(tuned['max_abs_tau'])} N m (grid best "
        f"{fmt(grid_best['max_abs_tau'])}).",
        "- Statuses: " + "; ".join(f"{g}: {st}" for g, st in zip(cmp["gains"], cmp["statuses"])) + ".",
        "",
        (
            f"The tuned gains converge on {int(round(tuned['success_rate'] * tuned['n']))} held-out conditions, the "
            f"grid's best point on {int(round(grid_best['success_rate'] * grid_best['n']))} and the paper's gains on "
            f"{int(round(paper['success_rate'] * paper['n']))} (paired against the paper's: p = "
            f"{fmt(tuned['mcnemar_p'])} and {fmt(grid_best['mcnemar_p'])}); the tuned gains' peak torque is "
            f"{fmt(tuned['max_abs_tau'] / max(paper['max_abs_tau'], 1e-12))} times the paper's."
            if tuned["success_rate"] > grid_best["success_rate"]
            else "The surrogate's optimum is not the real controller's best here: the grid's best point (chosen on the "
            f"training conditions with the real rollout) converges on "
            f"{int(round(grid_best['success_rate'] * grid_best['n']))} held-out conditions, the tuned gains on "
            f"{int(round(tuned['success_rate'] * tuned['n']))}, with "
            f"{fmt(grid_best['max_abs_tau'] / max(tuned['max_abs_tau'], 1e-12))} times the tuned gains' peak torque."
        )
        + " "
        + (
            "Under every setting most failures are runs still steering at the horizon (timeout): with the stop "
            "rule steering goes on until the PL is at rest within 1e-6 rad and rad/s. "
            if _mostly_timeout(cmp)
            else ""
        )
        + "One seed, one case: no general claim. The loss does not see the PL state that stage 1 leaves, "
        "which decides whether S_b is ever entered (`not_switched`); the robust profile's approach cycles "
        "(not used here) address that failure directly ([Monte Carlo](monte_carlo.md)).",
        "",
        "![comparison](tuning/comparison.png)",
        "",
        "![loss and parameters per iteration](tuning/loss.png)",
        "",
        "## Comparison table",
        "",
        md(show, ".4g"),
        "",
        "The caption `pmlum tune` writes with it:",
        "",
        comparison_markdown(res).split("\n\n")[0],
        "",
        "## The grid (training conditions)",
        "",
        md(grid[["P", "D", "success_rate", "t_converged_median", "t1_median", "t1_reached", "max_abs_tau"]], ".4g"),
        "",
        "Files: [tuned.toml](tuning/tuned.toml) (read by `pmlum simulate --params`), "
        "[comparison.csv](tuning/comparison.csv), [grid.csv](tuning/grid.csv).",
    ]
    lines += footer(NAME, a.quick, clock())
    (out / f"{NAME}.md").write_text("\n".join(lines))
    print(f"wrote {out / (NAME + '.md')} and {d}/ in {clock():.0f} s")
    return dict(result=res, comparison=cmp, grid=grid, page=out / f"{NAME}.md")


if __name__ == "__main__":
    main()
