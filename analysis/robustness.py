"""The robustness benchmark: success against the level of each uncertainty a real arm has
(friction, model error, sensor noise, quantization, delay, control period, torque limit,
motor lag, torque noise, pulses), for the literal method, the robust profile and the shipped
tuned file, in the manner of double_pendulum's robustness benchmark; and the laboratory arm
of ``sweeps/mc_aap1_hardware.toml``.

Every criterion is one sweep per profile through :func:`pmlum_jax.sweep.run_sweep` (so it
runs on Dask unchanged: ``pmlum sweep`` of the same definition), drawn from the
``mc_aap1_robust`` distribution (its random initial angles, PL velocity and +-10 % model
error; its four disturbance levels x 50 draws = 200 rows per level) with the criterion's axis
as a grid. Full mode resumes from ``results/analysis/robustness/``.

    python -m analysis.robustness [--quick] [--out DIR]
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from pmlum_jax.params import MODEL_ERROR_REMEDIES, robust_entries
from pmlum_jax.report import wilson_interval
from pmlum_jax.sweep import read_params, read_toml, run_sweep

from ._common import DOCS, SWEEPS, Timer, fmt, footer, md, out_dir, parser, save, splice, time_in_turns, work_dir

NAME = "robustness"
SAMPLED = {"control_period": 0.01}  # a 100 Hz loop, the fastest at the study's dt = 0.01 s
PROFILES = {  # name -> [base] entries
    "literal": {"profile": "paper"},
    "robust": {"profile": "robust"},
    "tuned": {**read_params(DOCS / "tuning" / "mc_aap1_robust_risk.toml")},  # the risk-aware file
}
# The laboratory arm also runs the robust profile with these entries (label -> [base] entries):
# its two causes of failure, one remedied at a time (docs/method.md §7.9).
HARDWARE_FILE = DOCS / "tuning" / "mc_aap1_hardware.toml"  # its parameter file (set by hand, §7.9)
HARDWARE_PARAMS = read_params(HARDWARE_FILE)
HARDWARE_VARIANTS = {
    "robust, P = 25, D = 10": {"profile": "robust", "P": 25.0, "D": 10.0},
    "docs/tuning/mc_aap1_hardware.toml": HARDWARE_PARAMS,
    "that file, saw = false": {**HARDWARE_PARAMS, **robust_entries(("saw",))},
}
THRESHOLDS = (0.9, 0.5)
HOLD = 20.0  # s: a success is converged and held at least this long before the horizon
DP = "double_pendulum (dfki-ric-underactuated-lab/double_pendulum)"


@dataclasses.dataclass(frozen=True)
class Criterion:
    """One uncertainty swept over ``levels`` (first the negligible one) on ``axes`` (zipped
    when several); ``base``: what else the sweep sets; ``signed``: levels on both sides of
    0, scored on each; ``replaces``: the distribution's axes the criterion's own replace;
    ``dt``: the step, where the study's 0.01 s is too coarse for the friction's slope."""

    key: str
    title: str
    axes: tuple
    levels: tuple
    unit: str
    source: str
    base: dict = dataclasses.field(default_factory=dict)
    signed: bool = False
    replaces: tuple = ()
    dt: float | None = None  # a finer step than the study's, where its friction needs it (loop.STIFF)


ERRORS = (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3)
CRITERIA = (
    Criterion(
        "passive_viscous",
        "Viscous friction of the passive joint",
        ("viscous_3",),
        (0.0, 1e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2),
        "N m s/rad",
        "bearing-only pendulums (Quanser QUBE, IP01/02): 3e-6 to 2.4e-3 N m s/rad",
    ),
    Criterion(
        "passive_coulomb",
        "Coulomb friction of the passive joint",
        ("coulomb_3",),
        (0.0, 1e-4, 3e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.2),
        "N m",
        f"{DP}, data/system_identification: an unpowered geared motor as passive joint, 0.03-0.19 N m",
        dt=0.002,
    ),
    Criterion(
        "active_viscous",
        "Viscous friction of the active joints",
        ("viscous_1", "viscous_2"),
        (0.0, 1e-4, 1e-3, 1e-2, 0.03, 0.1),
        "N m s/rad",
        f"{DP}: identified motor damping of the order of 1e-3 to 1e-2 N m s/rad",
    ),
    Criterion(
        "active_coulomb",
        "Coulomb friction of the active joints",
        ("coulomb_1", "coulomb_2"),
        (0.0, 1e-3, 0.01, 0.03, 0.1, 0.2),
        "N m",
        f"{DP}, data/system_identification: geared motors 0.03-0.19 N m",
        dt=0.005,
    ),
    *(
        Criterion(
            f"model_error_{f}",
            f"Model error of every link's {name} (plant = model x (1 + level))",
            (f"model_error_{f}",),
            ERRORS,
            "-",
            "the Monte Carlo study's +-10 % and beyond; identified parameters of lab arms are within a few %",
            signed=True,
            replaces=("model_error",),
        )
        for f, name in (("m", "mass"), ("L", "length"), ("l", "centre of mass"), ("J", "inertia"))
    ),
    Criterion(
        "angle_noise",
        "Gaussian angle noise (100 Hz loop)",
        ("angle_noise",),
        (0.0, 1e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2),
        "rad",
        f"{DP}, analysis/benchmark.py: measurement noise; a 4096-count encoder's half count is 7.7e-4 rad",
        base=SAMPLED,
    ),
    Criterion(
        "velocity_noise",
        "Gaussian velocity noise (100 Hz loop)",
        ("vel_noise",),
        (0.0, 1e-5, 1e-4, 1e-3, 1e-2, 0.1),
        "rad/s",
        f"{DP}, analysis/benchmark.py: measurement noise on the velocities",
        base=SAMPLED,
    ),
    Criterion(
        "quantization",
        "Encoder quantization, velocities by finite differences (100 Hz loop; 0 = exact angles)",
        ("counts",),
        (0.0, 2.0**20, 2.0**17, 2.0**14, 4096.0, 2048.0, 1024.0),
        "counts/rev",
        "lab encoders 2048-4096 counts per revolution; industrial ones 17 bits (131072) or more",
        base={**SAMPLED, "fd_velocity": True},
    ),
    Criterion(
        "delay",
        "Measurement delay (100 Hz loop)",
        ("delay",),
        (0.0, 1.0, 2.0, 4.0, 8.0),
        "periods of 10 ms",
        "domain randomization draws 0-2 control steps (MuJoCo Playground; Isaac Lab's DelayedPDActuatorCfg)",
        base=SAMPLED,
    ),
    Criterion(
        "control_period",
        "Control period, zero-order hold (0 = continuous)",
        ("control_period",),
        (0.0, 0.01, 0.02, 0.05, 0.1, 0.2),
        "s",
        f"loops of 1 kHz (Franka FCI) to 500 Hz ({DP}, over CAN); here down to 5 Hz",
    ),
    Criterion(
        "torque_limit",
        "Torque limit of the active joints (saturation)",
        ("tau_max",),
        (float("inf"), 4.0, 2.0, 1.0, 0.5, 0.25),
        "N m",
        f"{DP}'s scripts limit their motors to 5-6 N m",
    ),
    Criterion(
        "lag",
        "First-order lag of the motors (100 Hz loop)",
        ("lag",),
        (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2),
        "s",
        f"{DP}, analysis/benchmark.py: torque responsiveness",
        base=SAMPLED,
    ),
    Criterion(
        "torque_noise",
        "Gaussian torque noise per control update (100 Hz loop)",
        ("tau_noise",),
        (0.0, 1e-4, 1e-3, 0.01, 0.03, 0.1),
        "N m",
        f"{DP}, analysis/benchmark.py: torque noise",
        base=SAMPLED,
    ),
    Criterion(
        "pulses",
        "Random torque pulses, 3 per joint, 0.05-0.1 s wide, within 200 s (amplitude)",
        ("pulse_amp",),
        (0.0, 1e-3, 0.01, 0.05, 0.1, 0.5, 0.75),
        "N m",
        f"{DP}, leaderboard sim_parameters.py: 2-3 pulses per joint, 0.05-0.1 s wide, 0.5-0.75 N m",
        base={"pulses": 3, "pulse_width": 0.1, "pulse_window": 200.0},
    ),
)
QUICK = ("passive_coulomb", "delay")  # the criteria of --quick, at their first two levels
# The Coulomb model's velocity scale: the passive joint's friction at three levels, each with
# three scales of its tanh, robust profile, dt 1 ms (the sharpest scale's slope needs it).
SCALES = (0.01, 0.003, 0.001)
SCALE_LEVELS = (1e-5, 3e-5, 1e-4)  # around where the robust profile breaks down (the criterion: 1e-4)


# Remedies (docs/method.md §7.5-7.9): (criterion, remedy, [base] entries without it, with it,
# the controller option that takes the criterion's level row by row, if any), None: the robust
# profile as it is. The model-error remedies are in the robust profile; without
# them is the robust profile of before (its other values spelled out, on the paper profile).
SAW_OFF = robust_entries(("saw",))  # the robust profile without the sawtooth moves of §7.11
NOISE_STOP = {"stop_q": 2e-5, "stop_v": 2e-5}  # the stop rule at twice the noise of 1e-5
OBSERVER = {**NOISE_STOP, "observer_bw": 20.0}
BEFORE = robust_entries(MODEL_ERROR_REMEDIES)
MODEL_REMEDY = "identify, adapt_approach, gain_max = 16, fit_period (in the robust profile)"
REMEDIES = (
    *((f"model_error_{f}", MODEL_REMEDY, BEFORE, None, None) for f in ("m", "L", "l", "J")),
    (
        "passive_coulomb",
        "planning with the PL's friction (pl_coulomb = the level), sawtooth moves",
        None,
        {},
        "pl_coulomb",
    ),
    ("angle_noise", "stop rule at the noise (stop_q = stop_v = 2e-5)", None, NOISE_STOP, None),
    ("velocity_noise", "stop rule at the noise", None, NOISE_STOP, None),
    ("velocity_noise", "state observer (observer_bw = 20) and stop rule at the noise", None, OBSERVER, None),
    ("quantization", "state observer (observer_bw = 20) and stop rule at the noise", None, OBSERVER, None),
    ("delay", "prediction over the delay (predict_delay)", None, {"predict_delay": True}, None),
    ("delay", "prediction over the delay and stop rule at 2e-5", None, {**NOISE_STOP, "predict_delay": True}, None),
    (
        "passive_coulomb",
        "planning with the PL's friction, no sawtooth moves (saw = false)",
        None,
        SAW_OFF,
        "pl_coulomb",
    ),
)
COST_ROWS, COST_STEPS, COST_REPEATS = 512, 1000, 5
REMEDY_MARK = ("<!-- remedies: python -m analysis.robustness -->", "<!-- /remedies -->")


def scale_definition(quick: bool) -> dict:
    c = Criterion("coulomb_scale", "", ("coulomb_3",), SCALE_LEVELS[:1] if quick else SCALE_LEVELS, "N m", "")
    d = definition(c, "robust", quick)
    d["axes"]["coulomb_v"] = {"values": list(SCALES[:2] if quick else SCALES)}
    d["run"]["dt"] = 0.001
    return dict(d, name="robustness_coulomb_scale")


def definition(c: Criterion, profile: str, quick: bool, extra=None, label: str = "") -> dict:
    """The criterion's sweep for ``profile``: the mc_aap1_robust distribution, 50 draws per
    disturbance level, and the criterion's grid (``quick``: one draw, 2 levels, 30 s);
    ``extra``: [base] entries on top (a remedy's), ``label`` the name's suffix."""
    d = read_toml(SWEEPS / "mc_aap1_robust.toml")
    levels = c.levels[:2] if quick else c.levels
    axes = {k: v for k, v in d["axes"].items() if k not in c.replaces}
    for name in c.axes:
        axes[name] = {"values": list(levels)} | ({"zip": "level"} if len(c.axes) > 1 else {})
    base = {**d["base"], **c.base, **PROFILES[profile], **(extra or {})}
    run = dict(d["run"], samples=1 if quick else 50) | ({"t_final": 30.0} if quick else {})
    if c.dt:
        run["dt"] = c.dt
    return dict(d, name=f"robustness_{c.key}_{profile}{label}", base=base, run=run, axes=axes)


def success(df: pd.DataFrame, t_final: float) -> pd.Series:
    """Converged and held at least :data:`HOLD` s: with noise a cycling row can pass through
    the box in the horizon's last steps and end ``converged``; it has not converged."""
    return df["status"].eq("converged") & (df["t_converged"] <= t_final - HOLD)


def by_level(c: Criterion, df: pd.DataFrame, t_final: float = 200.0) -> pd.DataFrame:
    """Success (:func:`success`) per level, Wilson 95 % interval, median t_converged of the
    successes, the rows that end converged only in the last :data:`HOLD` s, and the failure counts."""
    rows = []
    for level in dict.fromkeys(df[c.axes[0]].tolist()):
        g = df[df[c.axes[0]] == level]
        ok = success(g, t_final)
        k, n = int(ok.sum()), len(g)
        lo, hi = wilson_interval(k, n)
        counts = g["status"].value_counts()
        t = g.loc[ok, "t_converged"]
        rows.append(
            {
                "level": level,
                "rows": n,
                "converged": k,
                "rate": k / n,
                "lo": lo,
                "hi": hi,
                "median t_converged": float(t.median()) if len(t) else float("nan"),
                "converged late": int(g["status"].eq("converged").sum()) - k,
                **{s: int(counts.get(s, 0)) for s in ("not_switched", "steering_failed", "timeout", "diverged")},
            }
        )
    return pd.DataFrame(rows)


def breakdown(levels, rates, threshold: float):
    """The first level, from the negligible one outward, at which success falls below
    ``threshold``; None where it never does."""
    for level, rate in zip(levels, rates):
        if rate < threshold:
            return level
    return None


def scores(c: Criterion, table: pd.DataFrame) -> dict:
    """``{(side, threshold): level}``; a signed criterion is scored on each side of 0."""
    sides = {"": table}
    if c.signed:
        zero = table["level"] == 0
        sides = {
            "-": table[zero | (table["level"] < 0)].sort_values("level", ascending=False),
            "+": table[zero | (table["level"] > 0)].sort_values("level"),
        }
    return {(s, th): breakdown(t["level"], t["rate"], th) for s, t in sides.items() for th in THRESHOLDS}


def _toml(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


def _level(x) -> str:
    return "none" if x is None else ("inf" if np.isinf(x) else fmt(x))


def figure(c: Criterion, tables: dict, path):
    """Success with its Wilson band and the median t_converged against the level, one line
    per profile (the levels at equal spacing, as double_pendulum's benchmark plots them)."""
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, t in tables.items():
        x = np.arange(len(t))
        (line,) = a.plot(x, 100 * t["rate"], "o-", label=name)
        a.fill_between(x, 100 * t["lo"], 100 * t["hi"], color=line.get_color(), alpha=0.15)
        b.plot(x, t["median t_converged"], "o-", label=name)
    labels = [_level(v) for v in next(iter(tables.values()))["level"]]
    for ax in (a, b):
        ax.set_xticks(np.arange(len(labels)), labels, rotation=30)
        ax.set_xlabel(f"level [{c.unit}]")
        ax.grid(alpha=0.3)
    for th in THRESHOLDS:
        a.axhline(100 * th, color="grey", lw=0.8, ls=":")
    a.set_ylim(-3, 103)
    a.set_ylabel("converged and held [%]")
    b.set_ylabel("median t_converged [s]")
    a.legend(fontsize=8)
    fig.suptitle(c.title, fontsize=10)
    fig.tight_layout()
    return save(fig, path)


def hardware_definition(name: str, entries: dict, quick: bool) -> dict:
    """The laboratory arm's sweep with the ``[base]`` ``entries`` (its checkpoint: ``hardware_<name>``)."""
    d = read_toml(SWEEPS / "mc_aap1_hardware.toml")
    d["base"] = dict(d["base"], **entries)
    d["name"] = f"hardware_{name}"
    if quick:
        d["run"] = dict(d["run"], samples=1, t_final=5.0)
    return d


def main(argv=None) -> dict:
    a = parser(__doc__).parse_args(argv)
    out, timer = out_dir(a), Timer()
    work = work_dir(a, out, NAME)
    figs = out / NAME
    figs.mkdir(parents=True, exist_ok=True)
    criteria = [c for c in CRITERIA if not a.quick or c.key in QUICK]
    tables, frames = {}, {}
    for c in criteria:
        for p in PROFILES:
            d = definition(c, p, a.quick)
            df = run_sweep(d, out=None if work is None else work / d["name"], progress=not a.quick)
            frames[(c.key, p)] = df
            tables[(c.key, p)] = by_level(c, df, d["run"]["t_final"])
    d = scale_definition(a.quick)
    scale = run_sweep(d, out=None if work is None else work / d["name"], progress=not a.quick)
    hardware = {}
    for i, (p, entries) in enumerate({**PROFILES, **HARDWARE_VARIANTS}.items()):
        d = hardware_definition(p if p in PROFILES else f"variant{i - len(PROFILES)}", entries, a.quick)
        hardware[p] = run_sweep(d, out=None if work is None else work / d["name"], progress=not a.quick)
    long = pd.concat([t.assign(criterion=k, profile=p) for (k, p), t in tables.items()], ignore_index=True)
    long.to_csv(figs / "success_by_level.csv", index=False)
    remedies = run_remedies(criteria, tables, a.quick, work)
    pd.concat([r.pop("long") for r in remedies], ignore_index=True).to_csv(figs / "remedies.csv", index=False)
    lines = page(criteria, tables, hardware, figs, a.quick) + remedy_section(remedies) + scale_section(scale)
    (out / f"{NAME}.md").write_text("\n".join(lines + footer(NAME, a.quick, timer())))
    method = out / "method.md"
    if method.exists():  # the remedies' rows of docs/method.md §7.9
        section = "\n".join([REMEDY_MARK[0], md(remedy_table(remedies)), REMEDY_MARK[1]])
        method.write_text(splice(method.read_text(), REMEDY_MARK, section))
    return {"tables": tables, "frames": frames, "hardware": hardware}


def page(criteria, tables, hardware, figs, quick) -> list[str]:
    lines = [
        "# Robustness: what a real arm adds",
        "",
        "Success (every joint converged into the Monte Carlo study's tolerance box, 5 mrad and 5 mrad/s, and",
        f"held there to the 200 s horizon, for at least the last {HOLD:g} s: with noise a row that keeps cycling",
        "can pass through the box in the last steps and end `converged`; those rows are counted as failures",
        "and in the CSV's `converged late`) against the level of each uncertainty of docs/options.md, for the",
        'literal method (`profile = "paper"`), the robust profile and the shipped tuned file',
        "(the risk-aware `docs/tuning/mc_aap1_robust_risk.toml`, tuned on the ideal loop with the model",
        "error widened to +-0.3; the mean-tuned file trades the margin away: docs/tuning.md). Each level",
        "holds 200 rows drawn from",
        "the Monte Carlo study's distribution (`sweeps/mc_aap1_robust.toml`: random initial angles and PL",
        "velocity, 4 disturbance levels x 50 draws, +-10 % model error), the same rows at every level and",
        "for every profile; every criterion is one `pmlum sweep` per profile. The 95 % intervals are",
        "Wilson's. The sampled criteria run a 100 Hz loop (`control_period = 0.01`, the study's step); a",
        "1 kHz loop is the laboratory arm's, below.",
        "",
        "## Breakdown levels",
        "",
        "The first level, from the negligible one outward, at which success falls below 90 % and below",
        "50 % (none: not within the levels tried; a model error is scored on each side of 0).",
        "",
    ]
    rows = []
    for c in criteria:
        s = {p: scores(c, tables[(c.key, p)]) for p in PROFILES}
        for side in ("-", "+") if c.signed else ("",):
            row = {"criterion": c.key + (f" ({side})" if side else ""), "unit": c.unit}
            for p in PROFILES:
                row[p] = " / ".join(_level(s[p][(side, th)]) for th in THRESHOLDS)
            rows.append(row)
    lines += [md(pd.DataFrame(rows)), "", "Each cell: below 90 % / below 50 %.", ""]
    lines += ["## Criteria", ""]
    for c in criteria:
        t = {p: tables[(c.key, p)] for p in PROFILES}
        figure(c, t, figs / f"{c.key}.png")
        lines += [
            f"### {c.title}",
            "",
            f"Axes {', '.join(f'`{x}`' for x in c.axes)}. Source of the levels: {c.source}.",
        ]
        if c.base:
            lines += ["", "Also set: " + ", ".join(f"`{k} = {_toml(v)}`" for k, v in c.base.items()) + "."]
        lines += ["", f"![{c.key}]({NAME}/{c.key}.png)", ""]
        rows = []
        for i, level in enumerate(t["robust"]["level"]):
            row = {f"level [{c.unit}]": _level(level)}
            for p, tp in t.items():
                r = tp.iloc[i]
                row[p] = f"{100 * r['rate']:.1f} % [{100 * r['lo']:.0f}-{100 * r['hi']:.0f}]"
                row[f"{p} t_conv"] = fmt(r["median t_converged"])
            rows.append(row)
        lines += [md(pd.DataFrame(rows)), ""]
    lines += hardware_section(hardware)
    return lines


def run_remedies(criteria, tables, quick: bool, work) -> list[dict]:
    """Each remedy of :data:`REMEDIES` whose criterion ran: success by level without and with
    it (the same rows), and its cost (:func:`cost`)."""
    by_key = {c.key: c for c in criteria}
    out = []
    for i, (key, label, without, with_, follow) in enumerate(REMEDIES):
        if key not in by_key:
            continue
        c, t = by_key[key], {}
        defs = {}
        for side, extra in (("without", without), ("with", with_)):
            if extra is None:
                t[side], defs[side] = tables[(key, "robust")], definition(c, "robust", quick)
                continue
            d = remedy_definition(c, i, side, extra, follow if side == "with" else None, quick)
            df = run_sweep(d, out=None if work is None else work / d["name"], progress=not quick)
            t[side], defs[side] = by_level(c, df, d["run"]["t_final"]), d
        rates = cost(defs["without"], defs["with"], quick)
        long = pd.concat([t[s].assign(side=s) for s in t], ignore_index=True).assign(criterion=key, remedy=label)
        out.append(dict(criterion=c, label=label, tables=t, rates=rates, long=long))
    return out


def remedy_definition(c: Criterion, i: int, side: str, extra: dict, follow, quick: bool) -> dict:
    """The criterion's sweep for remedy ``i`` of :data:`REMEDIES` (``side``: without or with
    it): the robust profile and ``extra``; ``follow``: a controller option zipped to the
    criterion's axis, so that it takes the level row by row."""
    d = definition(c, "robust", quick, extra, f"_remedy{i}_{side}")
    if follow is not None:
        for name in (c.axes[0], follow):
            d["axes"][name] = {"values": d["axes"][c.axes[0]]["values"], "zip": "level"}
    return d


def cost(without: dict, with_: dict, quick: bool) -> tuple:
    """Trajectory-steps/s of the two sweeps' first :data:`COST_ROWS` rows over :data:`COST_STEPS`
    steps, the median of :data:`COST_REPEATS` rounds timed in turns (compiled first; in this process)."""
    steps, repeats = (50, 1) if quick else (COST_STEPS, COST_REPEATS)
    runs = time_in_turns({"without": without, "with": with_}, COST_ROWS, steps, repeats)
    return tuple(float(np.median(runs[side][1])) for side in ("without", "with"))


def remedy_table(remedies: list) -> pd.DataFrame:
    """One row per remedy (and side of a signed criterion): its breakdown levels without and
    with it, its cost."""
    rows = []
    for r in remedies:
        c, t = r["criterion"], r["tables"]
        s = {side: scores(c, tab) for side, tab in t.items()}
        for sd in ("-", "+") if c.signed else ("",):
            rows.append(
                {
                    "criterion": c.key + (f" ({sd})" if sd else ""),
                    "remedy": r["label"],
                    "without: 90 % / 50 %": " / ".join(_level(s["without"][(sd, th)]) for th in THRESHOLDS),
                    "with: 90 % / 50 %": " / ".join(_level(s["with"][(sd, th)]) for th in THRESHOLDS),
                    "traj-steps/s without / with": f"{r['rates'][0]:.3g} / {r['rates'][1]:.3g}",
                }
            )
    return pd.DataFrame(rows)


def remedy_section(remedies: list) -> list[str]:
    """The remedies' breakdown levels without and with each, success per level, cost."""
    lines = [
        "## Remedies",
        "",
        "Each remedy of docs/method.md §7.5-7.8 on its criterion's rows, against the robust profile without it",
        "(for the model error: the robust profile before these remedies joined it). The breakdown levels as",
        f"above; the cost is the rate of the criterion's first {COST_ROWS} rows over {COST_STEPS} steps",
        f"(median of {COST_REPEATS} interleaved rounds, this machine, this run).",
        "",
        md(remedy_table(remedies)),
        "",
        "Success per level, without -> with:",
        "",
    ]
    for r in remedies:
        t = r["tables"]
        cells = [
            f"{_level(lv)}: {100 * a:.1f} -> {100 * b:.1f}"
            for lv, a, b in zip(t["without"]["level"], t["without"]["rate"], t["with"]["rate"])
        ]
        lines.append(f"- `{r['criterion'].key}`, {r['label']}: " + "; ".join(cells) + " %.")
    return lines + ["", f"The table: [remedies.csv]({NAME}/remedies.csv).", ""]


def scale_section(df: pd.DataFrame) -> list[str]:
    """Success of the robust profile by passive-joint Coulomb level and the tanh's velocity scale."""
    rows = []
    for level, g in df.groupby("coulomb_3"):
        row = {"coulomb_3 [N m]": fmt(level)}
        for v, h in g.groupby("coulomb_v"):
            k, n = int(success(h, 200.0).sum()), len(h)
            lo, hi = wilson_interval(k, n)
            row[f"coulomb_v = {fmt(v)} rad/s"] = f"{100 * k / n:.1f} % [{100 * lo:.0f}-{100 * hi:.0f}]"
        rows.append(row)
    return [
        "## The Coulomb model: what its velocity scale changes",
        "",
        "Coulomb friction is `coulomb tanh(qd / coulomb_v)`: below `coulomb_v` it acts like a viscous",
        "friction of slope `coulomb / coulomb_v`, so a link coasts to rest instead of sticking, and a",
        "smaller scale is closer to stick-slip (double_pendulum regularises with `atan(100 qd)`, a scale",
        "of 0.01 rad/s; the PL drifts at about 0.05 rad/s). The robust profile, passive-joint Coulomb",
        "friction at three levels and three scales, the same 200 rows each, dt = 1 ms:",
        "",
        md(pd.DataFrame(rows)),
        "",
    ]


def hardware_section(hardware: dict) -> list[str]:
    raw = read_toml(SWEEPS / "mc_aap1_hardware.toml")
    lines = [
        "## The laboratory arm: `sweeps/mc_aap1_hardware.toml`",
        "",
        "Every uncertainty at a level argued in the file's comments, together: "
        + ", ".join(f"`{k} = {_toml(v)}`" for k, v in raw["base"].items() if k not in ("profile", "dist_joints"))
        + "; axes "
        + ", ".join(f"`{k}`" for k in raw["axes"])
        + ".",
        "",
    ]
    rows = []
    for p, df in hardware.items():
        k, n = int(success(df, raw["run"]["t_final"]).sum()), len(df)
        lo, hi = wilson_interval(k, n)
        counts, t1 = df["status"].value_counts(), df["t1"].to_numpy(float)
        rows.append(
            {
                "profile": p,
                "rows": n,
                "converged and held": f"{100 * k / n:.1f} % [{100 * lo:.0f}-{100 * hi:.0f}]",
                **{s: int(counts.get(s, 0)) for s in ("not_switched", "steering_failed", "timeout", "diverged")},
                "S_a reached (t1 finite)": int(np.isfinite(t1).sum()),
                "S_a first, median [s]": fmt(np.median(t1[np.isfinite(t1)]) if np.isfinite(t1).any() else None),
            }
        )
    lines += [
        md(pd.DataFrame(rows)),
        "",
        "The rows after the three profiles: the robust profile with stiffer stage-1 gains (`P = 25`, `D = 10`), "
        "against the hunting of the active joints' Coulomb friction and the observer; the parameter file "
        "`docs/tuning/mc_aap1_hardware.toml` (for `--params`: "
        + ", ".join(f"`{k} = {_toml(v)}`" for k, v in HARDWARE_PARAMS.items() if k != "profile")
        + "), whose planned PL friction lets the sawtooth moves of docs/method.md §7.11 position the PL; "
        "the same without them (`saw = false`).",
        "",
    ]
    return lines


if __name__ == "__main__":
    main()
