"""Tuning the robust profile: the Monte Carlo distribution and the paper's 12 cases.

1. ``sweeps/mc_aap1_robust.toml``: :func:`pmlum_jax.tuning.tune` (what ``pmlum tune`` runs) with
   ES, CMA-ES and random search at the same budget, each judged on the same held-out rows
   against the robust defaults; a sensitivity map of held-out success over 2-D slices.
2. The paper's cases, per preset (its three cases, case C's torque on the active joints):
   ES on the 3 rows at a coarser step, then the paper's step (1 ms) and horizon (150 s).

Writes ``tuning.md`` and ``tuning/`` (figures, CSVs and the parameter files
``mc_aap1_robust.toml``, ``paper_<PRESET>.toml``, ready for ``--params``). The tuning runs
are checkpointed under ``results/analysis/tuning`` (a re-run with the same definitions and
settings resumes).

    python -m analysis.tuning [--quick] [--out DIR] [--figures | --model-error-grid]

``--figures`` redraws the figures from the tables already in the output folder, without a rollout.
``--model-error-grid`` runs only :func:`model_error_grid` (the defaults, the mean-tuned and the
risk-aware file against the model-error level) and replaces its section of the page in place.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from pmlum_jax import tuning as T
from pmlum_jax.cases import PAPER, paper_case
from pmlum_jax.stats import wilson_interval
from pmlum_jax.sweep import load_definition, read_params, read_toml, run_sweep

from ._common import (
    DOCS,
    RESULTS,
    ROOT,
    SWEEPS,
    Timer,
    cpu,
    fmt,
    footer,
    machine_line,
    md,
    out_dir,
    parser,
    save,
    splice,
)

NAME = "tuning"
MC = dict(
    sweep=str(SWEEPS / "mc_aap1_robust.toml"),
    names=["P", "D", "e1", "e2", "eta1", "eta2", "approach_v", "A_max"],
    methods=("es", "cma", "random"),
    tau_max=3.75,  # N m: 0.97 x the defaults' p95 on the validation rows (3.88 N m)
    w_tau=10.0,
    settings=dict(iters=100, train_rows=1000, rows=64, pairs=4, sigma=0.1, lr=0.05, check_every=10, check_rows=512),
    held_out_rows=1024,
    out=str(RESULTS / "analysis" / "tuning" / "mc"),
)
RISK_SECTION = [  # the page's section on --objective, --widen, --train-file, the shift and the bias estimate
    "## Objectives, wider training rows, the shift and the bias estimate",
    "",
    "`--objective` sets how a candidate's row scores become its objective. Each method only ranks candidates "
    "by it (ES's antithetic estimate is then the gradient of the smoothed risk measure: the test suite checks it "
    "against central differences of a smoothed CVaR), so every method takes every objective.",
    "",
    "- `mean` (the default): the mean score, as above; a run with it gives the same result, bit for bit, as "
    "before the option existed.",
    "- `cvar:ALPHA` (0 < ALPHA <= 1): the mean of the worst ceil(ALPHA n) of the n rows' scores, the "
    "conditional value at risk that EPOpt (Rajeswaran et al., ICLR 2017) trains on. It is taken on each "
    "iteration's `--rows` training rows, so with ALPHA below 1 / rows a candidate is ranked by its one worst row.",
    "- `worst:AXIS`: the largest per-level mean score over the levels of a grid axis of the sweep file "
    "(`worst:dist` on sweeps/mc_aap1_robust.toml: the worst of its four disturbance levels).",
    "",
    "**Training wider than judged.** `--widen AXIS=LO:HI` (repeatable) draws a random axis uniform in [LO, HI) "
    "for the training rows only; the other axes' draws stay as they were. `--train-file FILE` draws the training "
    "rows from another sweep file (the same `[run]` dt and t_final; its `[base]` sets the options not tuned); "
    "`--widen` then applies to it. The validation rows, which choose each method's output, and the held-out rows "
    "stay the file's.",
    "",
    "**Out of distribution.** Every run also runs the defaults and each result on `--held-out-rows` shifted rows "
    "(seed + 4): `--shift AXIS=LO:HI` (repeatable: a random axis uniform in [LO, HI), the others as in the file), "
    "or the rows of `--shift-file FILE` (with `--shift` applied to it); by default every random axis at twice its "
    "half-width around its centre (a normal axis: twice its std and its bounds' distances from the mean), clipped "
    "to the values the axis accepts (model_error > -1, eta1 < 1, ...). `ood.md` and `ood.csv` give success "
    "(Wilson 95 % interval) and the objective on the held-out and the shifted rows side by side (the objective "
    "NaN on a shift file without the grid axis of `worst:AXIS`), and on the shifted rows the rows gained and lost "
    "against the defaults (exact McNemar).",
    "",
    "**Simulation optimization bias** (Muratore et al., SPOTA, CoRL 2018): each result's objective on fresh "
    "rows of its training distribution minus that on its own training rows, with a percentile bootstrap 95 % "
    "interval (`bias.csv`, `ood.md`, printed). The fresh rows are the held-out rows, or with `--widen` or "
    "`--train-file` as many rows drawn from the training distribution (seed + 5). A positive bias is how much "
    "better the result looks on the rows it was tuned on than on rows it never saw; the shifted rows say how far "
    "beyond its distribution it holds.",
    "",
    "A bad objective, axis or range is refused before any rollout, in one line naming the flag and the "
    "accepted values (exit 2).",
    "",
]
SLICES = (("eta1", "eta2"), ("e1", "e2"), ("P", "D"), ("approach_v", "eta2"), ("A_max", "approach_v"))
PAPER_NAMES = ["eta1", "eta2", "e1", "e2", "approach_v", "approach_T", "sb_margin"]
PAPER_RUN = dict(dt=0.005, t_final=150.0, verify_dt=1e-3)
PAPER_SETTINGS = dict(iters=60, train_rows=3, rows=3, pairs=8, sigma=0.1, lr=0.05, check_every=5, check_rows=3)


def settings(quick: bool) -> dict:
    if quick:
        return dict(
            mc=dict(MC, names=["eta1", "e1"], out=None, held_out_rows=8),
            mc_run=dict(dt=0.05, t_final=20.0),
            mc_settings=dict(iters=2, train_rows=8, rows=3, pairs=2, sigma=0.1, lr=0.05, check_every=1, check_rows=8),
            slices=(("eta1", "e1"),),
            grid=3,
            slice_rows=4,
            presets=("AAP1",),
            paper_run=dict(dt=0.05, t_final=20.0, verify_dt=0.05),
            paper_settings=dict(PAPER_SETTINGS, iters=2, pairs=2, check_every=1),
        )
    return dict(
        mc=MC,
        mc_run=None,
        mc_settings=MC["settings"],
        slices=SLICES,
        grid=8,
        slice_rows=32,
        presets=tuple(PAPER),
        paper_run=PAPER_RUN,
        paper_settings=PAPER_SETTINGS,
    )


# --- the Monte Carlo distribution ------------------------------------------------------------


def sensitivity(res, pairs, n: int, rows: int) -> pd.DataFrame:
    """Held-out success over ``n x n`` grids of two tuned options (the others at the ES
    result), on the first ``rows`` held-out rows; the grids span each option's interval
    (``z`` in [-2.5, 2.5])."""
    space, ev, held = res["space"], res["evaluator"], res["pools"]["held"]
    z_es = res["traces"][0].best_z
    idx = np.arange(min(rows, len(held)))
    grid = np.linspace(-2.5, 2.5, n)
    out = []
    for a, b in pairs:
        ia, ib = space.names.index(a), space.names.index(b)
        Z = np.repeat(z_es[None], n * n, axis=0)
        Z[:, ia], Z[:, ib] = np.repeat(grid, n), np.tile(grid, n)
        met = ev.run(held, np.tile(idx, len(Z)), np.repeat(space.x(Z), len(idx), axis=0))
        ok = (met["status"] == 0).reshape(len(Z), len(idx))
        X = space.x(Z)
        for j in range(len(Z)):
            out.append(dict(slice=f"{a}/{b}", x_name=a, y_name=b, x=X[j, ia], y=X[j, ib], success=ok[j].mean()))
    return pd.DataFrame(out)


def _sensitivity_figure(sens: pd.DataFrame, space, x_es: dict):
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    x0 = space.values(space.z0)
    slices = list(dict.fromkeys(sens["slice"]))
    cols = min(3, len(slices))
    nrow = -(-len(slices) // cols)
    fig, axes = plt.subplots(nrow, cols, figsize=(4.4 * cols, 3.9 * nrow), layout="constrained", squeeze=False)
    for ax in axes.flat[len(slices) :]:
        ax.set_visible(False)
    for ax, name in zip(axes.flat, slices):
        s = sens[sens["slice"] == name]
        a, b = s["x_name"].iloc[0], s["y_name"].iloc[0]
        xs, ys = np.unique(s["x"]), np.unique(s["y"])
        P = s.pivot_table(index="y", columns="x", values="success").to_numpy()
        im = ax.pcolormesh(_edges(xs, space, a), _edges(ys, space, b), P, vmin=0, vmax=1, cmap="viridis")
        ax.plot(x0[a], x0[b], "w^", ms=9, mec="k", label="defaults' values")
        ax.plot(x_es[a], x_es[b], "r*", ms=12, mec="k", label="ES result")
        for ax_name, axis, v in ((a, "x", xs), (b, "y", ys)):
            k = space.knobs[space.names.index(ax_name)]
            if k.log:
                getattr(ax, f"set_{axis}scale")("log")
                ticks = v[:: max(1, len(v) // 4)]
                getattr(ax, f"set_{axis}ticks")(ticks, [f"{t:.2g}" for t in ticks])
                getattr(ax, f"{axis}axis").set_minor_formatter(NullFormatter())
            getattr(ax, f"set_{axis}label")(f"{ax_name} [{k.unit or '-'}]")
        ax.set_title(f"{a} x {b} (others at the ES result)", fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
    fig.colorbar(im, ax=axes.ravel().tolist(), label="held-out success", shrink=0.8)
    return fig


def _edges(v, space, name):
    """Cell edges of a sensitivity grid: the grid is uniform in z, so are its edges."""
    k = space.knobs[space.names.index(name)]
    z = np.asarray(k.z(v), float)
    h = (z[-1] - z[0]) / max(len(z) - 1, 1)
    return k.x(np.linspace(z[0] - h / 2, z[-1] + h / 2, len(z) + 1))


def _comparison_figure(tab: pd.DataFrame):
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    labels = [T.LABELS[s] for s in tab["setting"]]
    x = np.arange(len(tab))
    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(13, 4.2), layout="constrained")
    colors = ["0.6"] + [f"C{i}" for i in range(len(tab) - 1)]  # the methods' colours of progress.png
    ax.bar(x, tab["success"], color=colors)
    err = np.vstack([tab["success"] - tab["ci_lo"], tab["ci_hi"] - tab["success"]])
    ax.errorbar(x, tab["success"], yerr=np.clip(err, 0, None), fmt="none", ecolor="k", capsize=5)
    ax.set_ylim(0, 1.0)  # the whole scale: a zoom would make gaps of a few rows look large; the values say them
    for xi, r in enumerate(tab.itertuples()):
        text = f"{100 * r.success:.1f} %\n({100 * r.ci_lo:.1f}-{100 * r.ci_hi:.1f})\n{r.converged}/{r.n}"
        ax.text(xi, 0.5, text, ha="center", va="center", fontsize=8, bbox=dict(fc="w", ec="none", alpha=0.85))
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_title("held-out success (95 % Wilson interval)", fontsize=10)
    bx.bar(x - 0.2, tab["t_conv_median"], 0.4, label="median", color="C2")
    bx.bar(x + 0.2, tab["t_conv_p95"], 0.4, label="p95", color="C4")
    bx.set_ylabel("t_converged of converged rows [s]")
    bx.set_title("time to converge and hold", fontsize=10)
    bx.legend(fontsize=8)
    cx.bar(x, tab["tau_p95"], color=colors)
    cx.set_ylabel("p95 of max |tau| [N m]")
    cx.set_title("peak torque", fontsize=10)
    for a in (ax, bx, cx):
        a.set_xticks(x, labels, fontsize=8, rotation=15)
        a.grid(axis="y", alpha=0.3)
    return fig


# --- the paper's cases -----------------------------------------------------------------------


def paper_definition(preset: str, dt: float, t_final: float, base=None) -> dict:
    return {
        "name": f"paper_{preset}",
        "preset": preset,
        "base": dict({"profile": "robust", "dist_joints": "active"}, **(base or {})),
        "run": {"dt": dt, "t_final": t_final, "chunk_size": 4},
        "axes": {"case": {"values": ["A", "B", "C"]}},
    }


def tune_preset(preset: str, run: dict, s: dict, work, progress: bool):
    """ES on the preset's 3 cases (all rows train and check: they are the target)."""
    d = load_definition(paper_definition(preset, run["dt"], run["t_final"]))
    pool = T.Pool.draw(d, 0, d.seed)
    space = T.make_space(d, PAPER_NAMES, None, pool)
    st = T.Settings(**s)
    ev = T.Evaluator(space, st.batch, d.run.n_steps)
    ckpt = None if work is None else checkpoint_path(work, preset, d, space, st)
    obj = T.Objective(d.run.t_final, None)
    tr = T.run_method("es", space, pool, pool, ev, obj, st, checkpoint=ckpt, progress=progress)
    return space, tr, pool


def checkpoint_path(work, preset: str, d, space, st):
    """The preset's checkpoint in ``work``, named by what the run depends on (definition,
    knobs, settings): a run with another of them starts afresh instead of resuming."""
    return work / f"checkpoint_{preset}_{T.fingerprint(T.run_key(d, space, st))}.pkl"


def verify_preset(preset: str, run: dict, space, points: list, batch: int) -> list[pd.DataFrame]:
    """The preset's 3 cases at the paper's step ``verify_dt`` for each of ``points``
    (normalised points, or None: the defaults), in rollout calls of ``batch`` rows."""
    d = load_definition(paper_definition(preset, run["verify_dt"], run["t_final"]))
    pool = T.Pool.draw(d, 0, d.seed)
    n = len(pool)
    ev = T.Evaluator(space, batch, d.run.n_steps)
    out = []
    tuned = [z for z in points if z is not None]
    mets = []
    if any(z is None for z in points):
        mets.append(ev.run(pool, np.arange(n)))
    if tuned:
        X = np.concatenate([np.repeat([list(space.values(z).values())], n, axis=0) for z in tuned])
        met = ev.run(pool, np.tile(np.arange(n), len(tuned)), X)
        mets += [{k: v[i * n : (i + 1) * n] for k, v in met.items()} for i in range(len(tuned))]
    for met in mets:
        df = pool.rows[["case"]].copy()
        for k in ("t1", "t_converged", "max_abs_tau", "n_approach", "n_cycles"):
            df[k] = met[k]
        df["status"] = np.asarray(T.STATUSES)[met["status"]]
        df["score"] = T.row_scores(met, T.Objective(d.run.t_final, 1e300))
        df["paper_t1"] = [paper_case(preset, c)["meta"]["paper_t1"] for c in df["case"]]
        out.append(df)
    return out


# --- success against the model-error level ---------------------------------------------------

GRID_LEVELS = (-0.3, -0.2, -0.15, -0.1, 0.0, 0.1, 0.15, 0.2, 0.3)
GRID_SEEDS = (7, 8, 9)  # a tuning run on the file draws its rows with seeds 1 to 5
GRID_FILES = {  # label -> parameter file; None: the defaults (the robust profile)
    "defaults": None,
    "mean-tuned": DOCS / "tuning" / "mc_aap1_robust.toml",
    "risk-aware": DOCS / "tuning" / "mc_aap1_robust_risk.toml",
}
GRID_MARK = ("<!-- model-error grid: python -m analysis.tuning --model-error-grid -->", "<!-- /model-error grid -->")
GRID_ANCHOR = "## The paper's 12 cases"  # a page without the section gets it before this heading
HELD_OUT = "held-out"


def grid_definition(levels, rows_per_level: int, seed: int, base=None, run=None) -> dict:
    """sweeps/mc_aap1_robust.toml with its model_error axis the grid ``levels``, enough draws per
    grid point for ``rows_per_level`` rows per level, drawn with ``seed``; ``base``: entries
    replacing its ``[base]`` ones (a parameter file's); ``run``: ``[run]`` entries replaced."""
    raw = read_toml(SWEEPS / "mc_aap1_robust.toml")
    raw["axes"]["model_error"] = {"values": [float(x) for x in levels]}
    others = [len(ax["values"]) for k, ax in raw["axes"].items() if "values" in ax and k != "model_error"]
    raw.update(seed=int(seed), base=dict(raw["base"], **(base or {})))
    raw["run"] = dict(raw["run"], **(run or {}), samples=-(-int(rows_per_level) // int(np.prod(others))))
    return raw


def _held_out(base, run, n_rows: int) -> pd.DataFrame:
    """The rows ``pmlum tune sweeps/mc_aap1_robust.toml`` holds out (``n_rows`` of seed + 3)."""
    raw = read_toml(SWEEPS / "mc_aap1_robust.toml")
    raw["run"] = dict(raw["run"], **(run or {}))
    d = load_definition(raw, base)
    df = run_sweep(T.reseeded(d, d.seed + 3, n_rows), progress=False)
    return df[df["row"] < n_rows]


def _success_rows(label: str, level: str, model_error: float, ok: np.ndarray, ok0: np.ndarray, seed) -> dict:
    """Success of ``ok`` (converged per row) with its Wilson interval and range over ``seed``,
    and against ``ok0`` (the defaults on the same rows): the gap in points, exact McNemar."""
    from scipy.stats import binomtest

    k, n = int(ok.sum()), len(ok)
    lo, hi = wilson_interval(k, n)
    per_seed = pd.Series(ok).groupby(np.asarray(seed)).mean()
    gain, loss = int(np.sum(ok & ~ok0)), int(np.sum(~ok & ok0))
    return dict(
        setting=label,
        level=level,
        model_error=model_error,
        n=n,
        converged=k,
        success=k / n,
        ci_lo=lo,
        ci_hi=hi,
        seed_min=float(per_seed.min()),
        seed_max=float(per_seed.max()),
        vs_defaults=100 * (k - int(ok0.sum())) / n,
        only_this=gain,
        only_defaults=loss,
        mcnemar_p=float(binomtest(gain, gain + loss).pvalue) if gain + loss else 1.0,
    )


def model_error_grid(
    params_by_name: dict, levels=GRID_LEVELS, rows_per_level: int = 100, seeds=GRID_SEEDS, run=None, held_out_rows=1024
) -> pd.DataFrame:
    """Success of each parameter set (``{label: [base] entries}``, the defaults' ``None`` first)
    on sweeps/mc_aap1_robust.toml with model_error at each of ``levels`` (``rows_per_level`` rows
    per level for each of ``seeds``, rows no tuning run drew), through :func:`run_sweep`: pooled
    over the seeds, Wilson 95 % interval, the range over the seeds, and against the defaults on
    the same rows; the last level of each set, ``held-out``, is the tuning's ``held_out_rows``
    held-out rows. One row per set and level."""
    results = {}
    for label, base in params_by_name.items():
        grid = pd.concat(
            [
                run_sweep(grid_definition(levels, rows_per_level, seed, base, run), progress=False).assign(seed=seed)
                for seed in seeds
            ]
        ).sort_values(["seed", "row"])
        results[label] = (grid, _held_out(base, run, held_out_rows).sort_values("row").assign(seed=0))
    ref = next(iter(results.values()))
    out = []
    for label, frames in results.items():
        for df, df0, is_grid in zip(frames, ref, (True, False)):
            ok, ok0 = (f["status"].eq("converged").to_numpy() for f in (df, df0))
            if not is_grid:
                out.append(_success_rows(label, HELD_OUT, math.nan, ok, ok0, df["seed"]))
                continue
            for v in levels:
                at = np.isclose(df["model_error"].to_numpy(float), v)
                out.append(_success_rows(label, f"{v:+g}" if v else "0", v, ok[at], ok0[at], df["seed"][at]))
    return pd.DataFrame(out)


def grid_figure(tab: pd.DataFrame):
    """Success against the model-error level, one line per parameter set (Wilson 95 % bars),
    with target (b)'s 95 % over [-0.2, +0.2] shaded."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    fig, ax = plt.subplots(figsize=(7.5, 4.2), layout="constrained")
    ax.fill_between([-0.2, 0.2], 0.95, 1.0, color="C2", alpha=0.12, lw=0, label=">= 95 % over [-0.2, +0.2]")
    grid = tab[tab["level"] != HELD_OUT]
    for i, (label, g) in enumerate(grid.groupby("setting", sort=False)):
        x = g["model_error"].to_numpy() + 0.004 * (i - 1)  # side by side, so the bars do not hide each other
        err = np.clip(np.vstack([g["success"] - g["ci_lo"], g["ci_hi"] - g["success"]]), 0, None)
        color = "0.4" if i == 0 else f"C{i - 1}"
        ax.errorbar(x, g["success"], yerr=err, fmt="o-", ms=4, capsize=3, color=color, label=label)
    ax.set_ylim(0, 1.02)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_xlabel("model error (relative error of every inertial parameter)")
    ax.set_ylabel("converge and hold")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower center")
    ax.set_title("sweeps/mc_aap1_robust.toml, model error on a grid (95 % Wilson intervals)", fontsize=10)
    return fig


def _cell(r) -> str:
    return f"{100 * r.success:.0f} % ({100 * r.ci_lo:.0f}-{100 * r.ci_hi:.0f})"


def grid_section(tab: pd.DataFrame, files: dict, rows_per_level: int, seeds, seconds: float, quick=False) -> list[str]:
    """The page's section on :func:`model_error_grid`'s table ``tab`` (``files``: label -> the
    parameter file or None), between :data:`GRID_MARK`, with target (b) per tuned file."""
    levels = list(dict.fromkeys(tab["level"]))
    wide = pd.DataFrame(
        [
            dict(setting=label, **{lv: _cell(r) for lv, r in zip(g["level"], g.itertuples())})
            for label, g in tab.groupby("setting", sort=False)
        ]
    )[["setting", *levels]]
    where = "; ".join(f"**{label}** {_provenance(f)}" for label, f in files.items())
    lines = [
        GRID_MARK[0],
        "## Success against the model-error level",
        "",
        f"The distribution of sweeps/mc_aap1_robust.toml with its model_error axis replaced by a grid: "
        f"{rows_per_level} rows per level for each of the seeds {', '.join(map(str, seeds))} (rows no tuning run "
        f"drew: `pmlum tune` on the file draws with seeds 1 to 5), {rows_per_level * len(seeds)} rows per level "
        "in all, the same rows for every parameter set, through `run_sweep`; the last column is the study's "
        f"{int(tab.loc[tab['level'] == HELD_OUT, 'n'].iloc[0])} held-out rows (seed 3, model error uniform in "
        f"+-0.1). The parameter sets: {where}. Each cell: success (Wilson 95 % interval), in per cent. "
        f"Written by `python -m analysis.tuning --model-error-grid{' --quick' if quick else ''}` in {seconds:.0f} s "
        f"({machine_line()})." + (" **Quick mode: a smoke test; the numbers mean nothing.**" if quick else ""),
        "",
        md(wide),
        "",
        "![success against the model-error level](tuning/model_error_grid.png)",
        "",
    ]
    lines += _grid_targets(tab, list(files))
    if not quick and "risk-aware" in files:
        lines += ["", GRID_HISTORY] + (["", text] if (text := _risk_tune_text()) else [])
    lines += ["", "The table: [model_error_grid.csv](tuning/model_error_grid.csv).", "", GRID_MARK[1]]
    return lines


GRID_HISTORY = (  # how the risk-aware file was found: the runs before it (measured, not re-run by this script)
    "How the risk-aware file was found: three runs of `pmlum tune sweeps/mc_aap1_robust.toml --tune P D e1 e2 eta1 "
    "eta2 approach_v A_max --widen model_error=-0.3:0.3 --shift model_error=-0.3:0.3` at the shipped run's budget "
    "(100 iterations of 64 rows x 8 candidates, validation 512 rows every 10), on this 2-core machine shared with "
    "other work. (1) `--objective cvar:0.2` with the mean-tuned file's torque term (`--tau-max 3.75 --w-tau 10`), "
    "stopped after 68 iterations: about a fifth of the widened rows fail whatever the candidate (the defaults "
    "fail every row at -0.3), so the worst 20 % of a minibatch are failures and the objective ranks only their "
    "failure grades and torque; the training objective stayed at 3.30-3.31 (means over blocks of 10 iterations "
    "after the first) and the validation objective rose from 1.32 at the start to 1.76, 1.80, 2.36, 2.55 and 2.46 "
    "(iterations 10-50): the run would have returned the defaults. (2) `--objective cvar:0.5`, the same torque "
    "term, stopped after 59 iterations: the torque excess is unbounded, and widened rows with a very large peak "
    "torque drove the steps (the mean objective of iterations 10-19 was 272, where a row without torque excess "
    "scores at most 7); validation 0.86 at the start, 1.01-1.06 after. (3) `--objective cvar:0.5 --w-tau 0`, "
    "the file shipped as `mc_aap1_robust_risk.toml`: 100 iterations, the best validation check at iteration 60. "
    "These runs tuned the robust profile before the remedies of docs/method.md §7.5-7.6 (the gain learned from "
    "approach cycles, its wider bound, the fitted period) and §7.10 (the identification of the inertia) joined "
    'it; the file names `profile = "robust"`, so the grid above runs it with them, and it was not tuned again '
    "(the mean-tuned file was, under today's profile)."
)


def _risk_tune_text() -> str | None:
    """The risk-aware file's own tuning run in words, from the tables it wrote (copied to
    ``docs/tuning/risk_*.csv``), None where they are not there."""
    paths = [DOCS / "tuning" / f"risk_{n}.csv" for n in ("comparison", "ood", "bias")]
    if not all(f.exists() for f in paths):
        return None
    cmp, ood, bias = (pd.read_csv(f).set_index(k) for f, k in zip(paths, ("setting", "setting", "method")))
    d0, es, o0, o1, b = cmp.loc["defaults"], cmp.loc["es"], ood.loc["defaults"], ood.loc["es"], bias.loc["es"]
    return (
        "Its run's own tables ([risk_comparison.csv](tuning/risk_comparison.csv), "
        f"[risk_ood.csv](tuning/risk_ood.csv), [risk_bias.csv](tuning/risk_bias.csv); tuning {fmt(es['wall_s'])} s): "
        f"on the study's {int(es['n'])} "
        f"held-out rows {int(es['converged'])} converge ({100 * es['success']:.1f} %, [{100 * es['ci_lo']:.1f}, "
        f"{100 * es['ci_hi']:.1f}] %) against the defaults' {int(d0['converged'])} ({100 * d0['success']:.1f} %; "
        f"{int(es['only_this'])} rows gained, {int(es['only_defaults'])} lost, McNemar p = {_p(es['mcnemar_p'])}), "
        f"median t_converged {fmt(es['t_conv_median'])} s against {fmt(d0['t_conv_median'])} s, p95 of max |tau| "
        f"{fmt(es['tau_p95'])} N m against {fmt(d0['tau_p95'])} N m (no torque term: A_max "
        f"{fmt(read_params(GRID_FILES['risk-aware'])['A_max'])} rad/s^2 against the defaults' 10). "
        f"On {int(o1['shifted_n'])} shifted rows (model error uniform in [-0.3, 0.3)) "
        f"{100 * o1['shifted_success']:.1f} % ([{100 * o1['shifted_ci_lo']:.1f}, {100 * o1['shifted_ci_hi']:.1f}] %) "
        f"against the defaults' {100 * o0['shifted_success']:.1f} % ({int(o1['shifted_only_this'])} gained, "
        f"{int(o1['shifted_only_defaults'])} lost, McNemar p = {_p(o1['shifted_mcnemar_p'])}). Simulation "
        f"optimization bias ({b['objective']} on {int(b['fresh_rows'])} fresh widened rows minus on its "
        f"{int(b['train_rows'])} training rows): {b['bias']:+.3f} ([{b['bias_ci_lo']:+.3f}, {b['bias_ci_hi']:+.3f}])."
    )


def _provenance(f) -> str:
    """A parameter file in words: its path and, from its ``[tuning]`` table, how it was tuned."""
    if f is None:
        return "the robust profile"
    t = read_toml(f).get("tuning", {})
    return (
        f"`{f.relative_to(ROOT)}` ({t.get('method', '?')}, objective {t.get('objective', 'mean')}, "
        f"{t.get('iterations', '?')} iterations, training rows {t.get('training', 'of ' + t.get('sweep', '?'))})"
    )


def _ok(x: bool) -> str:
    return "met" if x else "**not met**"


def _grid_targets(tab: pd.DataFrame, labels: list) -> list[str]:
    """Issue 26's targets in words: (a) for the defaults (``labels[0]``; >= 95 % over [-0.2,
    +0.2], >= 80 % beyond), (b) for each tuned set (no level more than 5 points below the
    defaults, >= 95 % over [-0.2, +0.2], >= 99 % held out); point estimates."""
    grid = tab[tab["level"] != HELD_OUT].reset_index(drop=True)
    inner = grid["model_error"].abs() <= 0.2 + 1e-9
    d_in, d_out = grid[inner & (grid["setting"] == labels[0])], grid[~inner & (grid["setting"] == labels[0])]
    low = d_in.loc[d_in["success"].idxmin()]
    beyond = ", ".join(f"{r.level}: {100 * r.success:.1f} %" for r in d_out.itertuples())
    lines = [
        f"- **{labels[0]}**, target (a) (>= 95 % at every level in [-0.2, +0.2], >= 80 % at -0.3 and +0.3): "
        f"{_ok(low['success'] >= 0.95 and (d_out['success'] >= 0.8).all())}; lowest in [-0.2, +0.2] "
        f"{100 * low['success']:.1f} % at {low['level']}" + (f"; {beyond}" if beyond else "") + "."
    ]
    for label in labels[1:]:
        g, g_in = grid[grid["setting"] == label], grid[inner & (grid["setting"] == label)]
        worst, low = g.loc[g["vs_defaults"].idxmin()], g_in.loc[g_in["success"].idxmin()]
        held = tab[(tab["setting"] == label) & (tab["level"] == HELD_OUT)].iloc[0]
        checks = worst["vs_defaults"] >= -5, low["success"] >= 0.95, held["success"] >= 0.99
        lines.append(
            f"- **{label}**, target (b): {_ok(all(checks))}. No level more than 5 points below the defaults: "
            f"{_ok(checks[0])} (its largest gap {worst['vs_defaults']:+.1f} points, at {worst['level']}: "
            f"{int(worst['only_this'])} rows gained, {int(worst['only_defaults'])} lost, McNemar p = "
            f"{_p(worst['mcnemar_p'])}); >= 95 % in [-0.2, +0.2]: {_ok(checks[1])} (lowest {100 * low['success']:.1f} "
            f"% at {low['level']}); >= 99 % held out: {_ok(checks[2])} ({int(held['converged'])} / {int(held['n'])}, "
            f"{100 * held['success']:.1f} %)."
        )
    return lines


def grid_of(page: str) -> str | None:
    """The model-error-grid section of ``page`` (markers included), None if it has none."""
    if GRID_MARK[0] not in page:
        return None
    return GRID_MARK[0] + page.split(GRID_MARK[0], 1)[1].split(GRID_MARK[1], 1)[0] + GRID_MARK[1]


def write_page(path, text: str):
    """``text`` to the page ``path``, with the model-error-grid section the page had (the grid
    is run by ``--model-error-grid`` alone)."""
    kept = grid_of(path.read_text()) if path.exists() else None
    path.write_text(text if kept is None else splice(text, GRID_MARK, kept, GRID_ANCHOR))


def grid_main(out, quick: bool) -> pd.DataFrame:
    """``--model-error-grid``: the table, figure and page section of :func:`model_error_grid` for
    the parameter files of :data:`GRID_FILES` there are."""
    clock = Timer()
    files = {}
    for label, f in GRID_FILES.items():
        if f is None or f.exists():
            files[label] = f
        else:
            print(f"model-error grid: {label} left out: {f} does not exist")
    params = {label: None if f is None else read_params(f) for label, f in files.items()}
    if quick:
        kw = dict(
            levels=(-0.1, 0.0, 0.1), rows_per_level=4, seeds=(7,), run=dict(dt=0.05, t_final=20.0), held_out_rows=8
        )
    else:
        kw = dict(levels=GRID_LEVELS, rows_per_level=100, seeds=GRID_SEEDS, held_out_rows=1024)
    tab = model_error_grid(params, **kw)
    d_out = out / NAME
    d_out.mkdir(exist_ok=True)
    tab.to_csv(d_out / "model_error_grid.csv", index=False)
    save(grid_figure(tab), d_out / "model_error_grid.png")
    section = "\n".join(grid_section(tab, files, kw["rows_per_level"], kw["seeds"], clock(), quick))
    page = out / f"{NAME}.md"
    page.write_text(
        splice(page.read_text() if page.exists() else "# Tuning the robust profile\n", GRID_MARK, section, GRID_ANCHOR)
    )
    print(section)
    return tab


# --- the page --------------------------------------------------------------------------------


def _p(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else (f"{x:.2g}" if x >= 1e-3 else f"{x:.1e}")


def main(argv=None) -> dict:
    p = parser(__doc__)
    p.add_argument("--figures", action="store_true", help="only redraw the figures from the tables already written")
    p.add_argument(
        "--model-error-grid",
        action="store_true",
        help="only success against the model-error level: its section, in place",
    )
    a = p.parse_args(argv)
    out = out_dir(a)
    if a.model_error_grid:
        return {"grid": grid_main(out, a.quick)}
    d_out = out / NAME
    d_out.mkdir(exist_ok=True)
    s = settings(a.quick)
    if a.figures:  # the figures again from the tables in d_out
        mc_figures(d_out, s)
        if (d_out / "paper_checks.csv").exists():
            save(paper_progress_figure(pd.read_csv(d_out / "paper_checks.csv")), d_out / "paper_progress.png")
        else:
            print(f"paper_progress.png left as it is: {d_out} has no paper_checks.csv (a full run writes it)")
        print(f"wrote the figures of {d_out}/ from its tables")
        return {}

    clock = Timer()
    machine = cpu()
    work = None if a.quick else RESULTS / "analysis" / "tuning"
    if a.out and not a.quick:
        work = out / "_work" / "tuning"

    # 1. Monte Carlo distribution
    mc = s["mc"]
    d, _ = mc_space(s)
    t = Timer()
    res = T.tune(
        d,
        mc["names"],
        methods=mc["methods"],
        settings=T.Settings(**s["mc_settings"]),
        held_out_rows=mc["held_out_rows"],
        tau_max=mc["tau_max"],
        w_tau=mc["w_tau"],
        out=None if work is None else work / "mc",
        progress=not a.quick,
        command=f"pmlum tune sweeps/mc_aap1_robust.toml --tune {' '.join(mc['names'])} --method all "
        f"--tau-max {mc['tau_max']:g} --w-tau {mc['w_tau']:g}",
    )
    t_mc = t()
    tab = res["table"]
    tab.to_csv(d_out / "comparison.csv", index=False)
    space, traces = res["space"], res["traces"]
    pd.concat([T.history_frame(space, tr) for tr in traces]).to_csv(d_out / "history.csv", index=False)
    pd.concat([T.checks_frame(space, tr) for tr in traces]).to_csv(d_out / "checks.csv", index=False)
    t = Timer()
    sens = sensitivity(res, s["slices"], s["grid"], s["slice_rows"])
    t_sens = t()
    sens.to_csv(d_out / "sensitivity.csv", index=False)
    mc_figures(d_out, s)
    first = _first_run(s)
    if first is not None:
        first.reset_index().to_csv(d_out / "comparison_first_run.csv", index=False)
    shipped = None
    if not a.quick:  # the shipped sweep's own rows (seed 0) with the ES result, through the sweep engine
        shipped = run_sweep(load_definition(mc["sweep"], res["values"]["es"]), progress=False)
    es = traces[0]
    info = dict(sweep="sweeps/mc_aap1_robust.toml", name=d.name, profile="robust", method="es", status="complete")
    info.update(iterations=es.iterations, rollouts=es.rollouts, tau_max=es.tau_max)
    (d_out / "mc_aap1_robust.toml").write_text(T.tuned_toml(res["values"]["es"], "robust", info))

    # 2. the paper's cases
    paper_rows, paper_traces, paper_checks = [], {}, []
    t = Timer()
    for preset in s["presets"]:
        pw = None if work is None else work / "paper"
        if pw is not None:
            pw.mkdir(parents=True, exist_ok=True)
        sp, tr, pool = tune_preset(preset, s["paper_run"], s["paper_settings"], pw, not a.quick)
        batch = T.Settings(**s["paper_settings"]).batch
        # every checked point re-scored at the paper's step; the best one (torque bound as in tuning) is kept
        zs = [z for _, _, z in tr.checks]
        base, *checked = verify_preset(preset, s["paper_run"], sp, [None] + zs, batch)
        cost = [float((df["score"] + np.maximum(0, df["max_abs_tau"] / tr.tau_max - 1)).mean()) for df in checked]
        pick = int(np.argmin(cost))
        tuned, values = checked[pick], T.base_values(sp, zs[pick], pool)
        paper_traces[preset] = (sp, tr, tr.checks[pick][0])
        it, f, _ = zip(*tr.checks)
        paper_checks.append(
            pd.DataFrame(dict(preset=preset, iteration=it, objective=f, chosen=np.arange(len(it)) == pick))
        )
        for (_, r0), (_, r1) in zip(base.iterrows(), tuned.iterrows()):
            paper_rows.append(
                dict(
                    preset=preset,
                    case=r0["case"],
                    paper_t1=r0["paper_t1"],
                    defaults_status=r0["status"],
                    defaults_t_converged=r0["t_converged"],
                    tuned_status=r1["status"],
                    tuned_t1=r1["t1"],
                    tuned_t_converged=r1["t_converged"],
                    defaults_max_abs_tau=r0["max_abs_tau"],
                    tuned_max_abs_tau=r1["max_abs_tau"],
                )
            )
        pinfo = dict(preset=preset, cases="A, B, C (C: torque on the active joints)", profile="robust", method="es")
        pinfo.update(status="complete", iterations=tr.iterations, rollouts=tr.rollouts, tuned_dt=s["paper_run"]["dt"])
        pinfo.update(chosen_check=tr.checks[pick][0], verified_dt=s["paper_run"]["verify_dt"])
        (d_out / f"paper_{preset}.toml").write_text(T.tuned_toml(values, "robust", pinfo))
    t_paper = t()
    ptab = pd.DataFrame(paper_rows)
    ptab.to_csv(d_out / "paper_cases.csv", index=False)
    pd.concat(paper_checks).to_csv(d_out / "paper_checks.csv", index=False)
    save(paper_progress_figure(pd.read_csv(d_out / "paper_checks.csv")), d_out / "paper_progress.png")

    lines = _page(a, s, res, tab, sens, ptab, paper_traces, machine, t_mc, t_sens, t_paper, shipped)
    lines += footer(NAME, a.quick, clock())
    write_page(out / f"{NAME}.md", "\n".join(lines))
    print(f"wrote {out / (NAME + '.md')} and {d_out}/ in {clock():.0f} s")
    return dict(result=res, table=tab, sensitivity=sens, paper=ptab, page=out / f"{NAME}.md")


def mc_space(s: dict):
    """The Monte Carlo study's sweep definition and tuned space (no rollout)."""
    d = load_definition(s["mc"]["sweep"])
    d = d.with_run(**s["mc_run"]) if s["mc_run"] else d
    return d, T.make_space(d, s["mc"]["names"])


def mc_figures(d_out, s: dict):
    """``progress.png``, ``comparison.png`` and ``sensitivity.png`` from the tables in
    ``d_out`` (``history.csv``, ``checks.csv``, ``comparison.csv``, ``sensitivity.csv``): no rollout."""
    d, space = mc_space(s)
    history, checks = pd.read_csv(d_out / "history.csv"), pd.read_csv(d_out / "checks.csv")
    title = f"{d.name}: {s['mc_settings']['train_rows']} training rows"
    save(T.plot_progress(space, history, checks, title), d_out / "progress.png")
    save(_comparison_figure(pd.read_csv(d_out / "comparison.csv")), d_out / "comparison.png")
    x_es = T.chosen_checks(checks).set_index("method").loc["es", space.names].to_dict()
    save(_sensitivity_figure(pd.read_csv(d_out / "sensitivity.csv"), space, x_es), d_out / "sensitivity.png")


def paper_progress_figure(pc: pd.DataFrame):
    """The checks of the paper-case tuning (``paper_checks.csv``: per preset its checks, the
    kept one marked ``chosen``), no rollout."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(7, 3.6), layout="constrained")
    for i, (preset, g) in enumerate(pc.groupby("preset", sort=False)):
        ax.plot(g["iteration"], g["objective"], "o-", ms=3, color=f"C{i}", label=preset)
        kept = g[g["chosen"]]
        ax.plot(kept["iteration"], kept["objective"], "*", ms=12, color=f"C{i}", mec="k")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective: mean of the\n3 cases at the tuning step")
    ax.plot([], [], "k*", ms=10, label="kept (best at the paper's step)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("ES on the paper's cases, per preset", fontsize=10)
    return fig


def _page(a, s, res, tab, sens, ptab, paper_traces, machine, t_mc, t_sens, t_paper, shipped=None) -> list[str]:
    by = tab.set_index("setting")
    d0, es = by.loc["defaults"], by.loc["es"]
    space, traces = res["space"], res["traces"]
    st = T.Settings(**s["mc_settings"])
    n_train = len(res["pools"]["train"])
    n_held = int(d0["n"])
    tr_es = traces[0]
    by_success = es["success"] >= 0.985 and es["mcnemar_p"] < 0.01
    by_time = es["t_ratio"] <= 0.7 and es["success"] >= d0["success"] and es["wilcoxon_p"] < 0.01
    target1 = (by_success or by_time) and es["tau_p95"] <= d0["tau_p95"]
    n_paper = int((ptab["tuned_status"] == "converged").sum())
    n_paper0 = int((ptab["defaults_status"] == "converged").sum())
    show = tab.assign(setting=[T.LABELS[x] for x in tab["setting"]])[
        [
            "setting",
            "n",
            "converged",
            "success",
            "ci_lo",
            "ci_hi",
            "t_conv_median",
            "t_conv_p95",
            "tau_p95",
            "only_this",
            "only_defaults",
            "mcnemar_p",
            "both",
            "t_ratio",
            "wilcoxon_p",
            "rollouts",
            "wall_s",
            "statuses",
        ]
    ]
    vals = pd.DataFrame(
        [
            dict(option=k.name, unit=k.unit or "-", interval=f"[{k.lo:.3g}, {k.hi:.3g}]", defaults=k.start)
            for k in space.knobs
        ]
    )
    for tr in traces:
        vals[T.LABELS[tr.method]] = [space.values(tr.best_z)[k] for k in space.names]
    lines = [
        "# Tuning the robust profile",
        "",
        "`pmlum tune SWEEP.toml --tune NAME ...` ([pmlum_jax/tuning.py](../pmlum_jax/tuning.py)) tunes any continuous "
        "controller option of the declarations (`pmlum_jax/params.py`) within an interval inside its declared range, "
        "from the sweep file's `[base]` (here the `robust` profile), on the sweep's own conditions: training, "
        "validation and held-out rows are drawn from the file's axes with the seeds seed + 1, + 2 and + 3. What "
        "is judged is the real hybrid closed loop (`rollout_batch`, the file's dt and horizon). Each row scores "
        "`t_converged / t_final` if it converges and holds, `w_fail + grade` (3 + 0 for timeout, 0.25 "
        "steering_failed, 0.5 not_switched, 1 diverged) if not, plus `w_tau max(0, max_abs_tau / tau_max - 1)` "
        "(tau_max: the user's bound, `--tau-max`; by default the start's p95 of max_abs_tau on the validation rows); "
        "the objective is the mean score. Converging comes first (a failure costs at least three times the "
        "slowest success), then speed.",
        "",
        "**The estimator.** The score jumps across the controller's events (S_a, the switch, cycle starts, the "
        "hold), so the pathwise derivative of a rollout is zero or meaningless. The tuner descends the Gaussian "
        "smoothing F_s(z) = E f(z + s eps) in a normalised space z (a logistic map onto each option's interval, on "
        "log x for positive options), with the antithetic estimate sum_j (f(z + s eps_j) - f(z - s eps_j)) eps_j "
        "/ (2 s P) and Adam (optax). Common random numbers: the 2 P candidates of an iteration run on the same "
        "training rows, all in one `rollout_batch` call of a fixed shape, so a run compiles once. The test suite "
        "checks the estimator against central differences of a smoothed step function known in closed form. "
        "CMA-ES (`cma`, population 2 P on the same rows) and random search (2 P uniform candidates per "
        "iteration, the best by its score kept) run through the same driver at the same budget; every "
        f"{st.check_every} iterations each method's current point is scored on the validation rows, and its "
        "output is its best checked point. The held-out rows are seen only by the final comparison. The "
        "previous tuner (a smooth surrogate of stage 1 and idealised cycles of the literal method, stage-1 "
        "gains only; 26 of 64 held-out conditions against the paper gains' 24, McNemar p = 0.69, at 14 times "
        "the peak torque) is gone: it was not re-run on these rows.",
        "",
        *RISK_SECTION,
        "## Monte Carlo distribution (sweeps/mc_aap1_robust.toml)",
        "",
        f"Tuned: {', '.join(f'`{n}`' for n in space.names)} (P, D shared by both active links). {st.iters} "
        f"iterations, each {st.rows} training rows (from a pool of {n_train}) x {2 * st.pairs} candidates = one "
        f"batch of {st.batch} rollouts of {res['definition'].run.t_final:g} s at dt = {res['definition'].run.dt:g} s; "
        f"s = {st.sigma:g}, Adam step {st.lr:g}; validation {st.check_rows} rows every {st.check_every} iterations; "
        f"held out: {n_held} rows. Torque bound tau_max = {fmt(tr_es.tau_max)} N m with w_tau = "
        f"{fmt(s['mc'].get('w_tau', 1.0))} (`--tau-max {fmt(tr_es.tau_max)} --w-tau {fmt(s['mc'].get('w_tau', 1.0))}`"
        "; 0.97 x the defaults' p95 on the validation rows, 3.88 N m: see the first run below). Tuning wall time "
        f"(compile included), this machine: ES {fmt(by.loc['es', 'wall_s'])} s"
        + "".join(f", {T.LABELS[m]} {fmt(by.loc[m, 'wall_s'])} s" for m in by.index if m not in ("defaults", "es"))
        + f"; the sensitivity map {fmt(t_sens)} s more. CPU: {machine['model']}, "
        f"{machine['cores']} cores, shared with other work while this ran.",
        "",
        f"- **Defaults** (robust profile): {int(d0['converged'])} / {n_held} converge ({100 * d0['success']:.1f} %, "
        f"[{100 * d0['ci_lo']:.1f}, {100 * d0['ci_hi']:.1f}] %), t_converged median {fmt(d0['t_conv_median'])} s, "
        f"p95 {fmt(d0['t_conv_p95'])} s, p95 of max |tau| {fmt(d0['tau_p95'])} N m.",
        f"- **ES**: {int(es['converged'])} / {n_held} ({100 * es['success']:.1f} %, [{100 * es['ci_lo']:.1f}, "
        f"{100 * es['ci_hi']:.1f}] %), McNemar against the defaults: {int(es['only_this'])} rows gained, "
        f"{int(es['only_defaults'])} lost, p = {_p(es['mcnemar_p'])}; t_converged median {fmt(es['t_conv_median'])} s, "
        f"p95 {fmt(es['t_conv_p95'])} s; on the {int(es['both'])} rows both converge the median ratio is "
        f"{fmt(es['t_ratio'])} (Wilcoxon p = {_p(es['wilcoxon_p'])}); p95 of max |tau| {fmt(es['tau_p95'])} N m.",
    ]
    for m in by.index:
        if m in ("defaults", "es"):
            continue
        r = by.loc[m]
        lines.append(
            f"- **{T.LABELS[m]}**: {int(r['converged'])} / {n_held} ({100 * r['success']:.1f} %), McNemar p = "
            f"{_p(r['mcnemar_p'])} ({int(r['only_this'])} gained, {int(r['only_defaults'])} lost); t_converged median "
            f"{fmt(r['t_conv_median'])} s (ratio {fmt(r['t_ratio'])}, Wilcoxon p = {_p(r['wilcoxon_p'])}); p95 max "
            f"|tau| {fmt(r['tau_p95'])} N m."
        )
    others = [m for m in by.index if m not in ("defaults", "es")]
    if shipped is not None:
        ok = shipped["status"].eq("converged")
        lines.append(
            f"- On the shipped sweep's own {len(shipped)} rows (seed 0, where [the Monte Carlo page](monte_carlo.md) "
            f"reports the defaults), `pmlum sweep sweeps/mc_aap1_robust.toml --params docs/tuning/mc_aap1_robust.toml` "
            f"converges {int(ok.sum())} ({100 * ok.mean():.1f} %), median t_converged "
            f"{fmt(shipped.loc[ok, 't_converged'].median())} s."
        )
    first = _first_run(s)
    if first is not None:
        f0, f1 = first.loc["defaults"], first.loc["es"]
        lines += [
            "",
            "A first run (tuned as above but without `A_max`, torque bound the defaults' p95 on the validation "
            "rows, 3.88 N m, w_tau = 1; same rows, seeds and budget) reached held-out success "
            + ", ".join(
                f"{T.LABELS[m]} {100 * first.loc[m, 'success']:.1f} % (median t_converged "
                f"{fmt(first.loc[m, 't_conv_median'])} s, p95 max |tau| {fmt(first.loc[m, 'tau_p95'])} N m)"
                for m in first.index
            )
            + f": ES's torque p95 was {fmt(f1['tau_p95'])} N m against the defaults' {fmt(f0['tau_p95'])}, just over "
            "the torque condition of target 1. The peak torque of most rows is the cap A_max = 10 rad/s^2 of the "
            "cycles times the link's inertia, so this run also tunes A_max, under a bound 3 % below the defaults' "
            "p95 and a ten times larger weight. Its table: "
            "[comparison_first_run.csv](tuning/comparison_first_run.csv).",
        ]
    lines += [
        "",
        "Against the targets: (1) success >= 98.5 % or median t_converged <= 0.7 x the defaults' with success "
        "kept, p95 torque not above the defaults', significant at p < 0.01: "
        f"**{'met' if target1 else 'not met'}** (success {100 * es['success']:.1f} %, McNemar p = "
        f"{_p(es['mcnemar_p'])}; median t_converged ratio {fmt(es['t_ratio'])}, Wilcoxon p = {_p(es['wilcoxon_p'])}; "
        f"torque p95 {fmt(es['tau_p95'])} against {fmt(d0['tau_p95'])} N m). (3) ES against CMA-ES and random "
        "search at the same budget, on the same held-out rows: "
        + "; ".join(_versus(res, by, m) for m in others)
        + f". (4) 100 iterations over {n_train} training rows: ES took {fmt(by.loc['es', 'wall_s'])} s "
        f"({'within' if by.loc['es', 'wall_s'] <= 600 else 'over'} the 10 minutes), with its validation checks.",
        "",
        "![comparison of the methods on the held-out rows](tuning/comparison.png)",
        "",
        md(show, ".4g"),
        "",
        "The parameters each method found (the defaults: the robust profile, case A's gains):",
        "",
        md(vals, ".4g"),
        "",
        "![objective and parameters per iteration](tuning/progress.png)",
        "",
        "The thin lines are each iteration's objective on its training minibatch (ES, CMA-ES: the mean over "
        "the candidates, i.e. the smoothed objective around the mean; random search: its best candidate); "
        "the dots are the validation checks; the lowest one is each method's output, ringed at its iteration "
        "and marked on the parameter panels (the dotted line is the start). The objective axis is logarithmic "
        "when random search's minibatch best runs far above the others.",
        "",
        "### Where the defaults sit: held-out success over 2-D slices",
        "",
        f"Each panel varies two options over their intervals ({s['grid']} x {s['grid']} points) with the others at "
        f"the ES result, on the first {s['slice_rows']} held-out rows per point (so a point's success has a "
        f"Wilson interval of about +-{100 * 1.96 * math.sqrt(0.25 / max(s['slice_rows'], 1)):.0f} % at 50 %; "
        "differences of a few percent are noise, only the full held-out comparison above decides).",
        "",
        "![sensitivity](tuning/sensitivity.png)",
        "",
        _ridge_text(sens),
        ""
        if a.quick
        else "Read from the panels of this run (32 rows per cell): eta1 and eta2 work only together, along a "
        "narrow diagonal (eta2 within about 0.15 of eta1); a step of 0.2 off it loses most rows, which is the ridge "
        "the issue's probe fell off (eta1 0.5 with eta2 0.8: 0 %). With eta1 at the ES result, eta2 >= 0.85 fails "
        "whatever approach_v, and eta2 about 0.75 holds only near approach_v = 0.04 rad/s; approach_v below about "
        "0.03 rad/s loses rows at any A_max, and above about 0.1 rad/s with a small A_max. e1, e2 do not matter "
        "over their whole interval, and the gains only at two corners: D small with P large, D large with P small.",
        "",
        "## The paper's 12 cases",
        "",
        f"Per preset, ES on its three cases (case C's torque on the active joints, where the observer can cancel "
        f"it) over {', '.join(f'`{n}`' for n in PAPER_NAMES)}, at dt = {s['paper_run']['dt']:g} s and the "
        f"paper's horizon {s['paper_run']['t_final']:g} s ({T.Settings(**s['paper_settings']).iters} iterations of "
        f"{T.Settings(**s['paper_settings']).batch} rollouts); the three cases are the target, so there are no "
        f"held-out rows here. A result tuned at the coarser step need not hold at the paper's: so every point "
        f"the run checked (every {T.Settings(**s['paper_settings']).check_every} iterations, the start included) "
        f"is re-run at the paper's step, dt = {s['paper_run']['verify_dt']:g} s, for "
        f"{s['paper_run']['t_final']:g} s, and the one with the lowest objective there is kept (the star in the "
        f"figure; `chosen_check` in its file). The defaults run at the same step. Wall time: tuning "
        + ", ".join(f"{p} {fmt(tr.seconds)} s" for p, (_, tr, _) in paper_traces.items())
        + f" (compile included); the re-runs at the paper's step {fmt(t_paper)} s for all presets (with the "
        "tuning resumed from its checkpoints).",
        "",
        f"**Target 2: {n_paper} of {len(ptab)} converge and hold within {s['paper_run']['t_final']:g} s with the "
        f"tuned parameters ({'met' if n_paper == len(ptab) else 'not met'}); {n_paper0} with the defaults.** "
        f"Tuned t_converged {fmt(ptab['tuned_t_converged'].min())} to {fmt(ptab['tuned_t_converged'].max())} s "
        f"(defaults, where converged: {fmt(ptab['defaults_t_converged'].min())} to "
        f"{fmt(ptab['defaults_t_converged'].max())} s); the paper shows every case at rest by about 50 s, which "
        f"{int((ptab['tuned_t_converged'] <= 50).sum())} of the tuned runs reach.",
        "",
        md(ptab, ".4g"),
        "",
        "The values per preset (the defaults: the robust profile):",
        "",
        md(_paper_values(paper_traces), ".4g"),
        "",
        "![paper-case tuning](tuning/paper_progress.png)",
        "",
        "## Files",
        "",
        "- [tuning/mc_aap1_robust.toml](tuning/mc_aap1_robust.toml): the ES result on the Monte Carlo distribution "
        "(`pmlum sweep sweeps/mc_aap1_robust.toml --params docs/tuning/mc_aap1_robust.toml`).",
        "- "
        + ", ".join(f"[tuning/paper_{p}.toml](tuning/paper_{p}.toml)" for p in ptab["preset"].unique())
        + ": per preset, for `pmlum simulate --preset P --case C --dist-joints active --params FILE`.",
        "- [comparison.csv](tuning/comparison.csv), [history.csv](tuning/history.csv), "
        "[checks.csv](tuning/checks.csv), [sensitivity.csv](tuning/sensitivity.csv), "
        "[paper_cases.csv](tuning/paper_cases.csv), [paper_checks.csv](tuning/paper_checks.csv) (every figure is "
        "drawn from these tables: `python -m analysis.tuning --figures` redraws them without a rollout).",
        "",
        f"Machine: {machine_line(machine)}. Monte Carlo study wall time {fmt(t_mc)} s (with resumed "
        "checkpoints this is the comparison only).",
    ]
    return lines


def _first_run(s):
    """The comparison table of the first Monte Carlo run, where it was kept (full runs only)."""
    path = RESULTS / "analysis" / "tuning" / "mc_first" / "comparison.csv"
    if s["mc"].get("out") is None or not path.exists():
        return None
    return pd.read_csv(path).set_index("setting")


def _paper_values(paper_traces) -> pd.DataFrame:
    rows = []
    for preset, (sp, tr, chosen) in paper_traces.items():
        z = [z for it, _, z in tr.checks if it == chosen][0]
        rows.append(dict(preset=preset, chosen_check=chosen, **sp.values(z)))
    sp = next(iter(paper_traces.values()))[0]
    rows.append(dict(preset="defaults", **sp.values(sp.z0)))
    return pd.DataFrame(rows)


def _versus(res, by, m: str) -> str:
    """ES against method ``m``: success (paired, McNemar) and median t_converged, in words."""
    es, o = by.loc["es"], by.loc[m]
    pair = T.summary(res["metrics"]["es"], res["metrics"][m])
    succ = "matches" if es["success"] >= o["success"] else "**does not match**"
    fast = "matches" if es["t_conv_median"] <= o["t_conv_median"] else "**does not match**"
    return (
        f"ES {succ} {T.LABELS[m]} on success ({100 * es['success']:.1f} % against {100 * o['success']:.1f} %; "
        f"rows only ES / only {T.LABELS[m]} converges: {pair['only_this']} / {pair['only_defaults']}, McNemar p = "
        f"{_p(pair['mcnemar_p'])}) and {fast} it on median t_converged ({fmt(es['t_conv_median'])} s against "
        f"{fmt(o['t_conv_median'])} s)"
    )


def _ridge_text(sens: pd.DataFrame) -> str:
    parts = []
    for name, s in sens.groupby("slice", sort=False):
        good = (s["success"] >= s["success"].max() - 0.05).mean()
        parts.append(
            f"{name}: success {100 * s['success'].min():.0f}-{100 * s['success'].max():.0f} % over the panel, "
            f"{int(round(good * len(s)))} of its {len(s)} points within 5 points of the best"
        )
    return "Over each slice: " + "; ".join(parts) + "."


if __name__ == "__main__":
    main()
