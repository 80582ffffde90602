"""Where the iterative steering works: region-of-attraction maps and the one-cycle map.

Everything runs through the sweep engine (:func:`pmlum_jax.sweep.run_sweep`), so a map is one
compiled, vmapped rollout per chunk, resumable from an ``out`` folder, with a progress bar.

* :func:`roa_map`: a grid over the PL angle ``q2^0`` (all of (-pi, pi]) and velocity ``v0`` at
  the switch, the active links at their targets and at rest (the ideal PVP start of stage 2).
  Only the cells inside S_b (eqs. 45a-d) can start steering, so only those are simulated by
  default; the others are kept as ``status = "not_admissible"``.
* :func:`initial_angle_map`: the same outcome over two initial joint angles of the full
  two-stage run (stage 1, the switch S_1 = S_a and S_b, then stage 2).
* :func:`one_cycle_map`: exactly one steering cycle from ideal PVP starts; the measured
  position and velocity ratios against eta1 and eta2 (eqs. 27, 36, 41, 43).

Plot functions take the frames and never run a simulation. ``pmlum roa`` is the CLI.
"""

from __future__ import annotations

from types import SimpleNamespace

import contourpy
import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import ListedColormap, SymLogNorm  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from . import controllers as C  # noqa: E402
from .cases import PAPER, paper_case  # noqa: E402
from .model import preset as _preset  # noqa: E402
from .model import pvp_params  # noqa: E402
from .plots import fit_text, wrap_angle
from .sweep import run_sweep  # noqa: E402

NOT_ADMISSIBLE = "not_admissible"
OUTCOMES = ("converged", "failed", "still_steering", NOT_ADMISSIBLE)
MIN_STEPS_PER_CYCLE = 20  # a first cycle shorter than this many steps is flagged unresolved
# cycle budget of "converged": steering runs on to the stop rule (stop_q = stop_v = 1e-6,
# docs/method.md §7.1), about 22 cycles at eta = 0.5 and 40 at 0.7 on AAP1's S_b strip
N_CYCLES_MAX = 60


# ----------------------------------------------------------------------------- grids


def pl_angle_grid(n: int) -> np.ndarray:
    """``n`` equally spaced PL angles covering (-pi, pi] (-pi itself left out), shape (n,)."""
    return np.linspace(-np.pi, np.pi, int(n) + 1)[1:]


def velocity_grid(n: int, vmax: float) -> np.ndarray:
    """``n`` PL velocities from ``-vmax`` to ``vmax`` [rad/s], shape (n,)."""
    return np.linspace(-float(vmax), float(vmax), int(n))


def target_angles(preset: str, q_d=None, q2d=None) -> np.ndarray:
    """Target angles ``q_d`` of a paper preset (AAAP2: IK), or ``q_d``; ``q2d`` replaces the PL's."""
    q = np.asarray(paper_case(preset, "A")["q_d"] if q_d is None else q_d, dtype=float).copy()
    if q2d is not None:
        q[-1] = float(q2d)
    return q


_s_b = jax.jit(C.s_b)


def s_b_mask(q20, v0, q2d) -> np.ndarray:
    """Analytic S_b (eqs. 45a-d, :func:`pmlum_jax.controllers.s_b`) as a NumPy bool array."""
    return np.asarray(_s_b(np.asarray(q20, float), np.asarray(v0, float), float(q2d)))


def _etas(etas) -> list[tuple[float, float]]:
    out = [(float(a), float(b)) for a, b in etas]
    if not out:
        raise ValueError("'etas' must hold at least one (eta1, eta2) pair")
    return out


def _step(grid) -> float:
    """The spacing of a grid (its smallest), NaN for a single value: a map cell's width."""
    g = np.unique(np.asarray(grid, float))
    return float(np.diff(g).min()) if len(g) > 1 else np.nan


def _grid_cells(x, y, etas, xname, yname) -> pd.DataFrame:
    """Cartesian cells (eta pair outermost, then x, then y), one row each; ``step_<name>``
    holds each grid's spacing, so a map of a few of its cells keeps their width."""
    etas = _etas(etas)
    e, X, Y = np.meshgrid(np.arange(len(etas)), np.asarray(x, float), np.asarray(y, float), indexing="ij")
    e = e.ravel()
    return pd.DataFrame(
        {
            "eta1": np.array([p[0] for p in etas])[e],
            "eta2": np.array([p[1] for p in etas])[e],
            xname: X.ravel(),
            yname: Y.ravel(),
            f"step_{xname}": _step(x),
            f"step_{yname}": _step(y),
        }
    )


# ----------------------------------------------------------------------------- runs


def _run_cells(
    name, preset, q_d, cells: pd.DataFrame, axes: dict, base: dict, dt, t_final, out, progress, chunk_size, case="A"
) -> pd.DataFrame:
    """Run ``cells`` (one trajectory each) as one zipped sweep of paper ``case``; returns its rows.

    ``axes`` maps a column of ``cells`` to a sweep axis name (``q0_3``, ``eta1``, ...); all
    advance together (one ``zip`` group), so exactly the given cells are simulated.
    """
    n = len(cells)
    d = {
        "name": name,
        "preset": preset,
        "case": case,
        "base": {"q_d": [float(x) for x in q_d], **base},
        "run": {"dt": float(dt), "t_final": float(t_final), "chunk_size": int(max(2, min(int(chunk_size), n)))},
        "axes": {ax: {"values": [float(v) for v in cells[col]], "zip": "cell"} for col, ax in axes.items()},
    }
    return run_sweep(d, out=out, progress=progress)


def _outcome_columns(df: pd.DataFrame, n_links: int, n_cycles_max: int, dt: float) -> pd.DataFrame:
    """Derived per-cell columns shared by the ROA maps (NaN where not simulated).

    The criterion: ``converged`` = status converged (the whole state inside the tolerance
    box from ``t_converged``, the start of its final stay, to the horizon) and the run started
    at most ``n_cycles_max`` steering cycles. ``held`` is status converged alone (kept as a
    column; it differs from ``converged`` only by the cycle budget), ``reached`` = the box was
    entered at some step (``t_first_entry`` finite; it may have been left again).
    ``outcome``: converged, failed (admissible but not converged, no longer steering, or held
    with more cycles than the budget), still_steering (status timeout: undecided at the
    horizon) or not_admissible.
    """
    df["final_pl_error"] = df[f"final_q_error_{n_links}"]
    df["reached"] = np.isfinite(df["t_first_entry"].to_numpy(float))
    df["held"] = df["status"].eq("converged")  # in the box from t_converged to t_final
    df["converged"] = df["held"] & (df["n_cycles"].fillna(np.inf) <= n_cycles_max)
    df["steps_per_cycle"] = df["T_first"] / dt
    df["resolved"] = df["steps_per_cycle"] >= MIN_STEPS_PER_CYCLE
    df["outcome"] = np.select(
        [~df["admissible"], df["converged"], df["status"].eq("timeout")],
        [NOT_ADMISSIBLE, "converged", "still_steering"],
        "failed",
    )
    return df


def roa_map(
    preset="AAP1",
    q_grid=None,
    v_grid=None,
    etas=((0.5, 0.5),),
    n_cycles_max=N_CYCLES_MAX,
    dt=0.005,
    t_final=400.0,
    out=None,
    *,
    q_d=None,
    q2d=None,
    cells="admissible",
    progress=True,
    chunk_size=1024,
    **options,
) -> pd.DataFrame:
    """Outcome of stage 2 from the ideal PVP start over a (q2^0, v0) grid, per (eta1, eta2).

    **Arguments:** ``q_grid`` PL angles [rad] (default :func:`pl_angle_grid` (361)),
    ``v_grid`` PL velocities [rad/s] (default 41 in [-0.2, 0.2]); ``etas`` (eta1, eta2) pairs
    (eqs. 41, 43); ``n_cycles_max`` the cycle budget of the criterion; ``dt``, ``t_final``
    [s]; ``out`` a sweep folder (resumable); ``q_d`` / ``q2d`` override the targets;
    ``cells`` ``"admissible"`` (simulate the S_b cells only) or ``"all"``; ``options`` any
    sweep base keys (``sb_margin``, ``A_max``, ``link_m_feedback``, ``period_correction``,
    ``tol_q``, ``tol_v``, ...).

    **Returns** one row per (eta pair, q20, v0): ``admissible`` (analytic S_b, eq. 45, margin
    0: the test the rollout applies at t = 0), ``simulated``, the sweep metrics (``status``
    ``not_admissible`` where not simulated), ``final_pl_error`` (final_q_error of the PL),
    ``converged`` (**the criterion**: status converged, i.e. all joints within ``tol_q``,
    ``tol_v`` from ``t_converged`` to ``t_final``, with at most ``n_cycles_max`` cycles started
    in all), ``held`` (status converged, without the cycle budget), ``reached`` (the box
    entered at some step, ``t_first_entry`` finite), ``outcome`` (converged / failed /
    still_steering at the horizon / not_admissible), ``steps_per_cycle`` and
    ``resolved`` (first period >= 20 steps), ``step_q20``, ``step_v0`` (the grids' spacings),
    ``n_cycles_pred`` (cycles the nilpotent model needs: error and velocity shrink by eta1,
    eta2 per cycle), ``rel_pos`` (0 at the quadrant edge +-pi/2 the PL enters from, 1 at q2d).
    """
    if cells not in ("admissible", "all"):
        raise ValueError(f"'cells' must be 'admissible' or 'all', got {cells!r}")
    q_d = target_angles(preset, q_d, q2d)
    n = len(q_d)
    q_grid = pl_angle_grid(361) if q_grid is None else np.asarray(q_grid, float)
    v_grid = velocity_grid(41, 0.2) if v_grid is None else np.asarray(v_grid, float)
    df = _grid_cells(q_grid, v_grid, etas, "q20", "v0")
    q2d_w = float(wrap_angle(q_d[-1]))
    df["q2d"] = q2d_w
    df["admissible"] = s_b_mask(df["q20"], df["v0"], q2d_w)
    df["simulated"] = df["admissible"] if cells == "admissible" else True
    edge = np.pi / 2 if q2d_w >= 0 else -np.pi / 2
    df["rel_pos"] = np.where(df["admissible"], (wrap_angle(df["q20"].to_numpy()) - edge) / (q2d_w - edge), np.nan)
    tol_q, tol_v = float(options.get("tol_q", 1e-3)), float(options.get("tol_v", 1e-3))
    with np.errstate(divide="ignore", invalid="ignore"):
        kq = np.log(tol_q / np.abs(wrap_angle(q2d_w - df["q20"].to_numpy()))) / np.log(df["eta1"].to_numpy())
        kv = np.log(tol_v / np.abs(df["v0"].to_numpy())) / np.log(df["eta2"].to_numpy())
    df["n_cycles_pred"] = np.where(df["admissible"], np.maximum(1, np.ceil(np.fmax(kq, kv))), np.nan)
    sel = df.index[df["simulated"]]
    df["status"] = NOT_ADMISSIBLE
    if len(sel):
        base = {"q0": [float(x) for x in q_d], "steer_start": True, **options}
        sim = _run_cells(
            f"roa_{preset}",
            preset,
            q_d,
            df.loc[sel],
            {"q20": f"q0_{n}", "v0": f"qd0_{n}", "eta1": "eta1", "eta2": "eta2"},
            base,
            dt,
            t_final,
            out,
            progress,
            chunk_size,
        )
        keep = [c for c in sim.columns if c not in ("row", "seed", f"q0_{n}", f"qd0_{n}", "eta1", "eta2")]
        for c in keep:
            if c not in df:
                df[c] = np.nan if c != "status" else NOT_ADMISSIBLE
            df.loc[sel, c] = sim[c].to_numpy()
    else:
        for c in (
            "t1",
            "t_switch",
            "n_cycles",
            "t_first_entry",
            "t_converged",
            f"final_q_error_{n}",
            "A_first",
            "T_first",
        ):
            df[c] = np.nan
    df = _outcome_columns(df, n, n_cycles_max, dt)
    df["preset"], df["dt"], df["t_final"], df["n_cycles_max"] = str(preset).upper(), dt, t_final, n_cycles_max
    return df


def initial_angle_map(
    preset="AAP1",
    angles=(2, 3),
    grid_a=None,
    grid_b=None,
    etas=((0.5, 0.5),),
    n_cycles_max=N_CYCLES_MAX,
    dt=0.005,
    t_final=150.0,
    out=None,
    *,
    case="A",
    progress=True,
    chunk_size=1024,
    **options,
) -> pd.DataFrame:
    """Outcome of the full two-stage run over two initial joint angles ``q0_i``, ``q0_j``.

    The other initial angles, the velocities, gains and disturbance are the paper case's
    (``case``; docs/method.md §5); ``angles`` are 1-based joints; grids default to 41 angles over
    (-pi, pi]. Stage 1 runs first and the switch needs S_1 = S_a and S_b (eq. 45), so there
    is no analytic admissible mask: ``admissible`` is "switched to stage 2" (``t_switch``
    finite). Other columns as in :func:`roa_map`.
    """
    i, j = (int(a) for a in angles)
    c = paper_case(preset, case)
    n = len(c["q0"])
    if not (1 <= i <= n and 1 <= j <= n and i != j):
        raise ValueError(f"'angles' must be two different joints in 1..{n}, got {list(angles)}")
    grid_a = pl_angle_grid(41) if grid_a is None else np.asarray(grid_a, float)
    grid_b = pl_angle_grid(41) if grid_b is None else np.asarray(grid_b, float)
    ca, cb = f"q0_{i}", f"q0_{j}"
    df = _grid_cells(grid_a, grid_b, etas, ca, cb)
    base = {"q0": [float(x) for x in c["q0"]], "qd0": [float(x) for x in c["qd0"]], "steer_start": False, **options}
    sim = _run_cells(
        f"roa_angles_{preset}",
        preset,
        c["q_d"],
        df,
        {ca: ca, cb: cb, "eta1": "eta1", "eta2": "eta2"},
        base,
        dt,
        t_final,
        out,
        progress,
        chunk_size,
        case,
    )
    for col in sim.columns:
        if col not in df and col not in ("row", "seed"):
            df[col] = sim[col].to_numpy()
    df["q2d"] = float(wrap_angle(c["q_d"][-1]))
    df["admissible"] = np.isfinite(df["t_switch"].to_numpy(float))
    df["simulated"] = True
    df = _outcome_columns(df, n, n_cycles_max, dt)
    df["preset"], df["case"], df["dt"], df["t_final"] = str(preset).upper(), case, dt, t_final
    df["n_cycles_max"] = n_cycles_max
    return df


def one_cycle_map(
    preset="AAP1",
    q_grid=None,
    v_grid=None,
    etas=((0.5, 0.5),),
    period_correction=False,
    dt=0.005,
    out=None,
    *,
    q_d=None,
    q2d=None,
    progress=True,
    chunk_size=1024,
    **options,
) -> pd.DataFrame:
    """One steering cycle from each admissible ideal PVP start: measured vs predicted ratios.

    ``period_correction`` a bool or a sequence of bools (e.g. ``(False, True)`` for the
    before/after comparison). Only S_b cells are run; the horizon is just over the largest
    period (eq. 41). The first cycle's end state ``(q2^1, v1)`` is the rollout's
    ``q_pl_cycle1``, ``v_pl_cycle1``.

    **Returns** one row per (correction, eta pair, admissible cell): ``ratio_q`` =
    ``(q2d - q2^1)/(q2d - q2^0)`` against ``eta1``, ``ratio_v`` = ``v1/v0`` against ``eta2``;
    ``eta1_pred`` is eta1 for the period actually run (T is rounded to whole steps, so
    ``1 - (1 - eta1) T_first / T``, T from eq. 41 unrounded) and ``eta2_pred`` is ``1 + Delta v
    / v0`` with ``Delta v`` from eq. 36 at ``A_first``, ``T_first`` (= eta2 unless A is
    capped); ``misfit_q = ratio_q - eta1_pred``, ``misfit_v = ratio_v - eta2_pred``;
    ``dq_ratio`` = measured ``Delta q / (v0 T)`` (eq. 27 predicts 1), ``dv_ratio`` = measured
    ``Delta v`` over eq. 36 (predicts 1).
    """
    q_d = target_angles(preset, q_d, q2d)
    n = len(q_d)
    q2d_w = float(wrap_angle(q_d[-1]))
    q_grid = pl_angle_grid(361) if q_grid is None else np.asarray(q_grid, float)
    v_grid = velocity_grid(41, 0.2) if v_grid is None else np.asarray(v_grid, float)
    corr = [bool(period_correction)] if np.ndim(period_correction) == 0 else [bool(c) for c in period_correction]
    cells = _grid_cells(q_grid, v_grid, etas, "q20", "v0")
    cells = cells[s_b_mask(cells["q20"], cells["v0"], q2d_w)]
    df = pd.concat([cells.assign(period_correction=float(c)) for c in corr], ignore_index=True)
    if df.empty:
        raise ValueError("no grid cell lies in S_b (eq. 45): nothing to steer")
    cp = SimpleNamespace(
        eta1=df["eta1"].to_numpy(), eta2=df["eta2"].to_numpy(), period_correction=df["period_correction"].to_numpy()
    )
    df["T_eq41"] = np.asarray(C.steering_period(cp, df["q20"].to_numpy(), df["v0"].to_numpy(), q2d_w))
    t_final = (np.ceil(float(df["T_eq41"].max()) / dt) + 4) * dt  # rounded T <= T + dt, whole steps
    base = {"q0": [float(x) for x in q_d], "steer_start": True, **options}
    sim = _run_cells(
        f"one_cycle_{preset}",
        preset,
        q_d,
        df,
        {"q20": f"q0_{n}", "v0": f"qd0_{n}", "eta1": "eta1", "eta2": "eta2", "period_correction": "period_correction"},
        base,
        dt,
        t_final,
        out,
        progress,
        chunk_size,
    )
    for col in ("t_switch", "A_first", "T_first", "q_pl_cycle1", "v_pl_cycle1", "status"):
        df[col] = sim[col].to_numpy()
    q20, v0 = df["q20"].to_numpy(), df["v0"].to_numpy()
    q1, v1 = df["q_pl_cycle1"].to_numpy(), df["v_pl_cycle1"].to_numpy()
    A, T = df["A_first"].to_numpy(), df["T_first"].to_numpy()
    N = float(pvp_params(_preset(preset)).N)
    dv_pred = A**2 * T**3 * N**2 * np.sin(2 * q20) / (64 * np.pi**2)  # eq. 36
    df["ratio_q"] = np.asarray(wrap_angle(q2d_w - q1) / wrap_angle(q2d_w - q20))
    df["ratio_v"] = v1 / v0
    df["eta1_pred"] = 1 - (1 - df["eta1"]) * T / df["T_eq41"]
    df["eta2_pred"] = 1 + dv_pred / v0
    df["misfit_q"] = df["ratio_q"] - df["eta1_pred"]
    df["misfit_v"] = df["ratio_v"] - df["eta2_pred"]
    df["dq_ratio"] = np.asarray(wrap_angle(q1 - q20)) / (v0 * T)  # eq. 27
    df["dv_ratio"] = (v1 - v0) / dv_pred  # eq. 36
    df["steps_per_cycle"] = T / dt
    df["resolved"] = df["steps_per_cycle"] >= MIN_STEPS_PER_CYCLE
    df["q2d"], df["preset"], df["dt"] = q2d_w, str(preset).upper(), dt
    return df


# ----------------------------------------------------------------------------- tables


def _eta_label(e1, e2) -> str:
    return f"eta = ({e1:g}, {e2:g})"


def summarize_roa(df: pd.DataFrame) -> pd.DataFrame:
    """Per (eta1, eta2): cells, admissible fraction, the outcome fractions of the admissible
    cells (converged, failed, still steering at the horizon), reached (entered the box at some
    step, perhaps only passing through), held_over_budget (held to the horizon with more
    cycles than the budget: counted as failed), median cycles of the converged cells and the
    unresolved cells (T < 20 dt).

    A group without admissible cells (a grid too coarse to hit S_b) has ``admissible = 0``
    and NaN (undefined, not zero) fractions and median; ``pmlum roa`` warns about it."""
    rows = []
    for (e1, e2), g in df.groupby(["eta1", "eta2"], sort=False):
        adm = g[g["admissible"]]
        k = len(adm)

        def frac(mask, k=k):
            return mask.sum() / k if k else np.nan

        rows.append(
            {
                "eta1": e1,
                "eta2": e2,
                "cells": len(g),
                "admissible": k,
                "admissible_frac": k / len(g),
                "converged_frac": frac(adm["outcome"].eq("converged")),
                "failed_frac": frac(adm["outcome"].eq("failed")),
                "still_steering_frac": frac(adm["outcome"].eq("still_steering")),
                "reached_frac": frac(adm["reached"]),
                "held_over_budget": int((adm["held"] & ~adm["converged"]).sum()),
                "median_cycles": adm.loc[adm["converged"], "n_cycles"].median(),
                "unresolved": int((~adm["resolved"]).sum()),
            }
        )
    return pd.DataFrame(rows)


def failure_table(df: pd.DataFrame, pos_bins=(0, 0.2, 0.4, 0.6, 0.8, 1.0), n_v_bins=4) -> pd.DataFrame:
    """Converged fraction of the admissible cells by position (``rel_pos``: 0 at the +-pi/2
    edge, 1 at q2d) and ``|v0|`` bins, per eta pair: where in S_b the steering fails."""
    adm = df[df["admissible"]].copy()
    if adm.empty:
        return pd.DataFrame()
    v_edges = np.linspace(0, adm["v0"].abs().max(), n_v_bins + 1)
    for col, x, e in (
        ("position (edge -> q2d)", adm["rel_pos"], np.asarray(pos_bins, float)),
        ("|v0| [rad/s]", adm["v0"].abs(), v_edges),
    ):
        labels = [f"{lo:.3g}-{hi:.3g}" for lo, hi in zip(e[:-1], e[1:])]
        adm[col] = pd.cut(x, e, labels=labels, include_lowest=True)
    t = adm.groupby(["eta1", "eta2", "position (edge -> q2d)", "|v0| [rad/s]"], observed=True)["converged"].mean()
    t = t.unstack("|v0| [rad/s]").reset_index()
    t.columns = [str(c) for c in t.columns]
    return t


def summarize_one_cycle(df: pd.DataFrame, resolved_only=True) -> pd.DataFrame:
    """Per (eta1, eta2, period_correction): medians of the measured ratios, median and max
    |misfit|, and the eq. 27 / eq. 36 ratios; over the cells whose first cycle has at least
    20 steps (``resolved_only``)."""
    d = df[df["resolved"]] if resolved_only else df
    g = d.groupby(["eta1", "eta2", "period_correction"], sort=False)
    out = g.agg(
        cells=("misfit_q", "size"),
        ratio_q_median=("ratio_q", "median"),
        misfit_q_median_abs=("misfit_q", lambda x: x.abs().median()),
        misfit_q_max_abs=("misfit_q", lambda x: x.abs().max()),
        ratio_v_median=("ratio_v", "median"),
        misfit_v_median_abs=("misfit_v", lambda x: x.abs().median()),
        misfit_v_max_abs=("misfit_v", lambda x: x.abs().max()),
        dq_ratio_median=("dq_ratio", "median"),
        dv_ratio_median=("dv_ratio", "median"),
    )
    return out.reset_index()


# ----------------------------------------------------------------------------- figures

# "failed" is a clear red, far from both ends of viridis (dark purple, yellow) used for the cycles
GREY, FAILED, STEERING = "#cfcfcf", "#e31a1c", "#f28e2b"
STATUS_COLORS = {
    "converged": "#2ca02c",
    "timeout": STEERING,
    "steering_failed": FAILED,
    "diverged": "#6a3d9a",
    "not_switched": GREY,
}
# the categories of value="status": the outcome of the criterion (as in the titles); converged
# = in the tolerance box from t_converged to the horizon within the cycle budget
OUTCOME_COLORS = {
    "converged": "#1b7837",
    "failed": FAILED,
    "still steering at the horizon": STEERING,
    "diverged": "#6a3d9a",
}


def outcome_category(g: pd.DataFrame) -> pd.Series:
    """The ``value="status"`` category of each cell (a key of :data:`OUTCOME_COLORS`, or NaN
    for a cell that is not admissible / never switched)."""
    cat = np.select(
        [
            ~g["admissible"].astype(bool),
            g["converged"].astype(bool),
            g["status"].eq("diverged"),
            g["outcome"].eq("still_steering"),
        ],
        ["", "converged", "diverged", "still steering at the horizon"],
        "failed",
    )
    return pd.Series(np.where(cat == "", None, cat), index=g.index, dtype=object)


def _edges(g: pd.DataFrame, x: str) -> np.ndarray:
    """Cell edges along column ``x`` of ``g``: midway between its values; a single value
    gets the grid's width (``step_<x>``, where the frame holds it)."""
    v = np.unique(np.asarray(g[x], float))
    if len(v) == 1:
        h = float(g[f"step_{x}"].iloc[0]) if f"step_{x}" in g else np.nan
        h = h if np.isfinite(h) else 1.0
        return np.array([v[0] - h / 2, v[0] + h / 2])
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


def _full_circle(e) -> bool:
    """Cell edges ``e`` of an angle axis cover the whole circle."""
    return len(e) > 2 and bool(np.isclose(e[-1] - e[0], 2 * np.pi))


def _around_the_circle(e, Z, axis):
    """Edges and values of an angle axis whose cells cover the whole circle, one of them
    across +-pi: that cell is drawn again on the other side, so [-pi, pi] is covered."""
    if _full_circle(e) and e[-1] > np.pi:
        return np.concatenate([[e[-2] - 2 * np.pi], e]), np.concatenate([np.take(Z, [-1], axis), Z], axis)
    if _full_circle(e) and e[0] < -np.pi:
        return np.concatenate([e, [e[1] + 2 * np.pi]]), np.concatenate([Z, np.take(Z, [0], axis)], axis)
    return e, Z


def _angle_limits(e):
    """Axis limits of an angle axis with cell edges ``e``: [-pi, pi] for the whole circle,
    else the cells' extent within it."""
    return (-np.pi, np.pi) if _full_circle(e) else (max(float(e[0]), -np.pi), min(float(e[-1]), np.pi))


def _pivot(g: pd.DataFrame, x: str, y: str, values) -> np.ndarray:
    """``values`` (aligned with ``g``) on the (y, x) grid of ``g``, NaN where absent or NaN."""
    xs, ys = np.unique(g[x]), np.unique(g[y])
    Z = np.full((len(ys), len(xs)), np.nan)
    Z[np.searchsorted(ys, g[y]), np.searchsorted(xs, g[x])] = np.asarray(values, float)
    return Z


def _mesh(ax, g, x, y, values, angles=(), **kw):
    """The cells of ``g`` coloured by ``values``; the columns in ``angles`` are angle axes
    (:func:`_around_the_circle`)."""
    xe, ye, Z = _edges(g, x), _edges(g, y), _pivot(g, x, y, values)
    if x in angles:
        xe, Z = _around_the_circle(xe, Z, 1)
    if y in angles:
        ye, Z = _around_the_circle(ye, Z, 0)
    return ax.pcolormesh(xe, ye, np.ma.masked_invalid(Z), shading="flat", **kw)


def _solid(ax, g, x, y, mask, color, angles=()):
    return _mesh(ax, g, x, y, np.where(mask, 1.0, np.nan), angles, cmap=ListedColormap([color]), vmin=0, vmax=2)


def _s_b_region(xe, ye, q2d):
    """S_b (eq. 45) over the box of edges ``xe`` x ``ye`` as a sampled mask ``(Q, V, M)`` and
    as a closed Path (data coordinates) to draw it or clip to it. The samples straddle its
    possible sides (q2d, the quadrant edges, v0 = 0) by 1e-9, so the boundary is exact there."""
    from matplotlib.path import Path

    sides = np.array([q2d, -np.pi, -np.pi / 2, 0.0, np.pi / 2, np.pi])
    q = np.union1d(np.linspace(xe[0], xe[-1], 400), (sides[:, None] + [-1e-9, 1e-9]).ravel())
    v = np.union1d(np.linspace(ye[0], ye[-1], 100), [-1e-9, 1e-9])
    q, v = q[(q >= xe[0]) & (q <= xe[-1])], v[(v >= ye[0]) & (v <= ye[-1])]
    Q, V = np.meshgrid(q, v)
    M = s_b_mask(Q, V, q2d).astype(float)
    points, codes = contourpy.contour_generator(Q, V, M, fill_type="OuterCode").filled(0.5, 1.5)
    path = Path(np.concatenate(points), np.concatenate(codes)) if points else None
    return (Q, V, M), path


def _zoom_box(g, x, y):
    """Bounding box of the admissible cells, one cell and 5 % wider on every side."""
    xe, ye = _edges(g, x), _edges(g, y)
    Z = _pivot(g, x, y, g["admissible"].astype(float))
    rows, cols = np.nonzero(Z > 0)
    if not len(rows):
        return (xe[0], xe[-1]), (ye[0], ye[-1])
    c0, c1 = max(cols.min() - 1, 0), min(cols.max() + 2, len(xe) - 1)
    r0, r1 = max(rows.min() - 1, 0), min(rows.max() + 2, len(ye) - 1)
    px, py = 0.05 * (xe[c1] - xe[c0]), 0.05 * (ye[r1] - ye[r0])
    return (xe[c0] - px, xe[c1] + px), (ye[r0] - py, ye[r1] + py)


_DOT = dict(ls="", marker="o", ms=2.4, mfc="k", mec="w", mew=0.4)  # visible on every map colour


def _unresolved_dots(ax, g, x, y, handles=None):
    """Mark the admissible cells whose first cycle has fewer than 20 steps (outcome not resolved)."""
    bad = g["admissible"].astype(bool) & ~g["resolved"].fillna(True).astype(bool)
    if bad.any():
        ax.plot(g.loc[bad, x], g.loc[bad, y], **_DOT)
        if handles is not None:
            label = f"T < {MIN_STEPS_PER_CYCLE} dt: unresolved ({int(bad.sum())})"
            handles.append(plt.Line2D([], [], **_DOT, label=label))
    return int(bad.sum())


def _share(x) -> str:
    """A fraction in % with one decimal; 'n/a' (never 'nan%') when undefined."""
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f} %"


def _limits(values):
    """The colour scale of ``values``: their range, one unit either side of a single value
    (whose scale would otherwise be drawn over an arbitrary span); (None, None) when none is finite."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not len(v):
        return None, None
    lo, hi = float(v.min()), float(v.max())
    return (lo - 0.5, hi + 0.5) if lo == hi else (lo, hi)


def _coloured(g, value):
    """The values a ``value`` map colours its cells by (NaN: a cell drawn otherwise)."""
    if value == "cycles":
        return np.where(g["converged"], g["n_cycles"], np.nan)
    err = np.log10(np.maximum(g["final_pl_error"].to_numpy(float), 1e-12))
    return np.where(g["admissible"].to_numpy(bool), err, np.nan)


def _draw_cells(ax, g, x, y, value, pl, q2d, lims):
    """The cells of one panel (or of its inset), colour by ``value``; the mesh with a colour
    scale (or None) and the legend handles of what was drawn."""
    ax.set_facecolor(GREY)
    angles = () if pl else (x, y)  # the initial-angle maps: both axes are angles
    handles, im = [], None
    if value == "cycles":
        im = _mesh(ax, g, x, y, _coloured(g, value), angles, cmap="viridis", vmin=lims[0], vmax=lims[1])
        meshes = [
            im,
            _solid(ax, g, x, y, g["outcome"].eq("failed"), FAILED, angles),
            _solid(ax, g, x, y, g["outcome"].eq("still_steering"), STEERING, angles),
        ]
        handles += [
            Patch(color=FAILED, label="failed"),
            Patch(color=STEERING, label=f"still steering at {g['t_final'].iloc[0]:g} s"),
        ]
    elif value == "log10_error":
        im = _mesh(ax, g, x, y, _coloured(g, value), angles, cmap="magma_r", vmin=lims[0], vmax=lims[1])
        meshes = [im]
    else:
        names = list(OUTCOME_COLORS)
        cat = outcome_category(g)
        code = cat.map({s: k for k, s in enumerate(names)}).to_numpy(float)
        cmap = ListedColormap(list(OUTCOME_COLORS.values()))
        meshes = [_mesh(ax, g, x, y, code, angles, cmap=cmap, vmin=-0.5, vmax=len(names) - 0.5)]
        counts = cat.value_counts()
        handles += [Patch(color=c, label=f"{s} ({int(counts.get(s, 0))})") for s, c in OUTCOME_COLORS.items()]
    if pl:
        (Q, V, M), region = _s_b_region(_edges(g, x), _edges(g, y), q2d)
        ax.contour(Q, V, M, levels=[0.5], colors="k", linewidths=1.3)
        for m in meshes if region is not None else ():  # a cell centred in S_b stops at its outline
            m.set_clip_path(region, ax.transData)
        for e in (-np.pi, -np.pi / 2, 0.0, np.pi / 2, np.pi):
            ax.axvline(e, color="0.3", lw=0.8, ls=":")
        ax.axvline(q2d, color="tab:blue", lw=1.6, ls="--")
        ax.axhline(0, color="0.3", lw=0.6)
        handles += [
            plt.Line2D([], [], color="k", lw=1.3, label="S_b (eq. 45)"),
            plt.Line2D([], [], color="tab:blue", ls="--", label=f"q2d = {q2d:.4f}"),
            plt.Line2D([], [], color="0.3", ls=":", label="quadrant edges"),
        ]
    else:
        for e in (-np.pi / 2, 0.0, np.pi / 2):
            ax.axvline(e, color="0.3", lw=0.8, ls=":")
            ax.axhline(e, color="0.3", lw=0.8, ls=":")
    _unresolved_dots(ax, g, x, y, handles)
    return im, handles


INSET_BELOW = 0.25  # the full (q2^0, v0) plane gets an enlarged inset of S_b below this admissible share


def plot_roa(df: pd.DataFrame, q2d=None, value="cycles", zoom=False, title=None):
    """Heatmap of the outcome over (q2^0, v0) (or two initial angles), one panel per eta pair.

    ``value``: ``"cycles"`` (n_cycles of the converged cells; failed cells red, cells
    still steering at the horizon orange), ``"log10_error"`` (log10 final PL error of the
    admissible cells) or ``"status"`` (the outcome of the criterion, :func:`outcome_category`:
    converged green, failed red, still steering orange, diverged purple). Non-admissible cells are grey, the
    S_b region (eq. 45) is outlined in black and its cells stop at the outline, q2d dashed blue,
    the quadrant edges 0, +-pi/2, +-pi dotted; admissible cells whose first cycle has fewer than
    20 steps (unresolved) carry a black dot, on every map. Every panel shares one colour scale
    (a single value: one unit either side). ``zoom`` limits the axes to the admissible cells;
    without it, a (q2^0, v0) panel whose admissible cells are under :data:`INSET_BELOW` of the
    plane (AAP1: 2 %, a thin strip) shows them enlarged in an inset over the non-admissible half
    of the plane. A frame of :func:`initial_angle_map` is drawn over its two angle axes, each
    [-pi, pi] when its grid covers the circle (grey: never switched to stage 2). A cell is its
    grid's width (``step_<column>``) even alone. Titles are wrapped to the figure's width; a
    fraction with no cell to count is "n/a". Returns the Figure.
    """
    if value not in ("cycles", "log10_error", "status"):
        raise ValueError(f"'value' must be cycles, log10_error or status, got {value!r}")
    pl = "q20" in df
    if pl:
        x, y = "q20", "v0"
    else:
        x, y = sorted(c for c in df.columns if c.startswith("q0_") and df[c].nunique() > 1)[:2]
    q2d = float(df["q2d"].iloc[0]) if q2d is None else float(q2d)
    groups = list(df.groupby(["eta1", "eta2"], sort=False))
    ncol = min(len(groups), 2)
    nrow = -(-len(groups) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.4 * ncol, 4.6 * nrow), squeeze=False, layout="constrained")
    lims = _limits(_coloured(df, value)) if value != "status" else (None, None)  # one scale for every panel
    for ax, ((e1, e2), g) in zip(axes.flat, groups):
        adm = g["admissible"].to_numpy(bool)
        im, drawn = _draw_cells(ax, g, x, y, value, pl, q2d, lims)
        handles = [Patch(color=GREY, label="not admissible (S_b false)" if pl else "never switched")] + drawn
        if im is not None and not np.isfinite(_coloured(g, value)).any():  # nothing to colour here
            what = "converged cell" if value == "cycles" else "admissible cell"
            handles.append(Patch(facecolor="none", edgecolor="none", label=f"(no {what}: no colour scale)"))
        for axis in (ax.xaxis, ax.yaxis):  # tick counts fixed, not by the axes' size: a stable layout
            axis.set_major_locator(MaxNLocator(nbins=7, steps=[1, 2, 2.5, 5, 10]))
        if pl:
            ax.set_xlabel("PL angle at the switch q2^0 [rad]")
            ax.set_ylabel("PL velocity at the switch v0 [rad/s]")
            ye = _edges(g, y)
            xl, yl = _zoom_box(g, x, y) if zoom else ((-np.pi, np.pi), (ye[0], ye[-1]))
            ax.set_xlim(*xl)
            ax.set_ylim(*yl)
            if not zoom and adm.any() and adm.mean() < INSET_BELOW:
                zx, zy = _zoom_box(g, x, y)
                left = 0.5 * (zx[0] + zx[1]) > 0  # S_b lies in one quadrant: the other half is grey
                ins = ax.inset_axes([0.11 if left else 0.55, 0.09, 0.42, 0.84])  # its tick labels clear the axis
                _draw_cells(ins, g, x, y, value, pl, q2d, lims)
                ins.set_xlim(*zx)
                ins.set_ylim(*zy)
                for axis in (ins.xaxis, ins.yaxis):
                    axis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 2.5, 5, 10]))
                ins.tick_params(labelsize=8, pad=2)
                ins.set_title(f"S_b ({_share(adm.mean())} of the plane) enlarged", fontsize=8, pad=3)
                ax.indicate_inset_zoom(ins, edgecolor="k", alpha=0.8)
        else:
            ax.set_xlim(*_angle_limits(_edges(g, x)))
            ax.set_ylim(*_angle_limits(_edges(g, y)))
            p = str(g["preset"].iloc[0]) if "preset" in g else ""
            if p in PAPER:  # the paper's printed initial angles (signs lost in the source)
                q0p = PAPER[p]["q0"]
                ax.plot(q0p[int(x[3:]) - 1], q0p[int(y[3:]) - 1], "*", color="w", mec="k", ms=12)
                handles.append(
                    plt.Line2D(
                        [], [], marker="*", color="w", mec="k", ls="", ms=10, label="paper q0 (signs as printed)"
                    )
                )
            ax.set_xlabel(f"initial angle {x} [rad]")
            ax.set_ylabel(f"initial angle {y} [rad]")
        what = "admissible" if pl else "switched"
        if adm.any():
            head = f"{_eta_label(e1, e2)}: {what} {_share(adm.mean())} of the cells, "
            head += f"{_share(g.loc[adm, 'converged'].mean())} of them converged"
        else:
            head = f"{_eta_label(e1, e2)}: no cell {what} (0 of {len(g)}), no outcome to count"
        fit_text(fig, ax.set_title(head, fontsize=9), 6.4 * 0.8)
        ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, frameon=False)
    for ax in axes.flat[len(groups) :]:
        ax.set_visible(False)
    if value != "status" and lims[0] is not None:
        label = "steering cycles to convergence" if value == "cycles" else "log10 |PL error| at the horizon [rad]"
        ticks = MaxNLocator(integer=True, min_n_ticks=1) if value == "cycles" else None  # whole cycles
        fig.colorbar(im, ax=list(axes.flat[: len(groups)]), label=label, shrink=0.9, ticks=ticks)
    if title is None:
        p = df["preset"].iloc[0] if "preset" in df else ""
        title = (
            (f"{p}: stage 2 from the ideal PVP start" if pl else f"{p}: full two-stage run")
            + f"\n(dt {df['dt'].iloc[0]:g} s, horizon {df['t_final'].iloc[0]:g} s, "
            f"converged = in tolerance from t_converged to the horizon, within "
            f"{int(df['n_cycles_max'].iloc[0])} cycles)"
        )
    fit_text(fig, fig.suptitle(title, fontsize=10), fig.get_figwidth() * 0.95)
    return fig


def plot_one_cycle(df: pd.DataFrame, title=None):
    """Maps of the one-cycle misfits ``ratio_q - eta1`` and ``ratio_v - eta2`` over the S_b
    cells (:func:`one_cycle_map`), one row per (eta pair, period correction).

    Symmetric-log colour scale (linear within +-0.01); cells whose first cycle has fewer than
    20 steps carry a black dot; S_b (eq. 45) is outlined and each map spans it. Returns the Figure.
    """
    groups = list(df.groupby(["eta1", "eta2", "period_correction"], sort=False))
    fig, axes = plt.subplots(len(groups), 2, figsize=(11, 3.7 * len(groups)), squeeze=False)
    lims = {c: max(float(np.nanmax(np.abs(df[c]))), 0.02) for c in ("misfit_q", "misfit_v")}
    q2d = float(df["q2d"].iloc[0])
    for row, ((e1, e2, pc), g) in zip(axes, groups):
        for ax, col, lab in (
            (row[0], "misfit_q", "(q2d - q2^1)/(q2d - q2^0) - eta1"),
            (row[1], "misfit_v", "v1/v0 - eta2"),
        ):
            ax.set_facecolor(GREY)
            norm = SymLogNorm(linthresh=0.01, vmin=-lims[col], vmax=lims[col])
            im = _mesh(ax, g, "q20", "v0", g[col], cmap="RdBu_r", norm=norm)
            fig.colorbar(im, ax=ax, label=lab)
            ye = _edges(g, "v0")
            (Q, V, M), region = _s_b_region(np.array([-np.pi, np.pi]), ye, q2d)
            ax.contour(Q, V, M, levels=[0.5], colors="k", linewidths=1.0)
            if region is not None:  # the cells stop at S_b's outline; the axis spans S_b, not just the cells
                im.set_clip_path(region, ax.transData)
                box = region.get_extents()
                pad = 0.04 * box.width
                ax.set_xlim(box.x0 - pad, box.x1 + pad)
            ax.set_ylim(ye[0], ye[-1])
            ax.axvline(q2d, color="tab:blue", lw=1.4, ls="--")
            _unresolved_dots(ax, g.assign(admissible=True), "q20", "v0", [])
            ax.set_xlabel("q2^0 [rad]")
            ax.set_ylabel("v0 [rad/s]")
            med = g.loc[g["resolved"], col].abs().median()
            med = f"{med:.3g}" if np.isfinite(med) else "n/a (no cell with T >= 20 dt)"
            head = f"{_eta_label(e1, e2)}, period correction {'on' if pc else 'off'}: median |misfit| {med}"
            fit_text(fig, ax.set_title(head, fontsize=9), 5.5 * 0.8)
    if title is None:
        title = (
            f"{df['preset'].iloc[0]}: one steering cycle vs eta1, eta2 (eqs. 27, 36, 41, 43; "
            f"dt {df['dt'].iloc[0]:g} s; dots: T < {MIN_STEPS_PER_CYCLE} dt)"
        )
    st = fit_text(fig, fig.suptitle(title, fontsize=10), fig.get_figwidth() * 0.95)
    fig.tight_layout(rect=(0, 0, 1, 1 - (0.1 + 0.18 * (st.get_text().count("\n") + 1)) / fig.get_figheight()))
    return fig
