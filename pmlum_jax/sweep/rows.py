"""Rows of a sweep and their scenarios: one row per trajectory, stacked into batches.

Grid axes form a Cartesian product; random axes draw per row from a key derived from
``(seed, row)``, so a row can be re-run alone and gives the same result. A chunk of rows
becomes one stacked :class:`~pmlum_jax.simulation.Scenario`: the base scenario of the row's
(preset, case, profile) with the axis values written into its leaves.

Every ``d`` here is a :class:`~pmlum_jax.sweep.definition.SweepDefinition`. This module does
not import it: definition.py imports this one (``SweepDefinition.rows``, its checks), and the
keys both need live in :mod:`.keys`, so the imports run one way (tests/test_imports.py).
"""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pandas as pd

from ..cases import PAPER, disturbance_vector, paper_case
from ..draws import row_draws
from ..errors import UserError
from ..ik import solve_ik
from ..loop import BY_NAME as HW_BY_NAME
from ..loop import check as check_hardware
from ..loop import check_stiffness
from ..model import Arm, scale_arm
from ..params import BY_NAME, CONTROL, PROFILES, SCALARS, check_column, check_values
from ..simulation import cast, make_scenario
from .keys import ARM_FIELDS, CATEGORICAL, HW_KEYS, PARAM_KEYS, SWITCH_NAMES, hw_option


def build_rows(d) -> pd.DataFrame:
    """One row per trajectory: ``row`` and one column per axis.

    Grid axes form a Cartesian product (axes sharing a ``zip`` label advance together);
    each grid point is repeated ``run.samples`` times; random axes are drawn per row from
    ``fold_in(fold_in(PRNGKey(seed), row), axis index)``.
    """
    grid = {k: v for k, v in d.axes.items() if v.kind == "grid"}
    factors, groups = [], {}
    for name, ax in grid.items():
        if ax.zip is not None:
            groups.setdefault(ax.zip, []).append(name)
        else:
            factors.append([name])
    for label, names in groups.items():
        lengths = {len(grid[n].values) for n in names}
        if len(lengths) != 1:
            raise UserError(
                f"{d.source}: axes zipped as '{label}' ({', '.join(names)}) "
                f"must have equal lengths, got {sorted(lengths)}"
            )
        factors.append(names)
    cols = {}
    if factors:
        index_sets = [range(len(grid[f[0]].values)) for f in factors]
        combos = np.array(list(itertools.product(*index_sets)), dtype=int).reshape(-1, len(factors))
        for j, names in enumerate(factors):
            for name in names:
                cols[name] = np.asarray(grid[name].values, dtype=object)[combos[:, j]]
        n_grid = len(combos)
    else:
        n_grid = 1
    samples = d.run.samples
    n_rows = n_grid * samples
    frame = {"row": np.arange(n_rows)}
    for name, v in cols.items():
        col = np.repeat(v, samples)
        frame[name] = col if name in CATEGORICAL else col.astype(float)
    random_axes = d.random_axes
    if random_axes:
        draws = row_draws(
            jax.random.PRNGKey(d.seed),
            np.arange(n_rows),
            [(v.kind, v.low, v.high, v.mean, v.std) for v in d.axes.values() if v.kind != "grid"],
        )
        for j, name in enumerate(random_axes):
            frame[name] = draws[:, j]
    frame["seed"] = np.full(n_rows, d.seed)
    return pd.DataFrame(frame)


def base_keys(d) -> list[tuple[str, str]]:
    """The (case, profile) pairs the rows of ``d`` start from."""
    cases = d.axes["case"].values if "case" in d.axes else [d.case]
    profiles = d.axes["profile"].values if "profile" in d.axes else [d.base.get("profile", "paper")]
    return [(c, p) for c in dict.fromkeys(cases) for p in dict.fromkeys(profiles)]


def make_base_scenario(d, preset_name, case: str, profile: str):
    """The validated base scenario of one (preset, case, profile) and the disturbance joints
    mask (use :meth:`SweepDefinition.base_scenario`, which builds each once)."""
    base = d.base
    dist_joints = base.get("dist_joints", "all")
    if preset_name is not None and preset_name in PAPER:
        kw = paper_case(
            preset_name,
            case,
            q0_signs=base.get("q0_signs"),
            vel_sign=base.get("vel_sign", 1.0),
            dist_joints=dist_joints,
        )
        kw.pop("meta")
        arm = kw.pop("arm")
    else:
        arm = Arm(*(np.asarray(d.arm[f]) for f in ARM_FIELDS))
        if "q0" not in base or not ("q_d" in base or "target" in base):
            raise ValueError("an explicit [arm] needs base.q0 and base.q_d or base.target")
        kw = {}
    n = int(arm.m.shape[0])
    if "target" in base:
        kw["q_d"] = solve_ik(arm, base["target"], seed=int(base.get("ik_seed", 0))).q
    for key in ("q0", "qd0", "q_d", "dist_t0", "steer_start") + tuple(p.name for p in CONTROL) + HW_KEYS:
        if key in base:
            kw[key] = base[key]
    if d.uses_hardware:
        kw.update(hardware=True, hw_slots=d.hw_slots)
    mask = disturbance_vector(n, 1.0, dist_joints)
    if "dist" in base:
        kw["dist"] = float(base["dist"]) * mask
    scn = make_scenario(arm, kw.pop("q0"), kw.pop("q_d"), **kw, dt=d.run.dt, profile=profile)
    return scn, mask


def rows_scenario(d, rows: pd.DataFrame):
    """Stacked :class:`Scenario` of ``rows`` (all of one preset, so one link count)."""
    preset_name = rows["preset"].iloc[0] if "preset" in rows else d.preset
    B = len(rows)
    cases = rows["case"] if "case" in rows else [d.case] * B
    profiles = rows["profile"] if "profile" in rows else [d.base.get("profile", "paper")] * B
    keys = list(zip(cases, profiles))
    model_error = any(k.startswith("model_error") for k in d.axes)
    leaves = {k: d.base_scenario(preset_name, *k) for k in dict.fromkeys(keys)}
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
        elif name in SWITCH_NAMES:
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
    if batch.hw is not None:
        batch = batch._replace(hw=_rows_hardware(d, rows, batch.hw))
    if model_error:
        nominal = batch.arm
        scale = {f: np.ones_like(getattr(nominal, f)) for f in ARM_FIELDS}
        for name in rows.columns:
            if name == "model_error":
                for f in ARM_FIELDS:
                    scale[f] = scale[f] * (1 + rows[name].to_numpy(float))[:, None]
            elif name.startswith("model_error_"):
                f = name[len("model_error_") :]
                scale[f] = scale[f] * (1 + rows[name].to_numpy(float))[:, None]
        plant = scale_arm(nominal, **scale)
        batch = batch._replace(arm=plant, arm_ctrl=nominal)
    if d.run.float32:
        batch = cast(batch, np.float32)
    return batch, B


def _rows_hardware(d, rows: pd.DataFrame, hw):
    """The rows' :class:`~pmlum_jax.loop.Hardware`: the base's, the uncertainty axes written
    into its leaves, and each row's ``(seed, row)``, its noise stream (``loop.noise_key``)."""
    stages = {name: getattr(hw, name)._asdict() for name in ("plant", "actuator", "sensor", "estimator", "pulses")}
    where = {p: st for st, cfg in stages.items() for p in cfg}
    period = np.asarray(hw.period)
    for name in d.hw_axes:
        option, v = hw_option(name), rows[name].to_numpy(dtype=float)
        if option == "control_period":
            period = np.round(v / d.run.dt).astype(np.int32)
            continue
        leaf = stages[where[option]][option] = np.array(stages[where[option]][option])
        if name == option:
            leaf[:] = v.reshape((-1,) + (1,) * (leaf.ndim - 1))
        else:
            leaf[:, int(name.rpartition("_")[2]) - 1] = v
    seed_row = np.stack([np.full(len(rows), d.seed), rows["row"].to_numpy()], axis=-1).astype(np.uint32)
    return hw._replace(
        **{name: type(getattr(hw, name))(**cfg) for name, cfg in stages.items()}, period=period, seed_row=seed_row
    )


def check_rows(d, rows: pd.DataFrame, fail):
    """Vectorised range checks of every axis value (from the declarations), before any compute."""
    if len(rows) == 0:
        fail("axes", "produce no rows")
    profiles = rows["profile"] if "profile" in rows else pd.Series([d.base.get("profile", "paper")] * len(rows))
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
            if param in SWITCH_NAMES:
                on = {p: bool(BY_NAME[param].value(p)) for p in PROFILES}
                off = (v == 0) & profiles.map(on).to_numpy()
                if off.any():
                    fail(key, f"= 0 contradicts profile '{profiles[off].iloc[0]}', which turns it on")
        elif hw_option(name) is not None:
            try:
                check_column(HW_BY_NAME[hw_option(name)], v)
            except UserError as e:
                fail(key, str(e).split(" ", 1)[1])
        elif not np.all(np.isfinite(v)):
            fail(key, "must be finite")
        if name.startswith("model_error") and np.any(v <= -1):
            fail(key, f"must be > -1 (a relative error), got min {v.min():g}")
        if name == "dist_t0" and np.any(v < 0):
            fail(key, "must be >= 0")
    if d.uses_hardware:
        values = {k: d.base[k] for k in HW_KEYS if k in d.base}
        values.update({hw_option(k): rows[k].to_numpy(float) for k in d.hw_axes})
        where = {hw_option(k): f"axes.{k}" for k in d.hw_axes}
        try:
            check_hardware(values, d.run.dt, d.run.t_final, key=lambda name: f"'{where.get(name, 'base.' + name)}'")
            for _, group in groups(d, rows):
                batch = rows_scenario(d, group)[0]
                check_stiffness(batch.arm, batch.hw.plant, d.run.dt, key=lambda name: f"'{name}'")
        except UserError as e:
            fail(*str(e)[1:].split("' ", 1))
    errors = [k for k in d.axes if k.startswith("model_error")]
    if errors:
        for _, group in groups(d, rows):
            try:  # building the plant arms validates them (l <= L, all positive)
                rows_scenario(d, group)
            except ValueError as e:
                fail(f"axes.{'/'.join(errors)}", f"gives an invalid plant for some rows: {e}")


def groups(d, rows: pd.DataFrame):
    """``(preset, rows)`` per link count: rows of different presets never share a chunk."""
    if "preset" in rows:
        return list(rows.groupby("preset", sort=False))
    return [(d.preset, rows)]


def plan_chunks(d, rows: pd.DataFrame) -> list[np.ndarray]:
    """Row positions of each chunk; a chunk never mixes presets (link counts).

    Each preset's rows are cut into the fewest chunks of at most ``run.chunk_size`` rows, of
    sizes equal to one row: 10 000 rows at 1024 are 10 chunks of 1000, not 9 of 1024 and one
    of 784 padded to 1024 (chunks are padded to one shape, :func:`chunk_rows`).
    """
    chunks = []
    for _, group in groups(d, rows):
        idx = group.index.to_numpy()
        chunks += np.array_split(idx, -(-len(idx) // d.run.chunk_size))
    return chunks


def chunk_rows(chunks: list[np.ndarray]) -> int:
    """The one batch size every chunk is padded to (at least 2, see ``run_chunk``)."""
    return max(2, max(len(c) for c in chunks))
