"""Batch sweeps: a TOML definition -> rows -> chunks of one compiled, vmapped rollout each.

A definition (see ``sweeps/*.toml`` and the README) names the arm (a paper preset or explicit
links), a base case, the run settings and the **axes**: grids (``values`` or ``linspace``,
combined as a Cartesian product, or zipped within a ``zip`` group) and random draws
(``uniform`` or ``normal`` with optional bounds, ``samples`` draws per grid point). Every row
draws its random values from a key derived from ``(seed, row)``, so a row can be re-run
alone (:func:`rerun_row`) and gives the same result.

Rows are cut into chunks of ``chunk_size``; each chunk is one call of
:func:`~pmlum_jax.simulation.rollout_batch` (padded to the chunk size, so the function is
compiled once per sweep shape), sharded across ``jax.devices()`` when there are several.
Metrics accumulate in the scan carry, nothing is stored per step. Results are written as one
Parquet file per chunk, atomically, beside a ``manifest.json``; re-running the same definition
on the same folder skips finished chunks.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import __version__
from .cases import PAPER, disturbance_vector, paper_case
from .errors import UserError
from .ik import solve_ik
from .model import PRESETS, Arm, scale_arm
from .params import BY_NAME, CONTROL, PROFILES, SCALARS, check_profile, check_values
from .simulation import STATUSES, cast, make_scenario, n_steps_for, rollout_batch

TOP_KEYS = ("name", "seed", "preset", "arm", "case", "base", "run", "axes")
RUN_KEYS = {"dt": 0.01, "t_final": 150.0, "chunk_size": 1024, "samples": 1, "float32": False}
SCENARIO_KEYS = ("q0", "qd0", "q_d", "target", "ik_seed", "dist", "dist_joints", "dist_t0", "steer_start",
                 "q0_signs", "vel_sign")
PARAM_KEYS = ("profile",) + tuple(p.name for p in CONTROL)  # the keys of a parameter file's [base]
BASE_KEYS = SCENARIO_KEYS + PARAM_KEYS
CATEGORICAL = {"preset": tuple(PRESETS), "case": ("A", "B", "C"), "profile": PROFILES}
SWITCHES = tuple(p.name for p in CONTROL if p.kind == "switch")
AXIS_KINDS = ("values", "linspace", "uniform", "normal")
ARM_FIELDS = ("m", "L", "l", "J")
METRICS = ("t1", "t_switch", "n_cycles", "n_approach", "t_first_entry", "t_converged", "final_endpoint_error", "max_abs_tau",
           "A_first", "T_first", "q_pl_cycle1", "v_pl_cycle1")
CALIBRATION_STEPS = 50  # steps of the dry run's timing of one chunk


# ----------------------------------------------------------------------------- definition


def _axis_names(n: int) -> list[str]:
    m = n - 1
    return (list(CATEGORICAL) + ["P", "D", "dist", "dist_t0", "model_error", "steer_start"]
            + [f"model_error_{f}" for f in ARM_FIELDS] + list(SCALARS)
            + [f"q0_{i}" for i in range(1, n + 1)] + [f"qd0_{i}" for i in range(1, n + 1)]
            + [f"P_{i}" for i in range(1, m + 1)] + [f"D_{i}" for i in range(1, m + 1)])


def load_definition(source, base=None) -> dict:
    """Resolve a sweep definition (a TOML path or a dict) into a validated plain dict.

    ``base``: entries that replace the definition's ``[base]`` ones (e.g. the ``[base]`` of a
    ``pmlum tune`` result). Raises :class:`~pmlum_jax.errors.UserError` naming the file and the
    key before any computation.
    """
    if isinstance(source, (str, Path)):
        where, raw = str(source), read_toml(source)
    else:
        where, raw = "<dict>", dict(source)
    if base:
        raw["base"] = dict(raw.get("base", {}), **base)

    def fail(key, msg):
        raise UserError(f"{where}: '{key}' {msg}")

    for key in raw:
        if key not in TOP_KEYS:
            fail(key, f"is not a known key; accepted: {', '.join(TOP_KEYS)}")
    d = {"name": str(raw.get("name", Path(where).stem)), "source": where}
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
        n_steps_for(run["t_final"], run["dt"])
    except ValueError as e:
        raise UserError(f"{where}: " + str(e).replace("'t_final'", "'run.t_final'").replace("'dt'", "'run.dt'")) from None
    d["run"] = run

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

    presets = [d["preset"]] if "preset" in d else [None]
    axes = raw.get("axes", {})
    if not isinstance(axes, dict):
        fail("axes", "must be a table of tables, e.g. [axes.eta1]")
    d["axes"] = {}
    for name, spec in axes.items():
        d["axes"][name] = _check_axis(name, spec, fail)
    if "preset" in d["axes"]:
        if "arm" in d:
            fail("axes.preset", "cannot vary with an explicit [arm]")
        presets = d["axes"]["preset"]["values"]
    link_counts = {len(PRESETS[p]) if p else len(d["arm"]["m"]) for p in presets}
    for name in d["axes"]:
        if not all(name in _axis_names(n) for n in link_counts):
            fail(f"axes.{name}", f"is not a sweepable parameter; accepted: "
                                 f"{', '.join(_axis_names(min(link_counts)))}")
    if "profile" in base:
        try:
            check_profile(base["profile"])
        except UserError as e:
            fail("base.profile", str(e))
    # Build every base once: bad base values, contradictions and unreachable targets fail here.
    for p in presets:
        for c, prof in _base_keys(d):
            try:
                _base_scenario(d, p, c, prof)
            except ValueError as e:
                raise UserError(f"{where}: [base] {e}") from None
    rows = build_rows(d)
    _check_rows(d, rows, fail)
    return d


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
        elif not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            fail(f"{key}.values", f"must be numbers, got {v!r}")
        out = {"kind": "grid", "values": v if categorical else [float(x) for x in v]}
    elif kind == "linspace":
        if (not isinstance(v, list) or len(v) != 3 or not isinstance(v[2], int) or v[2] < 1
                or not all(isinstance(x, (int, float)) for x in v[:2])):
            fail(f"{key}.linspace", f"must be [start, stop, count] with an integer count >= 1, got {v!r}")
        out = {"kind": "grid", "values": [float(x) for x in np.linspace(v[0], v[1], v[2])]}
    elif kind == "uniform":
        if not isinstance(v, list) or len(v) != 2 or not all(isinstance(x, (int, float)) for x in v) or v[0] >= v[1]:
            fail(f"{key}.uniform", f"must be [low, high] with low < high, got {v!r}")
        out = {"kind": "uniform", "low": float(v[0]), "high": float(v[1])}
    else:
        if (not isinstance(v, dict) or set(v) - {"mean", "std", "low", "high"} or not {"mean", "std"} <= set(v)
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v.values())):
            fail(f"{key}.normal", f"must be a table of numbers mean, std and optional low, high, got {v!r}")
        if v["std"] <= 0:
            fail(f"{key}.normal.std", f"must be > 0, got {v['std']}")
        lo, hi = float(v.get("low", -np.inf)), float(v.get("high", np.inf))
        if lo >= hi:
            fail(f"{key}.normal", f"needs low < high, got low={lo} high={hi}")
        out = {"kind": "normal", "mean": float(v["mean"]), "std": float(v["std"]), "low": lo, "high": hi}
    if "zip" in spec:
        if out["kind"] != "grid":
            fail(f"{key}.zip", "applies to grid axes (values or linspace) only")
        out["zip"] = str(spec["zip"])
    return out


def definition_hash(d: dict) -> str:
    """Hash of everything that determines the rows and their results."""
    keep = {k: v for k, v in d.items() if k != "source"}
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- rows


def build_rows(d: dict) -> pd.DataFrame:
    """One row per trajectory: ``row`` and one column per axis.

    Grid axes form a Cartesian product (axes sharing a ``zip`` label advance together);
    each grid point is repeated ``run.samples`` times; random axes are drawn per row from
    ``fold_in(fold_in(PRNGKey(seed), row), axis index)``.
    """
    grid = {k: v for k, v in d["axes"].items() if v["kind"] == "grid"}
    factors, groups = [], {}
    for name, ax in grid.items():
        if "zip" in ax:
            groups.setdefault(ax["zip"], []).append(name)
        else:
            factors.append([name])
    for label, names in groups.items():
        lengths = {len(grid[n]["values"]) for n in names}
        if len(lengths) != 1:
            raise UserError(f"{d['source']}: axes zipped as '{label}' ({', '.join(names)}) "
                            f"must have equal lengths, got {sorted(lengths)}")
        factors.append(names)
    cols = {}
    if factors:
        index_sets = [range(len(grid[f[0]]["values"])) for f in factors]
        combos = np.array(list(itertools.product(*index_sets)), dtype=int).reshape(-1, len(factors))
        for j, names in enumerate(factors):
            for name in names:
                cols[name] = np.asarray(grid[name]["values"], dtype=object)[combos[:, j]]
        n_grid = len(combos)
    else:
        n_grid = 1
    samples = d["run"]["samples"]
    n_rows = n_grid * samples
    frame = {"row": np.arange(n_rows)}
    for name, v in cols.items():
        col = np.repeat(v, samples)
        frame[name] = col if name in CATEGORICAL else col.astype(float)
    random_axes = [k for k, v in d["axes"].items() if v["kind"] != "grid"]
    if random_axes:
        draws = np.asarray(_draw(d["seed"], n_rows, tuple(
            (v["kind"], v.get("low", 0.0), v.get("high", 0.0), v.get("mean", 0.0), v.get("std", 1.0))
            for k, v in d["axes"].items() if v["kind"] != "grid")))
        for j, name in enumerate(random_axes):
            frame[name] = draws[:, j]
    frame["seed"] = np.full(n_rows, d["seed"])
    return pd.DataFrame(frame)


def _draw(seed: int, n_rows: int, specs: tuple) -> jnp.ndarray:
    def one(row):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), row)
        vals = []
        for j, (kind, low, high, mean, std) in enumerate(specs):
            k = jax.random.fold_in(key, j)
            if kind == "uniform":
                vals.append(jax.random.uniform(k, (), minval=low, maxval=high))
            else:
                lo, hi = (low - mean) / std, (high - mean) / std
                vals.append(mean + std * jax.random.truncated_normal(k, lo, hi))
        return jnp.stack(vals)

    return jax.vmap(one)(jnp.arange(n_rows))


def _base_keys(d: dict) -> list[tuple[str, str]]:
    """The (case, profile) pairs the rows of ``d`` start from."""
    cases = d["axes"]["case"]["values"] if "case" in d["axes"] else [d["case"]]
    profiles = d["axes"]["profile"]["values"] if "profile" in d["axes"] else [d["base"].get("profile", "paper")]
    return [(c, p) for c in dict.fromkeys(cases) for p in dict.fromkeys(profiles)]


def _base_scenario(d: dict, preset_name, case: str, profile: str):
    """The validated base scenario of one (preset, case, profile) and the disturbance joints mask."""
    base = d["base"]
    dist_joints = base.get("dist_joints", "all")
    if preset_name is not None and preset_name in PAPER:
        kw = paper_case(preset_name, case, q0_signs=base.get("q0_signs"),
                        vel_sign=base.get("vel_sign", 1.0), dist_joints=dist_joints)
        kw.pop("meta")
        arm = kw.pop("arm")
    else:
        arm = Arm(*(np.asarray(d["arm"][f]) for f in ARM_FIELDS))
        if "q0" not in base or not ("q_d" in base or "target" in base):
            raise ValueError("an explicit [arm] needs base.q0 and base.q_d or base.target")
        kw = {}
    n = int(arm.m.shape[0])
    if "target" in base:
        kw["q_d"] = solve_ik(arm, base["target"], seed=int(base.get("ik_seed", 0))).q
    for key in ("q0", "qd0", "q_d", "dist_t0", "steer_start") + tuple(p.name for p in CONTROL):
        if key in base:
            kw[key] = base[key]
    mask = disturbance_vector(n, 1.0, dist_joints)
    if "dist" in base:
        kw["dist"] = float(base["dist"]) * mask
    scn = make_scenario(arm, kw.pop("q0"), kw.pop("q_d"), **kw, dt=d["run"]["dt"], profile=profile)
    return scn, mask


def _rows_scenario(d: dict, rows: pd.DataFrame):
    """Stacked :class:`Scenario` of ``rows`` (all of one preset, so one link count)."""
    preset_name = rows["preset"].iloc[0] if "preset" in rows else d.get("preset")
    B = len(rows)
    cases = rows["case"] if "case" in rows else [d["case"]] * B
    profiles = rows["profile"] if "profile" in rows else [d["base"].get("profile", "paper")] * B
    keys = list(zip(cases, profiles))
    model_error = any(k.startswith("model_error") for k in d["axes"])
    leaves = {k: _base_scenario(d, preset_name, *k) for k in dict.fromkeys(keys)}
    mask = leaves[keys[0]][1]
    pick = np.array([list(leaves).index(k) for k in keys])
    per_case = [jax.tree.map(np.asarray, leaves[k][0]) for k in leaves]
    batch = jax.tree.map(lambda *xs: np.stack(xs)[pick].copy(), *per_case)
    q0, qd0 = batch.q0, batch.qd0
    ctrl = batch.ctrl._asdict()
    for name in rows.columns:
        if name in ("row", "seed") or name in CATEGORICAL:
            continue
        v = rows[name].to_numpy(dtype=float)
        if name.startswith("q0_"):
            q0[:, int(name[3:]) - 1] = v
        elif name.startswith("qd0_"):
            qd0[:, int(name[4:]) - 1] = v
        elif name in ("P", "D"):
            ctrl[name][:] = v[:, None]
        elif name[:2] in ("P_", "D_"):
            ctrl[name[0]][:, int(name[2:]) - 1] = v
        elif name in SWITCHES:
            ctrl[name] = (v != 0).astype(float)  # as in params.check_value
        elif name in SCALARS:
            ctrl[name] = v
        elif name == "dist":
            batch = batch._replace(dist=v[:, None] * mask[None, :])
        elif name == "steer_start":
            batch = batch._replace(steer_start=(v != 0).astype(float))
        elif name == "dist_t0":
            batch = batch._replace(dist_t0=v)
    batch = batch._replace(q0=q0, qd0=qd0, ctrl=type(batch.ctrl)(**ctrl))
    if model_error:
        nominal = batch.arm
        scale = {f: np.ones_like(getattr(nominal, f)) for f in ARM_FIELDS}
        for name in rows.columns:
            if name == "model_error":
                for f in ARM_FIELDS:
                    scale[f] = scale[f] * (1 + rows[name].to_numpy(float))[:, None]
            elif name.startswith("model_error_"):
                f = name[len("model_error_"):]
                scale[f] = scale[f] * (1 + rows[name].to_numpy(float))[:, None]
        plant = scale_arm(nominal, **scale)
        batch = batch._replace(arm=plant, arm_ctrl=nominal)
    if d["run"]["float32"]:
        batch = cast(batch, np.float32)
    return batch, B


def _check_rows(d: dict, rows: pd.DataFrame, fail):
    """Vectorised range checks of every axis value (from the declarations), before any compute."""
    if len(rows) == 0:
        fail("axes", "produce no rows")
    profiles = rows["profile"] if "profile" in rows else pd.Series([d["base"].get("profile", "paper")] * len(rows))
    for name in rows.columns:
        if name in ("row", "seed") or name in CATEGORICAL:
            continue
        v = rows[name].to_numpy(dtype=float)
        key = f"axes.{name}"
        param = name[0] if name[:2] in ("P_", "D_") else name
        if param in PARAM_KEYS:
            try:
                check_values(param, v)
            except UserError as e:
                fail(key, str(e).split(" ", 1)[1])  # the message without its leading name
            if param in SWITCHES:
                on = {p: bool(BY_NAME[param].value(p)) for p in PROFILES}
                off = (v == 0) & profiles.map(on).to_numpy()
                if off.any():
                    fail(key, f"= 0 contradicts profile '{profiles[off].iloc[0]}', which turns it on")
        elif not np.all(np.isfinite(v)):
            fail(key, "must be finite")
        if name.startswith("model_error") and np.any(v <= -1):
            fail(key, f"must be > -1 (a relative error), got min {v.min():g}")
        if name == "dist_t0" and np.any(v < 0):
            fail(key, "must be >= 0")
    errors = [k for k in d["axes"] if k.startswith("model_error")]
    if errors:
        for _, group in _groups(d, rows):
            try:  # building the plant arms validates them (l <= L, all positive)
                _rows_scenario(d, group)
            except ValueError as e:
                fail(f"axes.{'/'.join(errors)}", f"gives an invalid plant for some rows: {e}")


def _groups(d, rows):
    if "preset" in rows:
        return list(rows.groupby("preset", sort=False))
    return [(d.get("preset"), rows)]


def plan_chunks(d: dict, rows: pd.DataFrame) -> list[np.ndarray]:
    """Row positions of each chunk; a chunk never mixes presets (link counts)."""
    size = d["run"]["chunk_size"]
    chunks = []
    for _, group in _groups(d, rows):
        idx = group.index.to_numpy()
        chunks += [idx[i:i + size] for i in range(0, len(idx), size)]
    return chunks


# ----------------------------------------------------------------------------- execution


def run_chunk(d: dict, rows: pd.DataFrame) -> pd.DataFrame:
    """Metrics of one chunk of rows: one call of the compiled, vmapped rollout.

    The batch is padded to ``run.chunk_size`` (repeating its last row) so every chunk has
    one shape; :func:`~pmlum_jax.simulation.rollout_batch` shards it across the devices.
    """
    batch, B = _rows_scenario(d, rows)
    pad = np.concatenate([np.arange(B), np.full(max(d["run"]["chunk_size"], 2) - B, B - 1)])
    n_steps = n_steps_for(d["run"]["t_final"], d["run"]["dt"])
    met = jax.tree.map(lambda x: np.asarray(x)[:B], rollout_batch(jax.tree.map(lambda x: x[pad], batch), n_steps))
    out = rows.reset_index(drop=True).copy()
    for k in METRICS:
        out[k] = met[k]
    for i in range(met["final_q_error"].shape[1]):
        out[f"final_q_error_{i + 1}"] = met["final_q_error"][:, i]
    out["status"] = np.asarray(STATUSES)[met["status"]]
    return out


def _write_atomic(df: pd.DataFrame, path: Path):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


def _write_json(obj, path: Path):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


def _chunk_path(out: Path, i: int) -> Path:
    return out / "chunks" / f"chunk_{i:06d}.parquet"


def _versions() -> dict:
    import importlib.metadata as md

    return {p: md.version(p) for p in ("jax", "jaxlib", "numpy", "pandas", "pyarrow")} | {"pmlum_jax": __version__}


def run_sweep(definition, out=None, *, chunk_size=None, scheduler=None, executor="local",
              overwrite=False, progress=True) -> pd.DataFrame:
    """Run a sweep and return its results, one row per trajectory.

    definition: a TOML path or a dict (see :func:`load_definition`). out: result folder
    (``None``: keep everything in memory). executor: ``local`` (in-process) or ``dask``
    (``scheduler`` an address of a running ``dask.distributed`` scheduler, or ``None`` to
    start a ``LocalCluster``). A folder holding a different definition is refused unless
    ``overwrite``.
    """
    d = load_definition(definition) if not isinstance(definition, dict) or "source" not in definition else definition
    if chunk_size is not None:
        if int(chunk_size) < 1:
            raise UserError(f"'--chunk-size' must be >= 1, got {chunk_size}")
        d = dict(d, run=dict(d["run"], chunk_size=int(chunk_size)))
    if executor not in ("local", "dask"):
        raise UserError(f"'executor' must be local or dask, got {executor!r}")
    if scheduler is not None:
        executor = "dask"
    rows = build_rows(d)
    chunks = plan_chunks(d, rows)
    h = definition_hash(d)
    t_start = time.time()
    done: dict[int, pd.DataFrame] = {}
    if out is not None:
        out = Path(out)
        manifest_path = out / "manifest.json"
        if manifest_path.exists():
            old = json.loads(manifest_path.read_text())
            if old.get("hash") != h:
                if not overwrite:
                    raise UserError(f"{out} holds results of a different sweep definition "
                                    f"(hash {old.get('hash')} != {h}); use --overwrite or another --out")
                shutil.rmtree(out / "chunks", ignore_errors=True)
        (out / "chunks").mkdir(parents=True, exist_ok=True)
        manifest = dict(definition=d, hash=h, versions=_versions(), seed=d["seed"], rows=len(rows),
                        chunks=len(chunks), chunk_size=d["run"]["chunk_size"],
                        axes=list(d["axes"]), devices=[str(x) for x in jax.devices()],
                        executor=executor, status="running", started=time.strftime("%Y-%m-%dT%H:%M:%S"))
        _write_json(manifest, manifest_path)
        pending = [i for i in range(len(chunks)) if not _chunk_path(out, i).exists()]
    else:
        pending = list(range(len(chunks)))
    skipped = sum(len(chunks[i]) for i in range(len(chunks)) if i not in pending)
    bar = _progress(len(rows), skipped, progress)

    def finish(i, frame):
        if out is not None:
            _write_atomic(frame, _chunk_path(out, i))
        else:
            done[i] = frame
        bar.update(len(frame))

    try:
        if executor == "local":
            for i in pending:
                finish(i, run_chunk(d, rows.loc[chunks[i]]))
        else:
            _run_dask(d, rows, chunks, pending, scheduler, finish)
    except KeyboardInterrupt:  # finished chunks are on disk; the one in flight is dropped
        bar.close()
        if out is not None:
            for tmp in (out / "chunks").glob(f".chunk_*.{os.getpid()}.tmp"):
                tmp.unlink(missing_ok=True)
            rows_done = sum(len(c) for i, c in enumerate(chunks) if _chunk_path(out, i).exists())
            manifest.update(status="interrupted", rows_done=rows_done, wall_s=round(time.time() - t_start, 3),
                            interrupted=time.strftime("%Y-%m-%dT%H:%M:%S"))
            _write_json(manifest, out / "manifest.json")
        raise
    bar.close()
    if out is None:
        return pd.concat([done[i] for i in sorted(done)], ignore_index=True)
    manifest.update(status="complete", wall_s=round(time.time() - t_start, 3), rows_done=len(rows),
                    rows_computed=len(rows) - skipped, rows_skipped=skipped)
    _write_json(manifest, out / "manifest.json")
    return load_results(out)[0]


def _run_dask(d, rows, chunks, pending, scheduler, finish):
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=min(2, os.cpu_count() or 1), threads_per_worker=1,
                               processes=True, dashboard_address=None)
    with Client(scheduler if scheduler is not None else cluster) as client:
        futures = {client.submit(run_chunk, d, rows.loc[chunks[i]], pure=False): i for i in pending}
        for fut in as_completed(futures):
            finish(futures[fut], fut.result())
    if cluster is not None:
        cluster.close()


def _progress(total, initial, enabled):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="row", unit_scale=True, disable=not enabled,
                desc="sweep", smoothing=0.1)


def load_results(path) -> tuple[pd.DataFrame, dict]:
    """A result folder as one DataFrame (sorted by ``row``) and its manifest."""
    path = Path(path)
    manifest_path = path / "manifest.json"
    if not manifest_path.exists():
        raise UserError(f"{path} is not a sweep result folder (no manifest.json)")
    manifest = json.loads(manifest_path.read_text())
    files = sorted((path / "chunks").glob("chunk_*.parquet"))
    if not files:
        raise UserError(f"{path} holds no finished chunks yet")
    df = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    return df.sort_values("row", kind="stable").reset_index(drop=True), manifest


def rerun_row(definition, row: int) -> dict:
    """Re-run one row of a sweep alone; its metrics equal the sweep's row bit for bit."""
    d = definition if isinstance(definition, dict) and "source" in definition else load_definition(definition)
    rows = build_rows(d)
    if not 0 <= row < len(rows):
        raise UserError(f"'row' must be in [0, {len(rows) - 1}], got {row}")
    one = dict(d, run=dict(d["run"], chunk_size=2))
    return run_chunk(one, rows.iloc[[row]]).iloc[0].to_dict()


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """Success rate, quantiles of t_converged and final endpoint error, counts per status."""
    conv = df["status"] == "converged"
    t = df.loc[conv, "t_converged"]
    e = df["final_endpoint_error"]
    rows = [("rows", len(df)), ("success rate", conv.mean() if len(df) else np.nan)]
    rows += [(f"t_converged p{q}", t.quantile(q / 100) if len(t) else np.nan) for q in (10, 50, 90)]
    rows += [(f"final_endpoint_error p{q}", e.quantile(q / 100)) for q in (10, 50, 90)]
    rows += [(f"status {s}", int((df["status"] == s).sum())) for s in STATUSES]
    return pd.DataFrame(rows, columns=["quantity", "value"])


def dry_run(d: dict) -> str:
    """Row count, chunking and a time estimate measured on this machine.

    The estimate times one chunk of the sweep's shape for :data:`CALIBRATION_STEPS` steps:
    its first call (compile and run) and its second (run only) give the compile time, paid
    once per link count, and the throughput of the whole sweep.
    """
    rows = build_rows(d)
    chunks = plan_chunks(d, rows)
    n_steps = n_steps_for(d["run"]["t_final"], d["run"]["dt"])
    short = dict(d, run=dict(d["run"], t_final=CALIBRATION_STEPS * d["run"]["dt"]))
    times = []
    for _ in range(2):
        t = time.perf_counter()
        run_chunk(short, rows.loc[chunks[0]])
        times.append(time.perf_counter() - t)
    size = max(d["run"]["chunk_size"], 2)
    rate = size * CALIBRATION_STEPS / times[1]
    compile_s = max(times[0] - times[1], 0.0)
    est = len(chunks) * size * n_steps / rate + compile_s * len(_groups(d, rows))
    return (f"{d['source']}: {len(rows)} rows ({', '.join(d['axes']) or 'no axes'}), "
            f"{len(chunks)} chunks of <= {d['run']['chunk_size']}, {n_steps} steps of "
            f"{d['run']['dt']} s each; estimated {est:.0f} s here (measured now: {rate:.2g} "
            f"trajectory-steps/s over one chunk, compile {compile_s:.1f} s per link count)")
