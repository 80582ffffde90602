"""Sweep definitions: the TOML schema, its validation and the typed, frozen definition.

A definition (see ``sweeps/*.toml`` and the README) names the arm (a paper preset or explicit
links), a base case (``[base]``: scenario keys and every controller parameter of
:data:`pmlum_jax.params.CONTROL`, ``profile`` included), the run settings and the **axes**:
grids (``values`` or ``linspace``, combined as a Cartesian product, or zipped within a ``zip``
group), random draws (``uniform`` or ``normal`` with optional bounds, ``samples`` draws per grid
point) and the categorical ``preset``, ``case`` and ``profile``. :func:`load_definition` checks
everything before any computation and returns a :class:`SweepDefinition`, which builds its rows
and base scenarios once.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import tomllib

from ..draws import MAX_STD
from ..errors import UserError
from ..loop import HARDWARE, is_off
from ..model import PRESETS, Arm
from ..params import SCALARS, check_profile
from ..simulation import n_steps_for
from .keys import ARM_FIELDS, CATEGORICAL, HW_KEYS, PARAM_KEYS, SWITCH_NAMES, hw_option
from .rows import base_keys, build_rows, check_rows, make_base_scenario

TOP_KEYS = ("name", "seed", "preset", "arm", "case", "base", "run", "axes")
RUN_KEYS = {"dt": 0.01, "t_final": 150.0, "chunk_size": 1024, "samples": 1, "float32": False}
SCENARIO_KEYS = (
    "q0",
    "qd0",
    "q_d",
    "target",
    "ik_seed",
    "dist",
    "dist_joints",
    "dist_t0",
    "steer_start",
    "q0_signs",
    "vel_sign",
)
BASE_KEYS = SCENARIO_KEYS + PARAM_KEYS + HW_KEYS
AXIS_KINDS = ("values", "linspace", "uniform", "normal")


@dataclasses.dataclass(frozen=True)
class Axis:
    """One validated axis: ``grid`` (``values``, optionally ``zip``), ``uniform`` (``low``,
    ``high``) or ``normal`` (``mean``, ``std``, bounds ``low``, ``high``)."""

    kind: str
    values: tuple = ()
    low: float = 0.0
    high: float = 0.0
    mean: float = 0.0
    std: float = 1.0
    zip: str | None = None

    def to_dict(self) -> dict:
        keys = {"grid": ("values", "zip"), "uniform": ("low", "high"), "normal": ("mean", "std", "low", "high")}
        out = {"kind": self.kind}
        for k in keys[self.kind]:
            v = getattr(self, k)
            if v is not None:
                out[k] = list(v) if k == "values" else v
        return out


# The most steps a run may take: 250 x the longest horizon of the studies (400 s at dt = 1 ms),
# about 40 s for one row and 1.5 h for a chunk of 1024 at the README's rates (150 000 steps in
# 0.059 s alone, 1.88e7 trajectory-steps/s in batches); inside the int32 range of a step count,
# and the scan's step index (8 B a step) stays under 1 GB.
MAX_STEPS = 10**8


def bounded_steps(t_final, dt) -> int:
    """The step count of a horizon (:func:`~pmlum_jax.simulation.n_steps_for`), refusing more
    than :data:`MAX_STEPS` (one line naming ``t_final`` and ``dt``)."""
    n = n_steps_for(t_final, dt)
    if n > MAX_STEPS:
        raise UserError(
            f"'t_final' = {t_final:g} s at 'dt' = {dt:g} s makes {n:.3g} steps, more than the {MAX_STEPS:.0e} "
            f"a run may take; use a shorter 't_final' or a larger 'dt'"
        )
    return n


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """``[run]``: step, horizon, rows per compiled call, draws per grid point, precision."""

    dt: float
    t_final: float
    chunk_size: int
    samples: int
    float32: bool

    @property
    def n_steps(self) -> int:
        return n_steps_for(self.t_final, self.dt)


@dataclasses.dataclass(frozen=True, eq=False)
class SweepDefinition:
    """A validated sweep definition (from :func:`load_definition`); immutable.

    ``rows`` (one per trajectory) and the base scenarios (:meth:`base_scenario`) are built on
    first use and kept, so a sweep builds them once whatever the number of chunks.
    """

    name: str
    source: str
    seed: int
    preset: str | None
    arm: dict | None
    case: str
    run: RunSettings
    base: dict
    axes: dict
    raw: dict = dataclasses.field(default_factory=dict, repr=False)  # the table it was read from
    _bases: dict = dataclasses.field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        """The definition as plain data (the manifest's ``definition``)."""
        d = {
            "name": self.name,
            "source": self.source,
            "seed": self.seed,
            "case": self.case,
            "run": dataclasses.asdict(self.run),
            "base": dict(self.base),
            "axes": {k: a.to_dict() for k, a in self.axes.items()},
        }
        d.update({"preset": self.preset} if self.preset is not None else {"arm": self.arm})
        return d

    @property
    def hash(self) -> str:
        """Hash of everything that determines the rows and their results (not ``source``)."""
        keep = {k: v for k, v in self.to_dict().items() if k != "source"}
        return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16]

    def with_run(self, **changes) -> SweepDefinition:
        """The same definition with other run settings (e.g. ``chunk_size``)."""
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **changes), _bases={})

    @property
    def random_axes(self) -> list[str]:
        """The axes drawn per row (``uniform``, ``normal``), in their order."""
        return [k for k, a in self.axes.items() if a.kind != "grid"]

    @property
    def hw_axes(self) -> list[str]:
        """The axes that set an uncertainty (``viscous``, ``viscous_3``, ``delay``, ...)."""
        return [k for k in self.axes if hw_option(k) is not None]

    @property
    def uses_hardware(self) -> bool:
        """Whether the rows run the loop of :mod:`pmlum_jax.loop` (an uncertainty in
        ``[base]`` or an axis): then every row does, with a delay buffer of :attr:`hw_slots`."""
        return bool(self.hw_axes) or not is_off({k: v for k, v in self.base.items() if k in HW_KEYS})

    @property
    def hw_slots(self) -> int:
        """The delay buffer's length: the largest delay of any row, plus one."""
        delays = [float(self.base.get("delay", 0))]
        if "delay" in self.axes:
            delays.append(float(np.max(self.rows["delay"])))
        return int(max(delays)) + 1

    @functools.cached_property
    def rows(self) -> pd.DataFrame:
        """One row per trajectory (:func:`pmlum_jax.sweep.rows.build_rows`)."""
        return build_rows(self)

    def base_scenario(self, preset_name, case: str, profile: str):
        """``(scenario, dist mask)`` of one (preset, case, profile), built once."""
        key = (preset_name, case, profile)
        if key not in self._bases:
            self._bases[key] = make_base_scenario(self, preset_name, case, profile)
        return self._bases[key]


def axis_names(n: int) -> list[str]:
    m = n - 1
    hw = [p.name for p in HARDWARE] + [
        f"{p.name}_{i}" for p in HARDWARE if p.per_joint for i in range(1, (m if p.kind == "gains" else n) + 1)
    ]
    return hw + (
        list(CATEGORICAL)
        + ["P", "D", "dist", "dist_t0", "model_error", "steer_start"]
        + [f"model_error_{f}" for f in ARM_FIELDS]
        + list(SCALARS)
        + [f"q0_{i}" for i in range(1, n + 1)]
        + [f"qd0_{i}" for i in range(1, n + 1)]
        + [f"P_{i}" for i in range(1, m + 1)]
        + [f"D_{i}" for i in range(1, m + 1)]
    )


def load_definition(source, base=None, *, max_bytes=None) -> SweepDefinition:
    """Resolve a sweep definition and validate it: rows, base scenarios and every axis value
    are checked here.

    ``source``: a TOML path, a dict in the TOML's layout, the ``definition`` a result folder's
    ``manifest.json`` holds (:meth:`SweepDefinition.to_dict`) or a :class:`SweepDefinition`.
    ``base``: entries that replace the definition's ``[base]`` ones (e.g. the ``[base]`` of a
    ``pmlum tune`` result). ``max_bytes``: the memory a sweep's rows and results may take
    (default: what the machine has available now, :func:`available_memory`); a larger sweep is
    refused, from its row count, before any row is built. Raises
    :class:`~pmlum_jax.errors.UserError` naming the file and the key before any computation.
    """
    if isinstance(source, SweepDefinition):
        if not base:
            return source
        return load_definition(dict(source.raw, base=dict(source.raw.get("base", {}), **base)), max_bytes=max_bytes)
    if isinstance(source, (str, Path)):
        where, raw = str(source), read_toml(source)
    elif isinstance(source, dict) and "source" in source:  # a manifest's definition (to_dict)
        where, raw = str(source["source"]), from_manifest(source)
    else:
        where, raw = "<dict>", dict(source)
    if base:
        raw["base"] = dict(raw.get("base", {}), **base)

    def fail(key, msg):
        raise UserError(f"{where}: '{key}' {msg}")

    for key in raw:
        if key not in TOP_KEYS:
            fail(key, f"is not a known key; accepted: {', '.join(TOP_KEYS)}")
    d = {"name": str(raw.get("name", Path(where).stem)), "source": where, "preset": None, "arm": None}
    d["seed"] = raw.get("seed", 0)
    if not isinstance(d["seed"], int) or isinstance(d["seed"], bool) or d["seed"] < 0:
        fail("seed", f"must be a non-negative integer, got {d['seed']!r}")
    if ("preset" in raw) == ("arm" in raw):
        fail("preset", "or 'arm' must be given, exactly one of them")
    if "arm" in raw:
        arm = raw["arm"]
        if not isinstance(arm, dict) or set(arm) != set(ARM_FIELDS):
            fail("arm", f"must be a table with exactly the keys {', '.join(ARM_FIELDS)}")
        try:
            Arm(*(arm[f] for f in ARM_FIELDS))
        except ValueError as e:
            fail("arm", f"is invalid: {e}")
        d["arm"] = {f: [float(x) for x in arm[f]] for f in ARM_FIELDS}
    else:
        if not isinstance(raw["preset"], str) or raw["preset"].upper() not in PRESETS:
            fail("preset", f"must be one of {', '.join(PRESETS)}, got {raw['preset']!r}")
        d["preset"] = raw["preset"].upper()
    d["case"] = str(raw.get("case", "A")).upper()
    if d["case"] not in ("A", "B", "C"):
        fail("case", f"must be A, B or C, got {raw.get('case')!r}")

    for table in ("run", "base", "axes", "arm"):
        if table in raw and not isinstance(raw[table], dict):
            fail(table, f"must be a table ([{table}]), got {raw[table]!r}")
    run = dict(RUN_KEYS)
    for key, value in raw.get("run", {}).items():
        if key not in RUN_KEYS:
            fail(f"run.{key}", f"is not a known key; accepted: {', '.join(RUN_KEYS)}")
        run[key] = value
    for key in ("dt", "t_final"):
        if not isinstance(run[key], (int, float)) or isinstance(run[key], bool) or run[key] <= 0:
            fail(f"run.{key}", f"must be a number > 0, got {run[key]!r}")
    for key in ("chunk_size", "samples"):
        if not isinstance(run[key], int) or isinstance(run[key], bool) or run[key] < 1:
            fail(f"run.{key}", f"must be an integer >= 1, got {run[key]!r}")
    if not isinstance(run["float32"], bool):
        fail("run.float32", f"must be true or false, got {run['float32']!r}")
    try:
        bounded_steps(run["t_final"], run["dt"])
    except ValueError as e:
        raise UserError(
            f"{where}: " + str(e).replace("'t_final'", "'run.t_final'").replace("'dt'", "'run.dt'")
        ) from None
    d["run"] = RunSettings(**run)
    _check_size(raw, run["samples"], max_bytes, fail)

    base = raw.get("base", {})
    if not isinstance(base, dict):
        fail("base", "must be a table")
    for key in base:
        if key not in BASE_KEYS:
            fail(f"base.{key}", f"is not a known key; accepted: {', '.join(BASE_KEYS)}")
    if "target" in base and "q_d" in base:
        fail("base.target", "and base.q_d exclude each other")
    if "arm" in raw:
        for key in ("case", "q0_signs", "vel_sign"):
            if key in raw or key in base:
                fail(key, "applies to the paper presets only, not to an explicit [arm]")
    d["base"] = dict(base)

    presets = [d["preset"]]
    axes = raw.get("axes", {})
    if not isinstance(axes, dict):
        fail("axes", "must be a table of tables, e.g. [axes.eta1]")
    d["axes"] = {
        name: Axis(**dict(spec, values=tuple(spec.get("values", ()))))
        for name, spec in ((n, _check_axis(n, sp, fail)) for n, sp in axes.items())
    }
    if "preset" in d["axes"]:
        if d["arm"] is not None:
            fail("axes.preset", "cannot vary with an explicit [arm]")
        presets = list(d["axes"]["preset"].values)
    link_counts = {len(PRESETS[p]) if p else len(d["arm"]["m"]) for p in presets}
    for name in d["axes"]:
        if not all(name in axis_names(n) for n in link_counts):
            fail(f"axes.{name}", f"is not a sweepable parameter; accepted: {', '.join(axis_names(min(link_counts)))}")
    if "profile" in base:
        try:
            check_profile(base["profile"])
        except UserError as e:
            fail("base.profile", str(e))
    sweep = SweepDefinition(**d, raw=raw)
    # Build every base once: bad base values, contradictions and unreachable targets fail here.
    for p in presets:
        for c, prof in base_keys(sweep):
            try:
                sweep.base_scenario(p, c, prof)
            except ValueError as e:
                raise UserError(f"{where}: [base] {e}") from None
    check_rows(sweep, sweep.rows, fail)
    return sweep


def from_manifest(d: dict) -> dict:
    """The TOML table of a definition written by :meth:`SweepDefinition.to_dict` (a result
    folder's ``manifest["definition"]``): the same rows, so the same :attr:`~SweepDefinition.hash`."""
    raw = {k: v for k, v in d.items() if k in TOP_KEYS}
    if "arm" in raw:
        raw.pop("case", None)  # to_dict writes the default case; an explicit [arm] takes none
    axes = {}
    for name, ax in dict(d.get("axes", {})).items():
        kind = ax.get("kind") if isinstance(ax, dict) else None
        if kind == "grid":
            axes[name] = {"values": list(ax["values"])} | ({"zip": ax["zip"]} if ax.get("zip") is not None else {})
        elif kind == "uniform":
            axes[name] = {"uniform": [ax["low"], ax["high"]]}
        elif kind == "normal":
            axes[name] = {"normal": {k: ax[k] for k in ("mean", "std", "low", "high")}}
        else:
            axes[name] = ax  # not of to_dict's form: load_definition names it
    raw["axes"] = axes
    return raw


# Bytes per value of the rows table and the results (float64, with the copies a sweep makes
# when it reads its chunks back), per row for its status string and the random draws' work
# space, and per row of a model-error sweep, whose validation stacks every row's plant (see
# sweep_bytes).
COLUMN_BYTES = 16
ROW_BYTES = 240
MODEL_ERROR_BYTES = 500


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation now (Linux ``MemAvailable``, else the free
    physical pages); ``None`` when this platform does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def estimate_rows(raw: dict, samples: int) -> tuple[int, str]:
    """The row count of a definition's table (before its axes are built) and the key that
    contributes most to it (``run.samples`` or an axis)."""
    lengths, zipped = {}, {}
    for name, spec in dict(raw.get("axes", {})).items():
        n = 1
        if isinstance(spec, dict):
            if isinstance(spec.get("values"), list):
                n = len(spec["values"])
            elif isinstance(spec.get("linspace"), list) and len(spec["linspace"]) == 3:
                c = spec["linspace"][2]
                n = c if isinstance(c, int) and not isinstance(c, bool) and c > 0 else 1
            if "zip" in spec:
                zipped[str(spec["zip"])] = max(zipped.get(str(spec["zip"]), 1), n)
                continue
        lengths[f"axes.{name}"] = n
    factors = dict(lengths, **{f"zip '{k}'": v for k, v in zipped.items()}, **{"run.samples": samples})
    return int(np.prod([float(v) for v in factors.values()])), max(factors, key=factors.get)


def sweep_bytes(n_rows: int, n_axes: int, n_links: int, model_error: bool = False) -> int:
    """Memory a sweep of ``n_rows`` rows takes for its rows table and results: :data:`COLUMN_BYTES`
    per value of the rows' columns (``row``, ``seed``, the axes) and the results' (those, 12
    metrics, ``n_links`` final errors), :data:`ROW_BYTES` per row, and :data:`MODEL_ERROR_BYTES`
    per row of a model-error sweep. Peak resident memory measured (CPython 3.11, pandas 2):
    1 176 B/row for ``mc_aap1_robust.toml`` at 500 000 rows (estimate 1 252), 559 B/row for
    ``sb_region.toml`` at 598 600 rows (estimate 624)."""
    per_row = COLUMN_BYTES * (2 * (2 + n_axes) + 12 + n_links) + ROW_BYTES + (MODEL_ERROR_BYTES if model_error else 0)
    return n_rows * per_row


def _gb(n: float) -> str:
    return f"{n / 1e12:.3g} TB" if n >= 1e12 else f"{n / 1e9:.3g} GB"


def _check_size(raw, samples, max_bytes, fail):
    n_rows, key = estimate_rows(raw, samples)
    n_links = max([len(a) for a in PRESETS.values()] + [len(raw.get("arm", {}).get("m", []))])
    axes = dict(raw.get("axes", {}))
    need = sweep_bytes(n_rows, len(axes), n_links, any(str(k).startswith("model_error") for k in axes))
    limit = available_memory() if max_bytes is None else max_bytes
    if limit is not None and need > limit:
        fail(
            key,
            f"makes {n_rows:,} rows, about {_gb(need)} for their table and results, more than the "
            f"{_gb(limit)} {'available on this machine' if max_bytes is None else 'allowed'}; "
            f"make fewer rows or split the sweep (--max-memory GB sets another bound)",
        )


def read_toml(path) -> dict:
    """A TOML file as a dict; unreadable or invalid files raise a one-line
    :class:`~pmlum_jax.errors.UserError`."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: not valid TOML ({e})") from None
    except UnicodeDecodeError as e:
        raise UserError(f"{path}: not UTF-8 text (byte {e.object[e.start]:#04x} at offset {e.start})") from None


def read_params(path) -> dict:
    """The ``[base]`` table of a parameter TOML file, keys checked against :data:`PARAM_KEYS`."""
    base = read_toml(path).get("base")
    if not isinstance(base, dict):
        raise UserError(f"{path}: needs a [base] table with any of {', '.join(PARAM_KEYS)}")
    bad = sorted(set(base) - set(PARAM_KEYS))
    if bad:
        raise UserError(f"{path}: unknown key '{bad[0]}' in [base]; accepted: {', '.join(PARAM_KEYS)}")
    return base


def _check_axis(name, spec, fail) -> dict:
    key = f"axes.{name}"
    if not isinstance(spec, dict):
        fail(key, "must be a table, e.g. [axes.eta1] values = [0.1, 0.5]")
    kinds = [k for k in spec if k in AXIS_KINDS]
    extra = sorted(set(spec) - set(AXIS_KINDS) - {"zip"})
    if extra:
        fail(f"{key}.{extra[0]}", f"is not a known key; accepted: {', '.join(AXIS_KINDS)}, zip")
    if len(kinds) != 1:
        fail(key, f"needs exactly one of {', '.join(AXIS_KINDS)}")
    kind = kinds[0]
    v = spec[kind]
    categorical = name in CATEGORICAL
    if categorical and kind != "values":
        fail(key, "takes 'values' only (a list of names)")
    if kind == "values":
        if not isinstance(v, list) or not v:
            fail(f"{key}.values", "must be a non-empty list")
        if categorical:
            accepted = CATEGORICAL[name]
            v = [str(x).lower() if name == "profile" else str(x).upper() for x in v]
            bad = [x for x in v if x not in accepted]
            if bad:
                fail(f"{key}.values", f"has '{bad[0]}'; accepted: {', '.join(accepted)}")
        elif name in SWITCH_NAMES and all(isinstance(x, bool) or x in (0, 1) for x in v):
            v = [float(x) for x in v]  # a switch: true/false or 1/0, as in [base]
        elif not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            fail(f"{key}.values", f"must be numbers, got {v!r}")
        out = {"kind": "grid", "values": v if categorical else [float(x) for x in v]}
    elif kind == "linspace":
        if (
            not isinstance(v, list)
            or len(v) != 3
            or not isinstance(v[2], int)
            or v[2] < 1
            or not all(isinstance(x, (int, float)) for x in v[:2])
        ):
            fail(f"{key}.linspace", f"must be [start, stop, count] with an integer count >= 1, got {v!r}")
        out = {"kind": "grid", "values": [float(x) for x in np.linspace(v[0], v[1], v[2])]}
    elif kind == "uniform":
        if not isinstance(v, list) or len(v) != 2 or not all(isinstance(x, (int, float)) for x in v) or v[0] >= v[1]:
            fail(f"{key}.uniform", f"must be [low, high] with low < high, got {v!r}")
        out = {"kind": "uniform", "low": float(v[0]), "high": float(v[1])}
    else:
        if (
            not isinstance(v, dict)
            or set(v) - {"mean", "std", "low", "high"}
            or not {"mean", "std"} <= set(v)
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v.values())
        ):
            fail(f"{key}.normal", f"must be a table of numbers mean, std and optional low, high, got {v!r}")
        for k in ("mean", "std"):
            if not np.isfinite(v[k]):
                fail(f"{key}.normal.{k}", f"must be finite, got {v[k]}")
        if v["std"] <= 0:
            fail(f"{key}.normal.std", f"must be > 0, got {v['std']}")
        lo, hi = float(v.get("low", -np.inf)), float(v.get("high", np.inf))
        if lo >= hi:
            fail(f"{key}.normal", f"needs low < high, got low={lo} high={hi}")
        far = max((lo - v["mean"]) / v["std"], (v["mean"] - hi) / v["std"])  # the nearer bound, in std
        if far > MAX_STD:
            fail(
                f"{key}.normal",
                f"has [low, high] = [{lo:g}, {hi:g}] {far:.3g} std from the mean {v['mean']:g}: it holds almost "
                f"none of the normal's mass; accepted: a bound within {MAX_STD:g} std of the mean",
            )
        out = {"kind": "normal", "mean": float(v["mean"]), "std": float(v["std"]), "low": lo, "high": hi}
    if "zip" in spec:
        if out["kind"] != "grid":
            fail(f"{key}.zip", "applies to grid axes (values or linspace) only")
        out["zip"] = str(spec["zip"])
    return out
