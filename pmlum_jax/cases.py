"""The paper's twelve experiments (Section 4; docs/method.md §5), with their ambiguities as options.

Defaults are the paper's literal reading: initial angles and case B's velocity with the signs
as printed (all +), case C's disturbance on every joint. AAAP2's printed q_d does not reach
its stated target under any sign pattern, so its q_d is solved by IK (seed 0) for the target.
"""

from __future__ import annotations

import functools

import numpy as np

from .ik import solve_ik
from .model import preset

CASES = ("A", "B", "C")

# preset -> initial angles (signs lost), target endpoint, target angles (None: solve IK),
# and per case (P, D, the paper's t1).
PAPER = {
    "AAP1": dict(
        q0=(0.7, 0.6, 0.8),
        target=(0.4, 0.7),
        q_d=(1.4290, -1.0792, -1.8458),
        cases={"A": (1.01, 1.775, 7.14), "B": (1.1, 1.545, 8.57), "C": (0.98, 2.04, 7.38)},
    ),
    "AAP2": dict(
        q0=(0.5, 0.4, 1.0),
        target=(0.4, 0.7),
        q_d=(0.9660, 0.5532, -1.8507),
        cases={"A": (1.535, 2.5, 7.62), "B": (1.52, 2.30, 7.05), "C": (1.59, 2.58, 6.98)},
    ),
    "AAAP1": dict(
        q0=(0.9, 0.1, 0.7, 0.1),
        target=(1.0, 1.5),
        q_d=(2.4211, -0.8940, -1.9017, 0.5462),
        cases={"A": (1.0, 1.8, 6.79), "B": (1.14, 1.783, 6.42), "C": (0.99, 1.795, 7.01)},
    ),
    "AAAP2": dict(
        q0=(0.3, 1.0, 0.7, 0.1),
        target=(1.0, 1.5),
        q_d=None,
        cases={"A": (1.03, 1.79, 6.57), "B": (1.20, 1.715, 8.03), "C": (0.965, 1.69, 8.27)},
    ),
}
CASE_B_VELOCITY = 0.01  # rad/s on the passive link
CASE_C_TORQUE = 0.002  # N m
DIST_JOINTS = ("all", "active", "passive")


def disturbance_vector(n: int, level: float, joints="all") -> np.ndarray:
    """Torque vector with ``level`` on ``joints``: 'all', 'active', 'passive' or 1-based indices."""
    d = np.zeros(n)
    if isinstance(joints, str):
        if joints not in DIST_JOINTS:
            raise ValueError(
                f"'dist_joints' must be one of {', '.join(DIST_JOINTS)} or a list of "
                f"1-based joint indices, got '{joints}'"
            )
        idx = {"all": range(n), "active": range(n - 1), "passive": [n - 1]}[joints]
    else:
        try:
            idx = [int(j) - 1 for j in np.atleast_1d(joints)]
        except (TypeError, ValueError):
            raise ValueError(
                f"'dist_joints' must be all, active, passive or 1-based joint indices, got {joints!r}"
            ) from None
        if any(i < 0 or i >= n for i in idx):
            raise ValueError(f"'dist_joints' indices must be in 1..{n}, got {np.atleast_1d(joints).tolist()}")
    d[list(idx)] = level
    return d


@functools.lru_cache(maxsize=None)
def _ik_target_angles(name: str) -> np.ndarray:
    """Target angles by DE IK (seed 0) for a preset whose printed q_d is unusable (AAAP2)."""
    q = solve_ik(preset(name), PAPER[name]["target"], seed=0).q
    q.setflags(write=False)
    return q


def paper_case(name: str, case: str, *, q0_signs=None, vel_sign: float = 1.0, dist_joints="all") -> dict:
    """Keyword arguments of :func:`make_scenario` for one paper experiment, plus metadata.

    Returns a dict with ``arm``, ``q0``, ``qd0``, ``q_d``, ``P``, ``D``, ``dist`` (the
    scenario's inputs) and ``meta`` (preset, case, target, the paper's t1, how q_d was got).
    """
    key = str(name).upper()
    if key not in PAPER:
        raise ValueError(f"unknown preset '{name}'; accepted: {', '.join(PAPER)}")
    case = str(case).upper()
    if case not in CASES:
        raise ValueError(f"unknown case '{case}'; accepted: {', '.join(CASES)}")
    spec, arm = PAPER[key], preset(key)
    n = len(spec["q0"])
    signs = np.ones(n) if q0_signs is None else np.asarray(q0_signs, dtype=float)
    if signs.shape != (n,) or not np.all(np.abs(signs) == 1):
        raise ValueError(f"'q0_signs' must be {n} values of +1 or -1, got {np.ravel(signs).tolist()}")
    if vel_sign not in (1, -1):
        raise ValueError(f"'vel_sign' must be +1 or -1, got {vel_sign!r}")
    if spec["q_d"] is None:
        q_d, q_d_source = _ik_target_angles(key), "IK (seed 0)"
    else:
        q_d, q_d_source = np.asarray(spec["q_d"]), "paper"
    P, D, t1 = spec["cases"][case]
    qd0 = np.zeros(n)
    if case == "B":
        qd0[-1] = vel_sign * CASE_B_VELOCITY
    dist = disturbance_vector(n, CASE_C_TORQUE if case == "C" else 0.0, dist_joints)
    return dict(
        arm=arm,
        q0=signs * np.asarray(spec["q0"]),
        qd0=qd0,
        q_d=q_d,
        P=P,
        D=D,
        dist=dist,
        meta=dict(preset=key, case=case, target=list(spec["target"]), paper_t1=t1, q_d_source=q_d_source),
    )
