"""Matplotlib figures built from results (never re-running a simulation)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def wrap_angle(a):
    """Angles wrapped to (-pi, pi], in NumPy (``controllers.wrap`` is the JAX twin)."""
    return np.pi - np.mod(np.pi - np.asarray(a), 2 * np.pi)


def fit_text(fig, text, width_in: float):
    """Re-wrap the lines of a Text artist, at word breaks, so that none is wider than
    ``width_in`` inches (a title never runs past the figure's edges). Widths are measured on
    the font's glyphs, without a renderer (drawing early would upset the constrained layout)."""
    from matplotlib.textpath import TextToPath

    tp, prop = TextToPath(), text.get_fontproperties()
    limit = width_in * 72.0  # points

    def width(s):
        return tp.get_text_width_height_descent(s, prop, ismath=False)[0]

    lines = []
    for para in text.get_text().split("\n"):
        line = ""
        for word in para.split(" "):
            trial = f"{line} {word}" if line else word
            if line and width(trial) > limit:
                lines.append(line)
                line = word
            else:
                line = trial
        lines.append(line)
    text.set_text("\n".join(lines))
    return text


def short_number(v: float) -> str:
    """``v`` in the fewest significant digits (up to 10) that give it back: a tick's label."""
    for digits in range(1, 11):
        s = f"{v:.{digits}g}"
        if abs(float(s) - v) <= 1e-9 * abs(v):
            return f"{float(s):g}" if digits <= 6 else s  # 10, not 1e+01
    return f"{v:.10g}"


def log_ticks(axis):
    """Labelled ticks of a log-scaled ``axis`` (``ax.xaxis`` or ``ax.yaxis``; call it once
    the limits are final): 1, 2, 5 per decade over 20 x or more, 1, 2, 3, 5 over 4 x or more,
    else about 4 evenly spaced round values; so at least two ticks are labelled, and no two
    labels are equal."""
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    lo, hi = sorted(axis.axes.get_xlim() if axis is axis.axes.xaxis else axis.axes.get_ylim())
    if hi >= 4 * lo:
        axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0) if hi >= 20 * lo else (1.0, 2.0, 3.0, 5.0)))
    else:
        axis.set_major_locator(MaxNLocator(nbins=4, min_n_ticks=3))
    axis.set_major_formatter(FuncFormatter(lambda v, _: short_number(v)))
    axis.set_minor_formatter(NullFormatter())


def _robust_limit(v, pct=99.0, ratio=3.0):
    """Symmetric y-limit of ``v`` and its largest magnitude: the max, or the ``pct`` percentile
    of ``|v|`` (padded) when the max is more than ``ratio`` times that (a few spikes)."""
    a = np.abs(np.asarray(v, float))
    a = a[np.isfinite(a)]
    if not a.size:
        return 1.0, 0.0
    top = float(a.max())
    p = float(np.percentile(a, pct))
    if top <= ratio * p or p <= 0:
        return max(top, 1e-12) * 1.05, top
    return p * 1.15, top


def _envelope(t, y, n_bins=1000):
    """(t, min, max) of ``y`` in ``n_bins`` equal time bins (all points if fewer)."""
    y = np.asarray(y, float)
    if len(t) <= 2 * n_bins:
        return t, y, y
    edges = np.linspace(0, len(t), n_bins + 1).astype(int)
    lo = np.minimum.reduceat(np.where(np.isfinite(y), y, np.inf), edges[:-1])
    hi = np.maximum.reduceat(np.where(np.isfinite(y), y, -np.inf), edges[:-1])
    bad = ~np.isfinite(lo) | ~np.isfinite(hi)
    lo[bad], hi[bad] = np.nan, np.nan
    return t[edges[:-1]], lo, hi


def _band(ax, t, y, color, label, lw=1.0, log=False):
    """A line that stays readable when it oscillates faster than the pixels: its min-max
    envelope per time bin, edges drawn thin and the band filled translucent (a smooth
    signal has min = max, so it looks like a plain line)."""
    tb, lo, hi = _envelope(t, y)
    if log:
        lo, hi = np.maximum(lo, log), np.maximum(hi, log)
    ax.plot(tb, hi, color=color, lw=lw, label=label)
    if np.any(hi > lo):
        ax.plot(tb, lo, color=color, lw=lw * 0.7)
        ax.fill_between(tb, lo, hi, color=color, alpha=0.25, lw=0)


# shading of the cycles of link m: steering (stage 2, mode STEER) and the approach cycles of
# stage 1 (mode APPROACH, docs/method.md §7.2), which run before the switch
SPANS = ((1, "tab:blue", 0.08, "stage 2: steering cycles"), (3, "gold", 0.22, "approach cycles (stage 1, §7.2)"))
# event lines: colours no joint curve uses (joints are C0..C3 for at most 4 joints)
EVENTS = {
    "t1": ("tab:purple", ":", "t1 (S_a reached)"),
    "t_switch": ("k", "--", "stage switch"),
    "t_converged": ("tab:brown", "-", "t_converged"),
}
TOL_COLOR = "tab:pink"


def _spans(mode, value):
    """(start, stop) index pairs of the runs of ``mode == value``."""
    on = np.asarray(mode) == value
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def _steering_spans(ax, t, mode):
    """Shade the steering cycles (stage 2) and, apart, the approach cycles of stage 1; returns
    the values of :data:`SPANS` that were drawn."""
    if mode is None:
        return set()
    drawn = set()
    for value, color, alpha, _ in SPANS:
        for a, b in _spans(mode, value):
            ax.axvspan(t[a], t[min(b, len(t) - 1)], color=color, alpha=alpha, lw=0)
            drawn.add(value)
    return drawn


def plot_trajectory(
    traj: dict,
    q_d,
    target,
    t_switch=float("nan"),
    title: str = "",
    *,
    t1=float("nan"),
    t_converged=float("nan"),
    tol_q=None,
    status=None,
):
    """The paper's Figures 2-13 and what decides the outcome, in 5 panels.

    Top: joint angles, continuous (each shifted by whole turns to start within pi of its
    target, so a spinning link is a ramp, not a sawtooth; a link more than 1.5 turns away is
    drawn on its own right-hand axis) with the targets dotted; joint velocities. Middle:
    active torques, endpoint with its target. Bottom, full width: the errors
    ``|wrap(q_i - q_id)|`` on a log scale with the tolerance ``tol_q``. Vertical lines mark
    ``t1`` (S_a reached), the stage switch and ``t_converged``; stage 2 (steering or
    approach cycles) is shaded. A signal that oscillates faster than the pixels is drawn as
    its min-max band (translucent), so it does not hide the others; a torque range with a
    few large spikes is clipped to the 99th percentile (said in the panel title). Pass what
    is known: NaN times are not drawn.
    """
    t = np.asarray(traj["t"])
    q = np.asarray(traj["q"], float)
    n = q.shape[1]
    q_d = np.asarray(q_d, float)
    fig = plt.figure(figsize=(14, 9.6), layout="constrained")
    gs = fig.add_gridspec(3, 2, height_ratios=[1, 1, 1.15])
    a_q = fig.add_subplot(gs[0, 0])
    panels = [
        a_q,
        fig.add_subplot(gs[0, 1], sharex=a_q),
        fig.add_subplot(gs[1, 0], sharex=a_q),
        fig.add_subplot(gs[1, 1], sharex=a_q),
        fig.add_subplot(gs[2, :], sharex=a_q),
    ]
    a_q, a_v, a_tau, a_xy, a_err = panels
    names = [f"q{i + 1} ({'passive' if i == n - 1 else 'active'})" for i in range(n)]

    # angles: continuous, shifted by whole turns to start near the target
    qc = np.unwrap(q, axis=0)
    qc = qc - 2 * np.pi * np.round((qc[:1] - q_d[None]) / (2 * np.pi))
    away = np.nanmax(np.abs(qc - q_d[None]), axis=0) if np.isfinite(qc).any() else np.zeros(n)
    spin = [i for i in range(n) if away[i] > 3 * np.pi]
    a_spin = a_q.twinx() if spin else None
    for i in range(n):
        ax = a_spin if i in spin else a_q
        ax.plot(
            t,
            qc[:, i],
            f"C{i}",
            ls="-" if i not in spin else "-.",
            label=names[i] + (", right axis" if i in spin else ""),
        )
        if i not in spin:
            a_q.axhline(q_d[i], color=f"C{i}", ls=":", lw=1)
    q_title = "joint angles, continuous (dotted: targets)"
    if spin:
        a_spin.set_ylabel(", ".join(f"q{i + 1}" for i in spin) + " [rad] (spins)")
        q_title += f"; {', '.join(f'q{i + 1}' for i in spin)} spin(s): right axis"
    # velocities, torques: dense oscillations as bands, spikes clipped
    qd = np.asarray(traj["qd"], float)
    for i in range(n):
        _band(a_v, t, qd[:, i], f"C{i}", f"dq{i + 1}")
    lim, top = _robust_limit(qd)
    a_v.set_ylim(-lim, lim)
    v_title = "joint velocities" + (f" (clipped; max |dq| = {top:.3g} rad/s)" if top > lim else "")
    tau = np.asarray(traj["tau"], float)
    for i in range(n - 1):
        _band(a_tau, t, tau[:, i], f"C{i}", f"tau{i + 1}", lw=0.8)
    lim, top = _robust_limit(tau[:, : n - 1])
    a_tau.set_ylim(-lim, lim)
    tau_title = "active torques" + (
        f" (clipped at the 99th percentile; max |tau| = {top:.3g} N m)" if top > lim else ""
    )
    ep = np.asarray(traj["endpoint"], float)
    for j, lab in enumerate("xy"):
        _band(a_xy, t, ep[:, j], f"C{j}", lab)
        a_xy.axhline(target[j], color=f"C{j}", ls=":", lw=1, label=f"{lab}_d")
    # errors on a log scale with the tolerance
    err = np.abs(wrap_angle(q - q_d[None]))
    tol = float(tol_q) if tol_q is not None and np.isfinite(tol_q) else 1e-3
    floor = tol * 1e-7
    a_err.set_yscale("log")
    for i in range(n):
        _band(a_err, t, err[:, i], f"C{i}", f"|q{i + 1} - q{i + 1}d|", log=floor)
    if tol_q is not None and np.isfinite(tol_q):
        a_err.axhline(tol_q, color=TOL_COLOR, ls="--", lw=1.2, label=f"tol_q = {tol_q:g} rad")
    a_err.set_ylim(floor, 10.0)  # wrapped errors are <= pi
    final = ", ".join(f"{e:.2g}" for e in err[-1])
    err_title = f"angle errors, wrapped (final: {final} rad; floor {floor:g})" + (f"; {status}" if status else "")

    events = [(tv, *EVENTS[k]) for k, tv in (("t1", t1), ("t_switch", t_switch), ("t_converged", t_converged))]
    shaded = set()
    for a in panels:
        shaded |= _steering_spans(a, t, traj.get("mode"))
        for tv, c, ls, lab in events:
            if tv is not None and np.isfinite(tv):
                a.axvline(tv, color=c, ls=ls, lw=1.2, label=lab if a is a_err else None)
        a.grid(alpha=0.3)
    for a, yl, tt in (
        (a_q, "angle [rad]", q_title),
        (a_v, "velocity [rad/s]", v_title),
        (a_tau, "torque [N m]", tau_title),
        (a_xy, "endpoint [m]", "endpoint (dotted: target)"),
        (a_err, "|error| [rad]", err_title),
    ):
        a.set_ylabel(yl)
        a.set_title(tt, fontsize=9)
        handles, labels = a.get_legend_handles_labels()
        if a is a_q and a_spin is not None:
            h2, l2 = a_spin.get_legend_handles_labels()
            handles, labels = handles + h2, labels + l2
        if a is a_err:
            from matplotlib.patches import Patch

            for value, color, alpha, lab in SPANS:
                if value in shaded:
                    handles.append(Patch(color=color, alpha=min(2 * alpha, 1), label=lab))
                    labels.append(lab)
        # legends beside the panels, never over the data
        right = 1.12 if a is a_q and a_spin is not None else 1.01  # clear of the spin axis' labels
        a.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(right, 1.0), borderaxespad=0)
    a_xy.set_xlabel("t [s]")
    a_tau.set_xlabel("t [s]")
    a_err.set_xlabel("t [s]")
    a_q.set_xlim(t[0], t[-1])
    fig.suptitle(title)
    return fig
