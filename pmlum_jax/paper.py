"""The paper's 12 experiments as one sweep, beside the numbers the paper reports."""

from __future__ import annotations

import pandas as pd

from .cases import CASES, PAPER, paper_case
from .controllers import closed_form_t1
from .params import resolve
from .sweep import run_sweep


def paper_table(t_final=150.0, dt=1e-3, dist_joints="all", profile="paper", **ctrl) -> pd.DataFrame:
    """Run all 12 cases (presets x cases A, B, C) on the sweep engine; one row per case.

    ``profile`` and ``ctrl``: controller parameters as in a sweep's ``[base]`` (``sb_margin``,
    ``link_m_feedback``, ...); each case keeps the paper's P, D unless ``ctrl`` sets them.
    """
    definition = {
        "name": "paper",
        "preset": "AAP1",
        "base": dict(ctrl, profile=profile, dist_joints=dist_joints),
        "run": {"dt": dt, "t_final": t_final, "chunk_size": 4},
        "axes": {"preset": {"values": list(PAPER)}, "case": {"values": list(CASES)}},
    }
    df = run_sweep(definition, progress=False)
    extra = [_case_columns(p, c, dt, t_final, profile, ctrl) for p, c in zip(df["preset"], df["case"])]
    for key in ("paper_t1", "q_d_source", "t1_closed_form"):
        df[key] = [e[key] for e in extra]
    df["final_pl_error"] = [r[f"final_q_error_{len(PAPER[r['preset']]['q0'])}"] for _, r in df.iterrows()]
    cols = [
        "preset",
        "case",
        "q_d_source",
        "paper_t1",
        "t1_closed_form",
        "t1",
        "t_switch",
        "n_cycles",
        "n_approach",
        "t_first_entry",
        "t_converged",
        "final_pl_error",
        "final_endpoint_error",
        "max_abs_tau",
        "A_first",
        "status",
    ]
    return df[cols]


def _case_columns(name, case, dt, t_final, profile, ctrl):
    """The paper's t1, where q_d came from, and the closed-form t1 of the case as run (the
    S_a thresholds e1, e2 of ``profile`` unless ``ctrl`` sets them)."""
    c = paper_case(name, case)
    e0 = (c["q0"] - c["q_d"])[:-1]
    p = resolve(len(e0), profile, **{k: v for k, v in ctrl.items() if k in ("e1", "e2")})
    t1 = closed_form_t1(
        e0, c["qd0"][:-1], ctrl.get("P", c["P"]), ctrl.get("D", c["D"]), float(p["e1"]), float(p["e2"]), dt, t_final
    )
    return dict(paper_t1=c["meta"]["paper_t1"], q_d_source=c["meta"]["q_d_source"], t1_closed_form=t1)


def table_markdown(df: pd.DataFrame) -> str:
    """The paper table as Markdown (3 significant digits)."""
    return df.to_markdown(index=False, floatfmt=".3g")
