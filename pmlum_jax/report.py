"""Monte Carlo robustness report of a sweep: success rates with Wilson intervals, status counts,
ECDFs of convergence time and endpoint error, figures and a Markdown summary.

Everything here reads the sweep's tidy frame (one row per trajectory, see ``pmlum_jax.sweep``)
and never runs a simulation. Success means ``status == "converged"``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from .plots import fit_text  # noqa: E402
from .simulation import STATUSES  # noqa: E402
from .stats import wilson_interval as wilson_interval  # noqa: E402

SUCCESS = "converged"
QUANTILES = (0.1, 0.5, 0.9)
_METRICS = ("status", "t_converged", "final_endpoint_error")


# ----------------------------------------------------------------------------- statistics


def _success(df: pd.DataFrame) -> np.ndarray:
    return df["status"].astype(str).eq(SUCCESS).to_numpy()


def _is_text(col: pd.Series) -> bool:
    return not (pd.api.types.is_numeric_dtype(col) or pd.api.types.is_bool_dtype(col))


def _binned(df: pd.DataFrame, axis: str, bins: int) -> bool:
    """Whether :func:`success_by_axis` bins ``axis`` (numbers with more than ``bins`` values)."""
    return not _is_text(df[axis]) and df[axis].nunique() > bins


def success_by_axis(df: pd.DataFrame, axis: str, bins: int = 10) -> pd.DataFrame:
    """Success rate against one sweep axis.

    Exact axis values when the axis has at most ``bins`` distinct values, else ``bins``
    equal-width bins between its minimum and maximum (the ``axis`` column then holds the bin
    centres; empty bins are kept with ``n = 0`` and NaN rate). Rows whose axis value is NaN
    are left out. A text axis (``preset``, ``case``, ``profile``) is never binned: one row per
    value, sorted. **Returns** columns ``[axis, n, successes, rate, lo, hi]`` (Wilson 95 %).
    """
    if bins < 1:
        raise ValueError(f"'bins' must be at least 1, got {bins}")
    if axis not in df.columns:
        raise ValueError(f"sweep axis '{axis}' is not a column of the results")
    ok = _success(df)
    if _is_text(df[axis]):
        keep = df[axis].notna().to_numpy()
        x, ok = df[axis].astype(str).to_numpy()[keep], ok[keep]
    else:
        x = df[axis].to_numpy(dtype=float)
        keep = np.isfinite(x)
        x, ok = x[keep], ok[keep]
    values = np.unique(x)
    if _is_text(df[axis]) or len(values) <= bins:
        centres, idx = values, np.searchsorted(values, x)
    else:
        edges = np.linspace(values[0], values[-1], bins + 1)
        centres = 0.5 * (edges[:-1] + edges[1:])
        idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, bins - 1)
    n = np.bincount(idx, minlength=len(centres))
    k = np.bincount(idx, weights=ok, minlength=len(centres)).round().astype(int)
    rate = np.divide(k, n, out=np.full(len(n), np.nan), where=n > 0)
    lo, hi = wilson_interval(k, n)
    return pd.DataFrame({axis: centres, "n": n, "successes": k, "rate": rate, "lo": lo, "hi": hi})


def status_counts(df: pd.DataFrame) -> pd.DataFrame:
    """Count and fraction of each status: the five of :data:`STATUSES` always (zeros
    included), in that order, followed by any unexpected status found in the frame."""
    counts = df["status"].astype(str).value_counts() if "status" in df else pd.Series(dtype=int)
    names = list(STATUSES) + sorted(set(counts.index) - set(STATUSES))
    c = np.array([int(counts.get(s, 0)) for s in names])
    frac = c / c.sum() if c.sum() else np.full(len(c), np.nan)
    return pd.DataFrame({"status": names, "count": c, "fraction": frac})


def completeness(df: pd.DataFrame, manifest: dict) -> str | None:
    """``"incomplete: N of M rows (sweep status 'running')"`` when the sweep in ``manifest``
    did not finish (status not complete, or fewer rows than it defines); ``None`` when it did."""
    total = manifest.get("rows")
    status = manifest.get("status", "unknown")
    n = len(df)
    if status == "complete" and (total is None or n >= int(total)):
        return None
    of = f" of {int(total)}" if total is not None else ""
    return f"incomplete: {n}{of} rows (sweep status '{status}')"


def _finite(values) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    return a[np.isfinite(a)]


def quantile_table(df: pd.DataFrame) -> pd.DataFrame:
    """p10/p50/p90 of ``t_converged`` over converged rows and of ``final_endpoint_error`` over
    all rows and over converged rows (non-finite values left out; NaN when there are none)."""
    ok = _success(df)
    rows = [
        ("t_converged [s], converged rows", df["t_converged"][ok]),
        ("final_endpoint_error [m], all rows", df["final_endpoint_error"]),
        ("final_endpoint_error [m], converged rows", df["final_endpoint_error"][ok]),
    ]
    out = []
    for name, v in rows:
        v = _finite(v)
        q = np.quantile(v, QUANTILES) if len(v) else np.full(len(QUANTILES), np.nan)
        out.append({"quantity": name, "n": len(v), **{f"p{round(100 * p)}": x for p, x in zip(QUANTILES, q)}})
    return pd.DataFrame(out)


ENDPOINT_AXES = ("model_error", "model_error_L")  # the model errors that scale the link lengths


def endpoint_error_cause(df: pd.DataFrame, axes=None) -> dict | None:
    """How much of the converged rows' ``final_endpoint_error`` the model error explains.

    ``final_endpoint_error`` is measured with the plant's link lengths (scaled by
    ``1 + model_error``) against the endpoint of the joint targets in the controller's nominal
    model, so a row whose joints sit at their targets still ends ``|model_error| |target|``
    off. Over the converged rows with finite values, for the first of :data:`ENDPOINT_AXES`
    that is a sweep axis (``axes``; default: a column of ``df``) and varies: **returns**
    ``{axis, n, r}`` (Pearson correlation of the error with ``|axis|``), ``per_unit`` (median
    error / |axis| [m]), ``max`` (largest error [m]); ``None`` when there is no such axis or
    fewer than 3 such rows.
    """
    names = [a for a in ENDPOINT_AXES if a in df.columns and (axes is None or a in axes)]
    if not names or "final_endpoint_error" not in df or not len(df):
        return None
    name = names[0]
    ok = _success(df)
    e = np.abs(df[name].to_numpy(float))[ok]
    err = df["final_endpoint_error"].to_numpy(float)[ok]
    keep = np.isfinite(e) & np.isfinite(err)
    e, err = e[keep], err[keep]
    if len(e) < 3 or np.ptp(e) == 0 or np.ptp(err) == 0:
        return None
    pos = e > 0
    per_unit = float(np.median(err[pos] / e[pos])) if pos.any() else float("nan")
    return dict(axis=name, n=int(len(e)), r=float(np.corrcoef(err, e)[0, 1]), per_unit=per_unit, max=float(err.max()))


def _r(r: float) -> str:
    """A correlation with enough decimals (5 to 9) not to round up to 1 unless it is 1."""
    for d in range(5, 10):
        text = f"{r:.{d}f}"
        if float(text) < 1 or r >= 1:
            break
    return text


def endpoint_error_sentence(cause: dict | None) -> str:
    """The report's sentence on :func:`endpoint_error_cause` ('' when there is nothing to say)."""
    if not cause:
        return ""
    a, r = cause["axis"], cause["r"]
    s = (
        f"Among the {cause['n']} converged rows, final_endpoint_error correlates with |{a}| at "
        f"r = {_r(r)} (median {_fmt(cause['per_unit'])} m per unit of |{a}|; largest error "
        f"{_fmt(cause['max'])} m)."
    )
    if r >= 0.9:
        s += (
            " The endpoint error of a converged row is the model error's effect on the forward kinematics, "
            f"not a miss of the controller: the endpoint is computed with the plant's link lengths (scaled by "
            f"1 + {a}), the target from the controller's nominal model, so joints at their targets leave the "
            "endpoint |model error| x |target| off. Success is judged on the joint angles and velocities."
        )
    return s


# ----------------------------------------------------------------------------- figures


def _no_data(ax, what: str = "no data"):
    ax.text(0.5, 0.5, what, ha="center", va="center", transform=ax.transAxes, fontsize=12, color="0.4")


_UNITS = {"dist": "N m", "dist_t0": "s", "model_error": "1, relative", "steer_start": "0/1"}


def axis_unit(name: str) -> str:
    """Unit of a sweep axis for labels: ``rad``, ``rad/s``, ``N m``, ``1`` (dimensionless)..."""
    from .params import BY_NAME

    base = name.split("_")[0] if name[:2] in ("P_", "D_") else name
    if base in BY_NAME:
        p = BY_NAME[base]
        return "0/1" if p.kind == "switch" else (p.unit or "1")
    if name.startswith("qd0_"):
        return "rad/s"
    if name.startswith("q0_"):
        return "rad"
    if name.startswith("model_error"):
        return "1, relative"
    return _UNITS.get(name, "")


def _ci_ylim(tables) -> tuple[float, float]:
    """A y-range holding every rate and its CI, padded, within [-0.02, 1.02]."""
    lo = min((float(np.nanmin(t["lo"])) for t in tables if len(t)), default=0.0)
    hi = max((float(np.nanmax(t["hi"])) for t in tables if len(t)), default=1.0)
    pad = max(0.08 * (hi - lo), 0.005)
    return max(lo - pad, -0.02), min(hi + pad, 1.02)


def category_labels(name: str, values) -> list[str]:
    """Tick labels of the values of an axis drawn as categories: ``off``/``on`` for a switch,
    else the values in up to 4 significant digits."""
    values = list(values)
    if any(isinstance(v, str) for v in values):
        return [str(v) for v in values]
    if axis_unit(name) == "0/1" and set(np.asarray(values, float)) <= {0.0, 1.0}:
        return ["on" if v else "off" for v in np.asarray(values, float)]
    return [f"{float(v):.4g}" for v in values]


def plot_success_by_axis(df: pd.DataFrame, axes, bins: int = 10):
    """One panel per sweep axis: success rate with Wilson 95 % error bars.

    An axis with at most ``bins`` distinct values (a grid, two levels, a switch) is drawn as
    categories, evenly spaced and labelled with its values (:func:`category_labels`), without
    a line between them; a continuous axis, in ``bins`` bins, as a line over the bin centres.
    The y-axis (in %, shared by the panels) spans the rates and their intervals, not always
    0-100 %; x-labels carry the axis's unit (:func:`axis_unit`).
    """
    from matplotlib.ticker import PercentFormatter

    axes = list(axes)
    df = _checked(df, axes)
    tables = {name: success_by_axis(df, name, bins) for name in axes}
    tables = {name: t[t["n"] > 0] for name, t in tables.items()}
    ylim = _ci_ylim(tables.values())
    n = max(len(axes), 1)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    fig, panels = plt.subplots(nrow, ncol, figsize=(max(4.2 * ncol, 6.0), 3.4 * nrow + 0.4), squeeze=False)
    for a in panels.flat[n:]:
        a.set_visible(False)
    if not axes:
        _no_data(panels[0, 0], "no sweep axes")
    for a, name in zip(panels.flat, axes):
        t = tables[name]
        binned = bool(len(t)) and _binned(df, name, bins)
        a.set_title(f"success vs {name}" + (f" ({bins} bins)" if binned else ""), fontsize=10)
        unit = axis_unit(name)
        a.set_xlabel(f"{name} [{unit}]" if unit else name)
        a.set_ylabel("success rate")
        a.set_ylim(*ylim)
        a.yaxis.set_major_formatter(PercentFormatter(1.0, decimals=None))
        a.grid(alpha=0.3)
        if t.empty:
            _no_data(a)
            continue
        yerr = np.clip(np.vstack([t["rate"] - t["lo"], t["hi"] - t["rate"]]), 0, None)  # rounding at k = 0, n
        if binned:  # a continuous axis in bins: a line over the bin centres
            a.errorbar(t[name], t["rate"], yerr=yerr, fmt="o-", ms=4, capsize=3, lw=1)
            a.xaxis.set_major_locator(plt.MaxNLocator(5))
            a.ticklabel_format(axis="x", style="sci", scilimits=(-2, 4), useOffset=False)
        else:  # the axis's own values (a grid, two levels, a switch): categories, evenly spaced
            pos = np.arange(len(t))
            a.errorbar(pos, t["rate"], yerr=yerr, fmt="o", ms=5, capsize=4)
            a.set_xticks(pos, category_labels(name, t[name]))
            a.set_xlim(-0.6, len(t) - 0.4)
    fig.suptitle(
        f"Success rate (status = converged) by sweep axis\n95 % Wilson CI; {len(df)} rows"
        + ("; y-axis zoomed to the rates and their CIs" if ylim[1] - ylim[0] < 0.9 else ""),
        fontsize=11,
    )
    fig.tight_layout()
    return fig


def _ecdf(ax, values, label):
    v = np.sort(_finite(values))
    if len(v):
        ax.step(
            np.concatenate([[v[0]], v]), np.arange(len(v) + 1) / len(v), where="post", label=f"{label} (n = {len(v)})"
        )
    return v


def _log_if_wide(ax, v):
    """Log x axis when all values are positive and span at least two decades."""
    if len(v) and v[0] > 0 and v[-1] / v[0] >= 100:
        ax.set_xscale("log")


def plot_ecdfs(df: pd.DataFrame, axes=None):
    """ECDFs of ``t_converged`` (converged rows) and ``final_endpoint_error`` (all rows and
    converged rows); log x axis where the values span two decades or more. Where a model error
    of the link lengths is a sweep axis (``axes``; default: a column of ``df``), the endpoint
    panel's title gives its correlation with the converged rows' error
    (:func:`endpoint_error_cause`)."""
    df = _checked(df, [])
    cause = endpoint_error_cause(df, axes)
    ok = _success(df)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    v = _ecdf(a1, df["t_converged"][ok], "converged")
    _log_if_wide(a1, v)
    a1.set_xlabel("t_converged [s]")
    a1.set_title("time to convergence (converged rows)", fontsize=10)
    va = _ecdf(a2, df["final_endpoint_error"], "all rows")
    vc = _ecdf(a2, df["final_endpoint_error"][ok], "converged")
    _log_if_wide(a2, np.sort(np.concatenate([va, vc])))
    a2.set_xlabel("final endpoint error [m]")
    a2.set_title("final endpoint error", fontsize=10)
    if cause:
        a2.set_title(
            f"final endpoint error\nconverged rows: r(error, |{cause['axis']}|) = {_r(cause['r'])}", fontsize=9
        )
        note = (
            f"Endpoint error of the converged rows: {_fmt(cause['per_unit'])} m per unit of |{cause['axis']}| "
            f"(up to {_fmt(cause['max'])} m), r = {_r(cause['r'])}"
            + (
                ": the model error's effect on the forward kinematics (the plant's link lengths against the "
                "controller's nominal model), not a miss; success is judged on the joints."
                if cause["r"] >= 0.9
                else "."
            )
        )
        note = fit_text(fig, fig.text(0.5, 0.01, note, ha="center", va="bottom", fontsize=8.5), 0.95 * 10)
        bottom_in = 0.08 + 0.16 * (note.get_text().count("\n") + 1)
        fig.set_figheight(fig.get_figheight() + bottom_in)
    for a, vals in ((a1, v), (a2, va)):
        a.set_ylabel("fraction of rows")
        a.set_ylim(-0.02, 1.02)
        a.grid(alpha=0.3)
        if len(vals):
            a.legend(fontsize=8, loc="lower right")
        else:
            _no_data(a)
    fig.suptitle(f"Empirical CDFs; {len(df)} rows")
    fig.tight_layout(rect=(0, bottom_in / fig.get_figheight() if cause else 0, 1, 1))
    return fig


def plot_status(df: pd.DataFrame):
    """Bar chart of the number of trajectories per status (all five statuses shown)."""
    t = status_counts(df)
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    bars = ax.bar(t["status"], t["count"], color=["C2" if s == SUCCESS else "C3" for s in t["status"]])
    ax.bar_label(bars, labels=[str(c) for c in t["count"]], fontsize=9)
    ax.set_ylabel("trajectories")
    ax.set_xlabel("status")
    ax.set_title(f"Outcome of {len(df)} trajectories")
    ax.tick_params(axis="x", labelsize=9)
    ax.set_ylim(0, max(1, t["count"].max()) * 1.12)
    if not len(df):
        _no_data(ax)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- report


def _fmt(x) -> str:
    """3 significant digits for floats ('n/a' for NaN), integers and strings as they are."""
    if isinstance(x, (bool, np.bool_, str)):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if x == 0:
        return "0"
    if not np.isfinite(x):
        return "n/a" if np.isnan(x) else str(x)
    s = format(x, "#.3g")
    return s[:-1] if s.endswith(".") else s


def _md_table(df: pd.DataFrame) -> str:
    lines = ["| " + " | ".join(map(str, df.columns)) + " |", "|" + "---|" * len(df.columns)]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_fmt(v) for v in row) + " |")
    return "\n".join(lines)


def _checked(df: pd.DataFrame, axes) -> pd.DataFrame:
    """The frame with the columns the report needs; an empty frame gets them added empty."""
    need = list(_METRICS) + list(axes)
    missing = [c for c in need if c not in df.columns]
    if missing and len(df):
        raise ValueError(f"results lack the column(s) {', '.join(missing)}")
    return df.assign(**{c: pd.Series(dtype=object if c == "status" else float) for c in missing})


def report_markdown(df: pd.DataFrame, axes, bins: int = 10, images=(), incomplete: str | None = None) -> str:
    """The Markdown summary of :func:`robustness_report` (``images``: (title, file) pairs;
    ``incomplete``: the line of :func:`completeness`, put at the top)."""
    df = _checked(df, axes)
    n, k = len(df), int(_success(df).sum())
    lo, hi = wilson_interval(k, n)
    rate = k / n if n else float("nan")
    md = ["# Monte Carlo robustness report", ""]
    if incomplete:
        md += [
            f"> **{incomplete}**: every number below is over the finished rows only; re-run the "
            "sweep command on the same folder to finish it, then the report.",
            "",
        ]
    md += [
        f"- trajectories: {n}",
        f"- sweep axes: {', '.join(axes) if axes else 'none'}",
        f"- success (status = converged): {k} of {n} = {_fmt(rate)} (95 % Wilson CI {_fmt(lo)} to {_fmt(hi)})",
        "",
        "## Quantiles",
        "",
        _md_table(quantile_table(df)),
        "",
    ]
    cause = endpoint_error_sentence(endpoint_error_cause(df, axes))
    if cause:
        md += ["**Endpoint error and model error.** " + cause, ""]
    md += [
        "## Status",
        "",
        _md_table(status_counts(df)),
        "",
        "## Success by axis",
        "",
    ]
    for a in axes:
        t = success_by_axis(df, a, bins)
        note = f" ({bins} equal-width bins, centres shown)" if _binned(df, a, bins) else ""
        md += [f"### {a}{note}", "", _md_table(t), ""]
    if images:
        md += ["## Figures", ""] + [f"![{title}]({name})" for title, name in images] + [""]
    return "\n".join(md)


def robustness_report(df: pd.DataFrame, axes, out_dir, bins: int = 10, incomplete: str | None = None) -> dict:
    """Write the robustness report of a sweep into ``out_dir`` (created if needed).

    Files: ``success_by_<axis>.csv`` per axis, ``status_counts.csv``, ``success_by_axis.png``,
    ``ecdfs.png``, ``status.png`` and ``report.md``; the ``success_by_<axis>.csv`` of an earlier
    report there whose axis this one has not are removed (no other file). ``incomplete``: the line of
    :func:`completeness` for an unfinished sweep (top of report.md and the figure titles).
    **Returns** ``{file name: Path}``.
    """
    axes = list(axes)
    df = _checked(df, axes)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}

    def put(name):
        paths[name] = out / name
        return paths[name]

    for a in axes:
        success_by_axis(df, a, bins).to_csv(put(f"success_by_{a}.csv"), index=False)
    status_counts(df).to_csv(put("status_counts.csv"), index=False)
    figures = [
        ("success rate by axis", "success_by_axis.png", plot_success_by_axis(df, axes, bins)),
        ("ECDFs", "ecdfs.png", plot_ecdfs(df, axes)),
        ("status counts", "status.png", plot_status(df)),
    ]
    for _, name, fig in figures:
        if incomplete:
            fig.text(0.01, 0.995, incomplete, ha="left", va="top", fontsize=9, color="tab:red")
        fig.savefig(put(name), dpi=110)
        plt.close(fig)
    md = report_markdown(df, axes, bins, images=[(t, name) for t, name, _ in figures], incomplete=incomplete)
    put("report.md").write_text(md)
    for f in out.glob("success_by_*.csv"):  # an earlier report's axes (e.g. before sweep --overwrite)
        if f.name not in paths:
            f.unlink()
    return paths
