"""One declaration per controller parameter, and the profiles (docs/method.md §6-7).

Each :class:`Param` states a parameter once: name, default, bounds, unit, a one-line doc and
its value under the ``robust`` profile. From this table come :class:`ControlParams` (the
pytree the controllers read), the validation of the Python API (:func:`resolve`), the
sweep schema (base keys and axes, range checks of whole columns by :func:`check_values`),
the command-line flags and the README's option table (:func:`option_table`). Adding a
controller option is one entry here plus the controller math.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import UserError

PROFILES = ("paper", "robust")


class Param(NamedTuple):
    """Declaration of one controller parameter.

    kind: ``float`` (a scalar), ``int`` (a whole number), ``gains`` (one value per active
    link; a scalar broadcasts), ``joints`` (one value per joint, the passive one included) or
    ``switch`` (off/on, stored as 0.0/1.0). ``lo``/``hi`` bound the value (``None``:
    unbounded), open where ``lo_open``/``hi_open``; ``inf`` allowed only if ``allow_inf``;
    ``off``: a value accepted outside the bounds, meaning "off" (e.g. 0 encoder counts).
    ``robust``: the value under ``profile = "robust"`` (``None``: the default).
    """

    name: str
    default: object
    unit: str
    doc: str
    kind: str = "float"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    allow_inf: bool = False
    robust: object = None
    off: float | None = None

    @property
    def flag(self) -> str:
        """The command-line flag, e.g. ``--sb-margin``, ``--a-max`` (one-letter gains: ``--P``)."""
        return "--" + (self.name if len(self.name) == 1 else self.name.lower().replace("_", "-"))

    def value(self, profile: str):
        return self.default if profile == "paper" or self.robust is None else self.robust

    def accepted(self) -> str:
        """The accepted range in words, e.g. ``in [0, 1)`` or ``> 0``."""
        if self.kind == "switch":
            return "true or false"
        whole = "a whole number " if self.kind == "int" else ""
        off = f"{self.off:g} (off) or " if self.off is not None else ""
        if self.lo is not None and self.hi is not None:
            lo, hi = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
            return f"{off}{whole}in {lo}{self.lo:g}, {self.hi:g}{hi}"
        if self.lo is not None:
            inf = " (inf allowed)" if self.allow_inf else ""
            return f"{off}{whole}{'>' if self.lo_open else '>='} {self.lo:g}{inf}"
        return "finite"

    @property
    def per_joint(self) -> bool:
        """One value per active link (``gains``) or per joint (``joints``)."""
        return self.kind in ("gains", "joints")


def _p(*args, **kw) -> Param:
    return Param(*args, **kw)


CONTROL = (
    _p(
        "P",
        1.0,
        "1/s^2",
        "stage-1 stiffness gain(s), one value or one per active link (eq. 16)",
        "gains",
        0,
        lo_open=True,
    ),
    _p("D", 1.8, "1/s", "stage-1 damping gain(s) (eq. 16)", "gains", 0, lo_open=True),
    _p(
        "eta1",
        0.5,
        "",
        "PL angle convergence coefficient per cycle (eqs. 39, 41)",
        lo=0,
        hi=1,
        hi_open=True,
        robust=0.7,
    ),
    _p(
        "eta2",
        0.5,
        "",
        "PL velocity convergence coefficient per cycle (eqs. 40, 43)",
        lo=0,
        hi=1,
        hi_open=True,
        robust=0.7,
    ),
    _p("e1", 1e-4, "rad", "S_a angle threshold (eq. 21)", lo=0, lo_open=True, robust=1e-3),
    _p("e2", 1e-4, "rad/s", "S_a velocity threshold (eq. 21)", lo=0, lo_open=True, robust=1e-3),
    _p("tol_q", 1e-3, "rad", "success tolerance on every joint angle", lo=0, lo_open=True),
    _p("tol_v", 1e-3, "rad/s", "success tolerance on every joint velocity", lo=0, lo_open=True),
    _p(
        "stop_q",
        1e-6,
        "rad",
        "steering stops at a cycle end with the PL this close to q2d ... (§7.1)",
        lo=0,
        lo_open=True,
    ),
    _p("stop_v", 1e-6, "rad/s", "... and this slow: 'at rest' of Algorithm 2 (§7.1)", lo=0, lo_open=True),
    _p(
        "sb_margin",
        0.0,
        "",
        "switch only this fraction of the way from the S_b edge to q2d (§6)",
        lo=0,
        hi=1,
        hi_open=True,
        robust=0.5,
    ),
    _p(
        "A_max",
        float("inf"),
        "rad/s^2",
        "cap on every cycle's amplitude A (§6)",
        lo=0,
        lo_open=True,
        allow_inf=True,
        robust=10.0,
    ),
    _p(
        "link_m_feedback",
        False,
        "",
        "PD feedback of link m around its planned path in stage 2 (§6)",
        "switch",
        robust=True,
    ),
    _p(
        "period_correction",
        False,
        "",
        "eq. 41 with the mean (1 + eta2) v0 / 2 of the cycle's velocity (§6)",
        "switch",
        robust=True,
    ),
    _p("approach", False, "", "bring the PL into S_b with approach cycles of link m (§7.2)", "switch", robust=True),
    _p("approach_v", 0.05, "rad/s", "PL speed the approach cycles aim for (§7.2)", lo=0, lo_open=True),
    _p("approach_T", 2.0, "s", "period of an approach cycle (§7.2)", lo=0, lo_open=True),
    _p(
        "approach_wait", 30.0, "s", "longest drift into S_b (or to q2d inside it) waited for (§7.2)", lo=0, lo_open=True
    ),
    _p(
        "settled",
        False,
        "",
        "judge the PL by the state it will have once the links are at rest at their targets (first order, §7.5)",
        "switch",
        robust=True,
    ),
    _p(
        "adapt",
        False,
        "",
        "learn the ratio of measured to predicted velocity change of a cycle (eq. 36) "
        "and scale the next amplitude by it (§7.5)",
        "switch",
        robust=True,
    ),
    _p(
        "adapt_approach",
        False,
        "",
        "approach cycles design their amplitude with the learned gain and update it too (§7.5)",
        "switch",
        robust=True,
    ),
    _p(
        "identify",
        False,
        "",
        "identify the arm's inertia coefficients online (least squares on every link's momentum balance) "
        "and control with them: the PFL, N and the settled PL state; continuous control only (§7.10)",
        "switch",
        robust=True,
    ),
    _p(
        "pl_coulomb",
        0.0,
        "N m",
        "Coulomb friction of the passive joint the controller assumes: approach speeds, the switch, "
        "the cycles and the stop rule plan with the PL's coasting against it; 0 = a frictionless PL (§7.8)",
        lo=0,
    ),
    _p(
        "pl_coulomb_v",
        0.01,
        "rad/s",
        "velocity scale of that friction, cf tanh(qd / pl_coulomb_v) (§7.8)",
        lo=0,
        lo_open=True,
    ),
    _p(
        "fit_period",
        False,
        "",
        "a steering cycle whose amplitude (eq. 43) exceeds A_max is lengthened until it fits, "
        "the PL kept short of q2d (§7.6)",
        "switch",
        robust=True,
    ),
    _p(
        "saw",
        False,
        "",
        "with pl_coulomb: a PL at rest near q2d is positioned by sawtooth moves of link m, slow out "
        "(the PL's friction carries it along) and fast back (it slips by M_pm / M_pp of the move) (§7.11)",
        "switch",
        robust=True,
    ),
    _p(
        "saw_Ts",
        4.0,
        "s",
        "slow phase of a sawtooth move, at least 10 creep times pl_coulomb_v M_pp / pl_coulomb (§7.11)",
        lo=0,
        lo_open=True,
    ),
    _p("saw_Tf", 0.1, "s", "fast phase of a sawtooth move (§7.11)", lo=0, lo_open=True),
    _p("saw_reach", 0.5, "rad", "a PL at rest at most this far from q2d is positioned by sawtooth moves (§7.11)", lo=0),
    _p("saw_max", 0.05, "rad", "largest move of link m in one sawtooth (§7.11)", lo=0, lo_open=True),
    _p("saw_v", 1e-4, "rad/s", "a PL this slow counts as at rest for a sawtooth move (§7.11)", lo=0, lo_open=True),
    _p(
        "saw_tol",
        0.5,
        "",
        "with saw, a PL whose point of rest is within saw_tol tol_q of q2d is done; it leaves DONE "
        "when its angle is beyond (1 + saw_tol) tol_q / 2 (§7.11)",
        lo=0,
        lo_open=True,
        hi=1,
    ),
    _p("gain_max", 4.0, "", "the learned gain stays within [1 / gain_max, gain_max] (§7.5)", lo=1, robust=16.0),
    _p(
        "dob_tau",
        0.0,
        "s",
        "time constant of the disturbance observer on the active joints; 0 = off (§7.3)",
        lo=0,
        robust=0.5,
    ),
)
BY_NAME = {p.name: p for p in CONTROL}
SCALARS = tuple(p.name for p in CONTROL if p.kind != "gains")
MODEL_ERROR_REMEDIES = (
    "adapt_approach",
    "gain_max",
    "fit_period",
    "identify",
)  # in the robust profile since §7.5-7.6, §7.10


def robust_entries(leave_out=()) -> dict:
    """The robust profile as [base] entries on the paper profile, the remedies named in
    ``leave_out`` at their (paper) defaults: e.g. the robust profile before
    :data:`MODEL_ERROR_REMEDIES` joined it."""
    on = {p.name: p.default if p.name in leave_out else p.robust for p in CONTROL if p.robust is not None}
    return {"profile": "paper", **on}


ControlParams = NamedTuple("ControlParams", [(p.name, object) for p in CONTROL])
ControlParams.__doc__ = (
    "Controller parameters of one trajectory, all arrays so a sweep can vary them "
    "(declared in :data:`CONTROL`): " + ", ".join(p.name for p in CONTROL) + "."
)


def check_value(name: str, value, m: int | None = None) -> np.ndarray:
    """``value`` of controller parameter ``name`` validated: a float array, shape (m,) for gains.

    Raises :class:`UserError` naming the parameter and the accepted values.
    """
    return check_param(BY_NAME[name], value, m)


def check_param(p: Param, value, m: int | None = None) -> np.ndarray:
    """``value`` of the declaration ``p`` validated (any table of declarations): a float
    array, shape (m,) for gains and (m + 1,) for joints. Raises :class:`UserError`."""
    name = p.name
    if p.kind == "switch":
        if isinstance(value, (bool, np.bool_)) or value in (0, 1):
            return np.asarray(float(bool(value)))
        raise UserError(f"'{name}' must be true or false, got {value!r}")
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f"'{name}' must be a number{'s' if p.kind == 'gains' else ''}, got {value!r}") from None
    if p.per_joint:
        k, what = (m, "active link") if p.kind == "gains" else (m + 1, "joint")
        if a.size == 1:
            a = np.full(k, float(a.ravel()[0]))
        if a.shape != (k,):
            raise UserError(f"'{name}' must have 1 or {k} entries (one per {what}), got {a.size}")
    elif a.ndim:
        raise UserError(f"'{name}' must be one number, got {value!r}")
    check_column(p, a)
    return a


def check_values(name: str, a) -> None:
    """Range check of any array of values of controller parameter ``name`` (a sweep column included)."""
    check_column(BY_NAME[name], a)


def check_column(p: Param, a) -> None:
    """Range check of any array of values of the declaration ``p``."""
    a = np.asarray(a, dtype=float)
    if p.kind == "switch":
        return
    bad = np.isnan(a) | (np.isinf(a) & (not p.allow_inf or a < 0))
    if p.lo is not None:
        bad |= (a <= p.lo) if p.lo_open else (a < p.lo)
    if p.hi is not None:
        bad |= (a >= p.hi) if p.hi_open else (a > p.hi)
    if p.kind == "int":
        bad |= np.isfinite(a) & (a != np.round(a))
    if p.off is not None:
        bad &= a != p.off
    if np.any(bad):
        got = a[bad].ravel()[0]
        raise UserError(f"'{p.name}' must be {p.accepted()}, got {got:g}")


def resolve(m: int, profile: str = "paper", **given) -> dict:
    """Validated values of every parameter: the profile's, overridden by ``given``.

    A remedy switch that ``profile`` turns on cannot be switched off (a contradiction:
    choose ``profile = "paper"`` and switch remedies on one by one instead).
    """
    profile = check_profile(profile)
    refuse_unknown(given, BY_NAME, "controller parameter")
    out = {}
    for p in CONTROL:
        value = given.get(p.name)
        if value is None:
            value = p.value(profile)
        elif p.kind == "switch" and p.value(profile) and not value:
            raise UserError(
                f"'{p.name}' = false contradicts profile '{profile}', which turns it on; "
                f"use profile 'paper' to pick remedies one by one"
            )
        out[p.name] = check_value(p.name, value, m)
    return out


def config_type(name: str, options: tuple, doc: str):
    """The pytree (a NamedTuple of arrays) of one stage's options, a field per declaration:
    the stage's config, as Isaac Lab's ``NoiseCfg`` and ``ActuatorCfg`` are."""
    cls = NamedTuple(name, [(p.name, object) for p in options])
    cls.__doc__ = f"{doc} Fields: " + ", ".join(f"{p.name} [{p.unit or '-'}]" for p in options) + "."
    return cls


def refuse_unknown(given, names, what: str) -> None:
    """A one-line :class:`UserError` for the first key of ``given`` not in ``names``."""
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise UserError(f"unknown {what} '{unknown[0]}'; accepted: {', '.join(names)}")


def check_profile(profile) -> str:
    if profile not in PROFILES:
        raise UserError(f"unknown profile {profile!r}; accepted: {', '.join(PROFILES)}")
    return profile


def option_table() -> str:
    """The README's option table, in Markdown, from :data:`CONTROL`."""

    def fmt(v):
        return ("on" if v else "off") if isinstance(v, bool) else f"{v:g}"

    rows = ["| option | unit | paper | robust | accepted | what it does |", "|---|---|---|---|---|---|"]
    for p in CONTROL:
        rows.append(
            f"| `{p.name}` | {p.unit or '-'} | {fmt(p.default)} | {fmt(p.value('robust'))} | {p.accepted()} | {p.doc} |"
        )
    return "\n".join(rows)
