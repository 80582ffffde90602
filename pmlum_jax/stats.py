"""Statistics of a batch of outcomes, shared by sweeps, reports and tuning (NumPy and pandas only)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .simulation import STATUSES


def wilson_interval(k, n, z: float = 1.96):
    """Wilson score interval of a binomial proportion ``k / n``.

    **Arguments:** ``k`` successes and ``n`` trials (scalars or arrays, broadcast together),
    ``z`` the normal quantile (1.96: 95 %). **Returns** ``(lo, hi)`` clipped to [0, 1]; NaN where
    ``n == 0``. Closed form: ``(p + z^2/2n -/+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``.
    """
    k, n = np.broadcast_arrays(np.asarray(k, float), np.asarray(n, float))
    ok = n > 0
    nn = np.where(ok, n, 1.0)
    p = k / nn
    denom = 1 + z**2 / nn
    centre = (p + z**2 / (2 * nn)) / denom
    half = z * np.sqrt(np.maximum(p * (1 - p) / nn + z**2 / (4 * nn**2), 0.0)) / denom
    lo = np.where(ok, np.clip(centre - half, 0.0, 1.0), np.nan)
    hi = np.where(ok, np.clip(centre + half, 0.0, 1.0), np.nan)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def outcome_summary(df: pd.DataFrame) -> dict:
    """Success rate (Wilson 95 % interval), quantiles of t_converged (converged rows), t1 and
    the final endpoint error, the largest torque and the count of each status.

    ``df``: one row per trajectory with ``status`` (names of :data:`STATUSES`), ``t1``,
    ``t_converged``, ``final_endpoint_error``, ``max_abs_tau``.
    """
    n = len(df)
    conv = df["status"].eq("converged").to_numpy()
    lo, hi = wilson_interval(int(conv.sum()), n)
    t = df.loc[conv, "t_converged"].to_numpy(float)
    t1 = df["t1"].to_numpy(float)
    e = df["final_endpoint_error"].to_numpy(float)

    def q(x, p):
        return float(np.quantile(x, p / 100)) if x.size else float("nan")

    out = dict(n=n, success_rate=float(conv.mean()) if n else float("nan"), success_95ci=(lo, hi))
    out.update({f"t_converged_p{p}": q(t, p) for p in (10, 50, 90, 95)})
    out.update(t1_median=q(t1[np.isfinite(t1)], 50), t1_reached=float(np.isfinite(t1).mean()) if n else float("nan"))
    out.update({f"final_endpoint_error_p{p}": q(e, p) for p in (10, 50, 90)})
    out.update(max_abs_tau=float(df["max_abs_tau"].max()) if n else float("nan"))
    out.update({f"status_{s}": int(df["status"].eq(s).sum()) for s in STATUSES})
    return out
