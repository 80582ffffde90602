"""Throughput of the two-stage closed loop against baselines run alongside (a study of this
project, not a user tool: it measures the machine it runs on).

Measures, in one process, the full hybrid AAP1 closed loop (stage 1, switching, steering with
``sb_margin = 0.3`` and link-m feedback; random initial angles) as trajectory-steps per
second through the public :func:`pmlum_jax.rollout_batch`, at batch 1, 256, 1024 and 4096 in
float64 and 1, 256 and 4096 in float32, and the same rows with the ``robust`` profile (what the
README's first command, the Monte Carlo study and the tuner run; every remedy on) at batch 1,
1024 (a sweep chunk) and 4096 in float64 (compile time apart, median of repeats), against
baselines implemented here (:data:`BASELINES`; each a function ``(batch, n_steps) -> {"run_s",
"rate"}`` that can be added to):

* ``numpy vectorised RK4``: the same plant and PFL stage-1 controller, vectorised over the
  batch, with the stage-1 law only (no switching logic, no steering input), so it does less
  work per step than the JAX loop;
* ``scipy solve_ivp loop``: SciPy ``solve_ivp`` (RK45, rtol 1e-8) per trajectory on the same
  stage-1 closed loop, counted in equivalent steps of ``dt``.

Then the sweep targets: a 10 000-row, 150 s AAP1 sweep at dt = 10 ms (wall time; with the
paper and the robust profile in the head-to-head rounds, :func:`bench_turns`), one 150 s
paper run at dt = 1 ms, and the peak resident memory of a 100 000-row sweep (a separate
process; memory is flat in the horizon, so a 1 s horizon is used). Writes
``performance.md`` and ``performance/bench.csv``.

    python -m analysis.bench [--quick] [--out DIR]
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from pmlum_jax import simulation
from pmlum_jax.cases import PAPER, paper_case
from pmlum_jax.host import SMALL_LOOP_BYTES, host_settings
from pmlum_jax.model import mass_and_bias, preset
from pmlum_jax.simulation import make_scenario, n_steps_for, rollout, rollout_batch
from pmlum_jax.sweep import load_definition, run_sweep

from . import hlo
from ._common import DOCS, ROOT, Timer, cpu, footer, machine_line, md, out_dir, parser, splice, time_in_turns

NAME = "performance"
NOTES = DOCS / NAME / "notes.md"  # the hand-written part of the page
QD = np.array(PAPER["AAP1"]["q_d"])
Q0 = np.array(PAPER["AAP1"]["q0"])
DT = 0.01
P_GAIN, D_GAIN = 1.01, 1.775  # the paper's AAP1 case A gains
PROFILES = {  # the bench's controller settings: name -> make_scenario's keywords
    "paper": dict(sb_margin=0.3, link_m_feedback=True),  # the paper's method with two remedies
    "robust": dict(profile="robust"),  # every remedy on: what users run
}


def _scenarios(batch: int, dtype, profile: str = "paper"):
    rng = np.random.default_rng(0)
    base = make_scenario(preset("AAP1"), Q0, QD, P=P_GAIN, D=D_GAIN, dt=DT, dtype=dtype, **PROFILES[profile])
    scn = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape) + 0, base)
    return scn._replace(q0=scn.q0 + jnp.asarray(rng.normal(0, 0.2, (batch, 3)), scn.q0.dtype))


def _timed(fn, repeats: int) -> tuple[float, list[float]]:
    """``(first, runs)``: seconds of a first call of ``fn`` (compile, JIT or warm-up included)
    and of ``repeats`` further calls."""
    t = time.perf_counter()
    fn()
    first = time.perf_counter() - t
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    return first, runs


def bench_jax(batch: int, dtype, n_steps: int, repeats: int = 3, profile: str = "paper") -> dict:
    """``rollout_batch`` on ``batch`` AAP1 trajectories of ``profile`` (:data:`PROFILES`):
    compile s (first call minus the median run), median run s of ``repeats`` further calls,
    trajectory-steps/s."""
    scn = _scenarios(batch, dtype, profile)  # rollout_batch shards it over the devices itself
    first, runs = _timed(lambda: jax.block_until_ready(rollout_batch(scn, n_steps)), repeats)
    run_s = float(np.median(runs))
    return dict(
        compile_s=max(first - run_s, 0.0), run_s=run_s, rate=batch * n_steps / run_s, spread=max(runs) / min(runs)
    )


def coefficients(arm) -> np.ndarray:
    """``c_ij`` of the absolute-angle mass matrix ``Ma_ij = c_ij cos(theta_i - theta_j)`` in NumPy:
    ``c_ii = m_i l_i^2 + J_i + L_i^2 sum_{k>i} m_k``, ``c_ij = L_i (m_j l_j + L_j sum_{k>j} m_k)``
    for i < j (docs/method.md §1); checked against :func:`pmlum_jax.model.mass_and_bias`."""
    m, L, l, J = (np.asarray(a, float) for a in arm)
    n = len(m)
    outer = np.array([m[i + 1 :].sum() for i in range(n)])
    w = m * l + L * outer
    c = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            c[i, j] = m[i] * l[i] ** 2 + J[i] + L[i] ** 2 * outer[i] if i == j else L[min(i, j)] * w[max(i, j)]
    return c


def _numpy_mass_bias(c, q, qd):
    th = np.cumsum(q, 1)
    s, co = np.sin(th), np.cos(th)
    cosd = co[:, :, None] * co[:, None, :] + s[:, :, None] * s[:, None, :]
    sind = s[:, :, None] * co[:, None, :] - co[:, :, None] * s[:, None, :]
    n = q.shape[1]
    S = np.tril(np.ones((n, n)))
    M = np.einsum("ki,bij,jl->bkl", S.T, c * cosd, S)
    H = np.einsum("bij,bj->bi", c * sind, np.cumsum(qd, 1) ** 2) @ S
    return M, H


def _numpy_field(c, P, D, q_d, q, qd):
    """Vectorised plant + PFL stage-1 controller (exact model), q and qd of shape (B, n)."""
    M, H = _numpy_mass_bias(c, q, qd)
    v = -P * (q[:, :-1] - q_d[:-1]) - D * qd[:, :-1]
    qdd_p = -(np.einsum("bj,bj->b", M[:, -1, :-1], v) + H[:, -1]) / M[:, -1, -1]
    return np.concatenate([v, qdd_p[:, None]], 1)


def check_numpy_model(tol=1e-12) -> float:
    """Largest difference of the NumPy M, H from the library's at random AAP1 states."""
    arm, c = preset("AAP1"), coefficients(preset("AAP1"))
    rng = np.random.default_rng(1)
    q, qd = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    M, H = _numpy_mass_bias(c, q, qd)
    err = 0.0
    for i in range(4):
        Mj, Hj = mass_and_bias(arm, jnp.asarray(q[i]), jnp.asarray(qd[i]))
        err = max(err, float(np.abs(M[i] - np.asarray(Mj)).max()), float(np.abs(H[i] - np.asarray(Hj)).max()))
    if err > tol:
        raise AssertionError(f"NumPy baseline model differs from pmlum_jax.model by {err:g}")
    return err


def bench_numpy(batch: int, n_steps: int) -> dict:
    c = coefficients(preset("AAP1"))
    rng = np.random.default_rng(0)
    q = Q0 + rng.normal(0, 0.2, (batch, 3))
    qd = np.zeros_like(q)
    f = lambda t, q, qd: _numpy_field(c, P_GAIN, D_GAIN, QD, q, qd)  # noqa: E731
    t0 = time.perf_counter()
    for k in range(n_steps):
        t = k * DT
        a1 = f(t, q, qd)
        q2, v2 = q + DT / 2 * qd, qd + DT / 2 * a1
        a2 = f(t + DT / 2, q2, v2)
        q3, v3 = q + DT / 2 * v2, qd + DT / 2 * a2
        a3 = f(t + DT / 2, q3, v3)
        q4, v4 = q + DT * v3, qd + DT * a3
        a4 = f(t + DT, q4, v4)
        q, qd = (q + DT / 6 * (qd + 2 * v2 + 2 * v3 + v4), qd + DT / 6 * (a1 + 2 * a2 + 2 * a3 + a4))
    run_s = time.perf_counter() - t0
    return dict(run_s=run_s, rate=batch * n_steps / run_s)


def bench_scipy(n_traj: int, n_steps: int) -> dict:
    from scipy.integrate import solve_ivp

    c = coefficients(preset("AAP1"))
    t_final = n_steps * DT

    def rhs(t, y):
        return np.concatenate([y[3:], _numpy_field(c, P_GAIN, D_GAIN, QD, y[None, :3], y[None, 3:])[0]])

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(n_traj):
        y0 = np.concatenate([Q0 + rng.normal(0, 0.2, 3), np.zeros(3)])
        solve_ivp(rhs, (0, t_final), y0, method="RK45", rtol=1e-8, atol=1e-10)
    run_s = time.perf_counter() - t0
    return dict(run_s=run_s, rate=n_traj * n_steps / run_s)


# name: (function (batch, n_steps) -> dict, batch, n_steps full, n_steps quick); each gives a column
# "x name" of the rates relative to it. Another baseline is one more entry here.
def _baseline(name: str):
    """A baseline of :mod:`analysis.baselines` as ``(batch, n_steps) -> {"run_s", "rate"}``
    (Numba's JIT time apart; the bench's own start states)."""

    def bench(batch: int, n_steps: int) -> dict:
        from analysis import baselines

        fn = getattr(baselines, name)
        q0, qd0 = baselines.start_states(batch)
        fn(q0[:2], qd0[:2], n_steps=2)  # compile (Numba) or warm up
        run_s = float(np.median(_timed(lambda: fn(q0, qd0, n_steps=n_steps), 3)[1]))
        return dict(run_s=run_s, rate=batch * n_steps / run_s)

    return bench


BASELINES = {
    "numpy vectorised RK4": (bench_numpy, 4096, 100, 20),
    "scipy solve_ivp loop": (bench_scipy, 4, 1500, 500),
    "numpy unrolled stage 1": (_baseline("numpy_stage1"), 4096, 300, 20),
    "numpy unrolled full hybrid": (_baseline("numpy_hybrid"), 4096, 150, 20),
}
try:  # the optional extra: pip install -e '.[bench]'
    import numba  # noqa: F401

    BASELINES["numba prange stage 1"] = (_baseline("numba_stage1"), 4096, 1500, 50)
    BASELINES["numba prange full hybrid"] = (_baseline("numba_hybrid"), 4096, 1500, 50)
except ImportError:
    pass


def _single_scenario(dt: float):
    """The paper's AAP1 case A at step ``dt``."""
    c = paper_case("AAP1", "A")
    c.pop("meta")
    return make_scenario(c.pop("arm"), c.pop("q0"), c.pop("q_d"), **c, dt=dt)


def bench_single(t_final: float = 150.0, dt: float = 1e-3, repeats: int = 3) -> dict:
    """One paper AAP1 case A run (metrics only): compile s (first call minus the median run)
    and median run s."""
    scn = _single_scenario(dt)
    n = n_steps_for(t_final, dt)
    first, runs = _timed(lambda: jax.block_until_ready(rollout(scn, n)), repeats)
    run_s = float(np.median(runs))
    return dict(compile_s=max(first - run_s, 0.0), run_s=run_s)


SHIPPED = "batch-level step (as shipped)"
NO_TILES = "a device's whole share at once, no tiles (DEVICE_ROWS = 0)"
APPROACH_ALL = "approach test on every row (APPROACH_LANES = 0)"
NO_LANE_BARRIERS = "no fusion barriers in the event lanes (LANE_BARRIERS = False)"
NO_HOIST = "M's coefficients in every evaluation of M and H (HOIST_COEFFICIENTS = False)"
BEFORE_ROBUST = "none of the three"
LEVERS = {  # name: the trace-time settings of pmlum_jax.simulation it changes from the shipped ones
    SHIPPED: {},
    "mode update on every row (EVENT_LANES = 0)": dict(EVENT_LANES=0),
    "no batch-level skips (BATCH_FLAGS = False)": dict(BATCH_FLAGS=False),
    "neither: every row does all the work": dict(EVENT_LANES=0, BATCH_FLAGS=False),
    APPROACH_ALL: dict(APPROACH_LANES=0),
    NO_LANE_BARRIERS: dict(LANE_BARRIERS=False),
    NO_HOIST: dict(HOIST_COEFFICIENTS=False),
    BEFORE_ROBUST: dict(APPROACH_LANES=0, LANE_BARRIERS=False, HOIST_COEFFICIENTS=False),
    NO_TILES: dict(DEVICE_ROWS=0),
}
ROBUST_LEVERS = (SHIPPED, APPROACH_ALL, NO_LANE_BARRIERS, NO_HOIST, BEFORE_ROBUST)  # also timed on the robust profile


def bench_levers(batch: int, n_steps: int, repeats: int, names=tuple(LEVERS), profile: str = "paper") -> pd.DataFrame:
    """float64 throughput of ``profile`` (:data:`PROFILES`) with each lever of :data:`LEVERS` in
    ``names`` switched off: one executable per setting (a re-trace each), timed in turns so that
    a change of the machine's load hits every setting alike; median of ``repeats`` turns."""
    scn = _scenarios(batch, jnp.float64, profile)
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("rows",))
    scn = jax.device_put(scn, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("rows")))
    token = jnp.ones((), jnp.int32)
    shipped = {k: getattr(simulation, k) for settings in LEVERS.values() for k in settings}
    compiled, compile_s = {}, {}
    try:
        for name in names:
            for k, v in (shipped | LEVERS[name]).items():
                setattr(simulation, k, v)
            jax.clear_caches()
            t = time.perf_counter()
            compiled[name] = simulation._rollout_batch.lower(scn, n_steps, False, token, mesh).compile()
            compile_s[name] = time.perf_counter() - t
    finally:
        for k, v in shipped.items():
            setattr(simulation, k, v)
        jax.clear_caches()
    runs = {name: [] for name in compiled}
    for fn in compiled.values():
        jax.block_until_ready(fn(scn, token))  # warm up
    for _ in range(repeats):
        for name, fn in compiled.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(scn, token))
            runs[name].append(time.perf_counter() - t)
    df = pd.DataFrame(
        [
            dict(
                setting=name,
                profile=profile,
                batch=batch,
                compile_s=compile_s[name],
                run_s=float(np.median(r)),
                rate=batch * n_steps / float(np.median(r)),
                spread=max(r) / min(r),
            )
            for name, r in runs.items()
        ]
    )
    df["x shipped"] = df["rate"] / df["rate"].iloc[0]
    return df


TURNS = {  # the baselines of the targets: bench name -> function of analysis.baselines
    "numba prange full hybrid": "numba_hybrid",
    "numba prange stage 1": "numba_stage1",
    "numpy unrolled full hybrid": "numpy_hybrid",
}


SMALL = 1024  # the smaller batch of the turns: a sweep chunk (the default chunk size)


def _sweep_runner(rows: int, t_final: float, profile: str):
    """``(row-steps, run)``: the ``rows``-row sweep of :func:`sweep_definition` with ``profile``,
    compiled before (a sweep of one chunk of the same size, so that the same function serves it)."""
    d = sweep_definition(rows, t_final, profile=profile)
    chunks = -(-rows // load_definition(d).run.chunk_size)
    run_sweep(sweep_definition(-(-rows // chunks), t_final, profile=profile), progress=False)  # compile
    return rows * n_steps_for(t_final, DT), lambda: run_sweep(d, progress=False)


def bench_turns(batch: int, rounds: int, sweep_rows: int = 0, sweep_rounds: int = 0, t_final: float = 150.0):
    """JAX and the strongest baselines timed in turns: each of ``rounds`` rounds runs every
    implementation once (at its steps of :data:`BASELINES`), so that a change of the machine's
    load hits all of them alike. JAX: float64 and float32 at ``batch``, and the robust profile
    beside the paper profile at ``batch`` and at :data:`SMALL` rows; with ``sweep_rows``, the
    first ``sweep_rounds`` rounds also run the ``sweep_rows``-row, ``t_final`` sweep of
    :func:`sweep_definition` with each profile (in this process, compiled before the rounds).
    Per implementation: the median rate (row-steps per second), the median over rounds of JAX's
    float64 paper-profile rate at ``batch`` divided by its rate in the same round, and for the
    robust profile the median over rounds of its rate over the paper profile's of the same size."""
    from analysis import baselines

    q0, qd0 = baselines.start_states(batch)
    runs = {}  # name: (row-steps of a call, the call, rounds it runs in)
    jax_runs = (
        ("jax float64", jnp.float64, "paper", batch),
        ("jax float32", jnp.float32, "paper", batch),
        ("jax float64 robust", jnp.float64, "robust", batch),
        (f"jax float64, batch {SMALL}", jnp.float64, "paper", SMALL),
        (f"jax float64 robust, batch {SMALL}", jnp.float64, "robust", SMALL),
    )
    for name, dtype, profile, b in jax_runs:
        scn = _scenarios(b, dtype, profile)
        jax.block_until_ready(rollout_batch(scn, 1500))  # compile
        runs[name] = (b * 1500, lambda scn=scn: jax.block_until_ready(rollout_batch(scn, 1500)), rounds)
    for name, function in TURNS.items():
        if name in BASELINES:
            fn, steps = getattr(baselines, function), BASELINES[name][2]
            fn(q0[:2], qd0[:2], n_steps=2)  # compile (Numba) or warm up
            runs[name] = (batch * steps, lambda fn=fn, steps=steps: fn(q0, qd0, n_steps=steps), rounds)
    sweeps = {}
    if sweep_rows:
        for profile in PROFILES:
            name = f"sweep {sweep_rows} rows x {t_final:g} s, {profile} profile"
            runs[name] = (*_sweep_runner(sweep_rows, t_final, profile), sweep_rounds)
            sweeps[profile] = name
    rates = {name: [] for name in runs}
    walls = {name: [] for name in runs}
    for i in range(rounds):
        for name, (row_steps, fn, n) in runs.items():
            if i < n:
                t = time.perf_counter()
                fn()
                walls[name].append(time.perf_counter() - t)
                rates[name].append(row_steps / walls[name][-1])
    jax_rates = np.array(rates["jax float64"])
    pairs = {"jax float64 robust": "jax float64", f"jax float64 robust, batch {SMALL}": f"jax float64, batch {SMALL}"}
    pairs |= {sweeps["robust"]: sweeps["paper"]} if sweeps else {}
    rows = []

    def spread(x):
        return f"{np.min(x):.3g} - {np.max(x):.3g}"

    for name, r in rates.items():
        r = np.array(r)
        paper = pairs.get(name)
        vs_jax = jax_rates[: len(r)] / r
        vs_paper = r / np.array(rates[paper]) if paper else None
        rows.append(
            {
                "impl": name,
                "traj-steps/s (median)": float(np.median(r)),
                "wall s (median)": float(np.median(walls[name])),
                "JAX float64 is (median of rounds)": float(np.median(vs_jax)),
                "JAX float64 is (range of rounds)": spread(vs_jax),
                "x paper profile, same size (median of rounds)": (
                    float(np.median(vs_paper)) if paper else float("nan")
                ),
                "x paper profile, same size (range of rounds)": spread(vs_paper) if paper else "n/a",
            }
        )
    return pd.DataFrame(rows)


def bench_step_cost(rates: dict, cores: int) -> pd.DataFrame:
    """:func:`analysis.hlo.step_cost` of one device's shard (per row of its tiles) of the
    batch-4096 bench (float64 and float32) and of the single run (batch 1, no fusion
    barriers), with the arithmetic rate and the fraction of the AVX arithmetic peak at the
    measured ``rates`` ({(dtype name, batch): rate})."""
    ghz = hlo.clock_ghz()
    rows = []
    for name, dtype, batch in (("float64", jnp.float64, 4096), ("float32", jnp.float32, 4096), ("float64", None, 1)):
        if batch == 1:
            c = paper_case("AAP1", "A")
            c.pop("meta")
            cost = hlo.step_cost_single(make_scenario(c.pop("arm"), c.pop("q0"), c.pop("q_d"), **c, dt=1e-3))
        else:
            cost = hlo.step_cost(_scenarios(batch // len(jax.devices()), dtype))
        row = dict(dtype=name, batch=batch, **{k: f"{lo:.4g} - {hi:.4g}" for k, (lo, hi) in cost.row().items()})
        rate = rates.get((name, batch))
        if rate and ghz:
            lo, hi = cost.row()["arithmetic element-ops"]
            peak = hlo.peak_flops(min(cores, batch), ghz, lanes=4 if name == "float64" else 8)
            row["arith op/s"] = f"{rate * lo:.3g} - {rate * hi:.3g}"
            row["of AVX peak"] = f"{rate * lo / peak:.0%} - {rate * hi / peak:.0%}"
            lo_b, hi_b = cost.row()["bytes"]
            row["GB/s moved"] = f"{rate * lo_b / 1e9:.3g} - {rate * hi_b / 1e9:.3g}"
        rows.append(row)
    return pd.DataFrame(rows), ghz


_LOOP = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}"
_COPIES = "--xla_cpu_copy_insertion_use_region_analysis=true"
SETTINGS = {  # process-wide XLA settings, each run in a fresh process; the first is what pmlum_jax sets
    "AVX, whole-loop compilation, no copies through conditionals (shipped)": f"--xla_cpu_max_isa=AVX {_LOOP} {_COPIES}",
    "AVX, whole-loop, XLA's default copies": f"--xla_cpu_max_isa=AVX {_LOOP}",
    "AVX, kernel by kernel (XLA's default loops)": f"--xla_cpu_max_isa=AVX {_COPIES}",
    "AVX2 (with FMA), whole-loop": f"--xla_cpu_max_isa=AVX2 {_LOOP} {_COPIES}",
    "AVX512, whole-loop": f"--xla_cpu_max_isa=AVX512 {_LOOP} {_COPIES}",
    "no ISA cap (the CPU's), whole-loop": f"{_LOOP} {_COPIES}",
}


def _settings_probe(batch: int, n_steps: int, repeats: int) -> dict:
    """In this process (its XLA flags): the float64 rate at ``batch``, the single 150 s run at
    dt 1 ms, and whether three rows give the same bits at batch ``batch``, in a batch of 5 and
    alone (150 s of the bench's scenario)."""
    r = bench_jax(batch, jnp.float64, n_steps, repeats)
    single = bench_single(150.0, repeats=repeats)
    scn = _scenarios(batch, jnp.float64)
    big = rollout_batch(scn, 15000)
    small = rollout_batch(jax.tree.map(lambda x: x[:5], scn), 15000)
    alone = [rollout(jax.tree.map(lambda x, i=i: x[i], scn), 15000)[0] for i in range(3)]
    same = all(
        np.array_equal(np.asarray(big[k][i]), np.asarray(v), equal_nan=True)
        and np.array_equal(np.asarray(small[k][i]), np.asarray(v), equal_nan=True)
        for i in range(3)
        for k, v in alone[i].items()
    )
    return dict(rate=r["rate"], compile_s=r["compile_s"], single_run_s=single["run_s"], rows_reproducible=same)


_PRINT = "import json, analysis.bench as b; print(json.dumps"


def _fresh_process(code: str, flags: str | None = None, cache: str = "0", **env) -> subprocess.CompletedProcess:
    """``code`` run in a fresh Python process (``flags``: its whole ``XLA_FLAGS``, with
    pmlum_jax's own left out; ``cache``: its ``PMLUM_JAX_CACHE``; ``env``: more variables)."""
    env = dict(os.environ, PMLUM_JAX_CACHE=cache, **env)
    if flags is not None:
        devices = f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
        env.update(PMLUM_JAX_XLA_FLAGS="0", XLA_FLAGS=f"{devices} {flags}")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT, env=env)


def _fresh(code: str, flags: str | None = None, cache: str = "0") -> dict:
    """The JSON last printed by ``code`` in :func:`_fresh_process`."""
    return json.loads(_fresh_process(code, flags, cache).stdout.strip().splitlines()[-1])


def _compile_split_probe(batch: int, n_steps: int) -> dict:
    """In this process (empty caches): seconds to trace, lower and compile (XLA) the batch-``batch``
    rollout of :func:`_scenarios` and the single 150 s run at dt 1 ms (jax's staged API)."""
    out = {}
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("rows",))
    batch_scn = simulation._pad_rows(_scenarios(batch, jnp.float64), (-batch) % len(jax.devices()))
    single = _single_scenario(1e-3)
    for name, fn, args in (
        (
            f"rollout_batch, batch {batch}",
            simulation._rollout_batch,
            (batch_scn, n_steps, False, jnp.ones((), jnp.int32), mesh),
        ),
        ("rollout, one 150 s run at dt 1 ms", rollout, (single, 150_000)),
    ):
        t0 = time.perf_counter()
        traced = fn.trace(*args)
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()
        lowered.compile()
        out[name] = dict(trace_s=t1 - t0, lower_s=t2 - t1, xla_s=time.perf_counter() - t2)
    return out


def _hlo_pass_seconds(log: str) -> dict:
    """Per module, the seconds from its first to its last HLO-pass line of an XLA log written
    with ``TF_CPP_VMODULE=hlo_pass_pipeline=1`` (one compile after another)."""
    spans, module = {}, None
    for line in log.splitlines():
        m = re.match(r"I\d{4} (\d+):(\d+):([\d.]+) .*hlo_pass_pipeline", line)
        if not m:
            continue
        name = re.search(r"on module (\S+):", line)
        module = name.group(1) if name else module
        t = 3600 * int(m.group(1)) + 60 * int(m.group(2)) + float(m.group(3))
        first, _ = spans.get(module, (t, t))
        spans[module] = (first, t)
    return {k: b - a for k, (a, b) in spans.items()}


def bench_compile_split(batch: int, n_steps: int) -> pd.DataFrame:
    """Where a cold compile goes: tracing, lowering, XLA's HLO passes and its backend (buffer
    assignment, LLVM IR emission, LLVM's optimisation at its default level and machine code), each
    function compiled in a fresh process with an empty cache. The HLO passes are timed from XLA's
    log of them; a second fresh process with ``--xla_backend_optimization_level=0`` gives the XLA
    compile without LLVM's optimisation (whose code runs several times slower)."""
    code = f"{_PRINT}(b._compile_split_probe({batch}, {n_steps})))"
    shipped = " ".join(f for f in host_settings()["xla_flags_added"] if "device_count" not in f)
    run = _fresh_process(code, TF_CPP_MIN_LOG_LEVEL="0", TF_CPP_VMODULE="hlo_pass_pipeline=1")
    times = json.loads(run.stdout.strip().splitlines()[-1])
    hlo_s = _hlo_pass_seconds(run.stderr)
    modules = {n: s for n, s in hlo_s.items() if "rollout" in n}
    o0 = _fresh(code, f"{shipped} --xla_backend_optimization_level=0")
    rows = []
    for (name, t), hlo_passes in zip(times.items(), [modules.get("jit__rollout_batch"), modules.get("jit_rollout")]):
        hp = float("nan") if hlo_passes is None else hlo_passes
        rows.append(
            {
                "function": name,
                "trace s": t["trace_s"],
                "lower s": t["lower_s"],
                "XLA HLO passes s": hp,
                "XLA backend s (IR, LLVM, machine code)": t["xla_s"] - hp,
                "total s": t["trace_s"] + t["lower_s"] + t["xla_s"],
                "XLA s at LLVM level 0": o0[name]["xla_s"],
            }
        )
    return pd.DataFrame(rows)


def bench_settings(batch: int, n_steps: int, repeats: int) -> pd.DataFrame:
    """What the process-wide settings of ``pmlum_jax/host.py`` cost or buy: :func:`_settings_probe`
    in a fresh process per entry of :data:`SETTINGS`."""
    code = f"{_PRINT}(b._settings_probe({batch}, {n_steps}, {repeats})))"
    df = pd.DataFrame([dict(setting=name, **_fresh(code, flags)) for name, flags in SETTINGS.items()])
    df["x shipped"] = df["rate"] / df["rate"].iloc[0]
    return df


def _sweep_wall(rows: int, t_final: float) -> dict:
    """In this process: the wall time of a ``rows``-row sweep (chunk size the default), compile included."""
    t = time.perf_counter()
    out = run_sweep(sweep_definition(rows, t_final), progress=False)
    return dict(wall_s=time.perf_counter() - t, statuses=out["status"].value_counts().to_dict())


def bench_cache(batch: int, n_steps: int, rows: int, t_final: float) -> pd.DataFrame:
    """The first call at ``batch`` and a ``rows``-row sweep, each in two fresh processes that
    share a new compilation cache: the first compiles, the next loads (what a user's second
    run of the same shapes gets)."""
    rows_out = []
    with tempfile.TemporaryDirectory() as cache:
        for label in ("first process (compiles)", "next process (loads from the cache)"):
            call = _fresh(f"{_PRINT}(b.bench_jax({batch}, b.jnp.float64, {n_steps}, 1)))", cache=cache)
            sweep = _fresh(f"{_PRINT}(b._sweep_wall({rows}, {t_final})))", cache=cache)
            rows_out.append(
                {
                    "process": label,
                    f"compile s, batch {batch}": call["compile_s"],
                    f"sweep {rows} rows, wall s": sweep["wall_s"],
                    "statuses": sweep["statuses"],
                }
            )
    return pd.DataFrame(rows_out)


def sweep_definition(rows: int, t_final: float, chunk_size: int | None = None, profile: str = "paper") -> dict:
    """The bench's sweep: the bench scenario's initial PL angles and velocities at random, with
    the controller settings of ``profile`` (:data:`PROFILES`); ``chunk_size`` None: the default
    of sweep definitions."""
    run = {"dt": DT, "t_final": t_final, "samples": rows} | ({"chunk_size": chunk_size} if chunk_size else {})
    return {
        "name": "bench",
        "seed": 0,
        "preset": "AAP1",
        "case": "A",
        "base": dict(PROFILES[profile]),
        "run": run,
        "axes": {"q0_3": {"uniform": [0.5, 1.1]}, "qd0_3": {"uniform": [-0.05, 0.05]}},
    }


def peak_memory_mb(rows: int) -> float:
    """Peak RSS of a fresh process running a ``rows``-row sweep (1 s horizon), in MB.

    Read from the child's own ``VmHWM``: ``ru_maxrss`` would carry the parent's peak over
    the fork.
    """
    code = (
        "import json, re, pmlum_jax.sweep as s, analysis.bench as b; "
        f"df = s.run_sweep(b.sweep_definition({rows}, 1.0), progress=False); "
        "kb = int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1)); "
        "print(json.dumps([len(df), kb]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    n, kb = json.loads(out.stdout.strip().splitlines()[-1])
    assert n == rows
    return kb / 1024


def run(quick: bool = False, repeats: int = 3) -> tuple[pd.DataFrame, dict]:
    """All measurements; ``quick`` shrinks every size for a smoke test (one JAX batch, no
    single-run and memory measurements: each compilation costs seconds). In this process the
    compilation cache is off, so every compile time is a compilation; :func:`bench_cache`
    measures what the cache gives a user's next process."""
    cached = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        return _run(quick, repeats)
    finally:
        jax.config.update("jax_enable_compilation_cache", cached)


JAX_PAPER = ("jax float64", "jax float32")  # the paper profile's rows of the table


def _run(quick: bool, repeats: int) -> tuple[pd.DataFrame, dict]:
    steps = 200 if quick else 1500
    rows = []
    sizes = (
        ((jnp.float64, "float64", "paper", (8,)), (jnp.float64, "float64", "robust", (8,)))
        if quick
        else (
            (jnp.float64, "float64", "paper", (1, 256, SMALL, 4096)),
            (jnp.float64, "float64", "robust", (1, SMALL, 4096)),
            (jnp.float32, "float32", "paper", (1, 256, 4096)),
        )
    )
    for dtype, name, profile, batches in sizes:
        for batch in batches:
            r = bench_jax(batch, dtype, steps if batch > 1 else 10 * steps, repeats, profile)
            rows.append(dict(impl=f"jax {name}" + (f" {profile}" if profile != "paper" else ""), batch=batch, **r))
    for name, (fn, batch, n_full, n_quick) in BASELINES.items():
        b = min(batch, 256) if quick and batch > 4 else (1 if quick else batch)
        rows.append(dict(impl=name, batch=b, compile_s=0.0, **fn(b, n_quick if quick else n_full)))
    df = pd.DataFrame(rows)
    ref = df.set_index("impl")["rate"]
    for name in BASELINES:
        df[f"x {name}"] = df["rate"] / ref[name]
    extra = {"numpy baseline model vs pmlum_jax.model (max abs diff)": check_numpy_model()}
    rates = {(i.split()[1], b): v for (i, b), v in df.set_index(["impl", "batch"])["rate"].items() if i in JAX_PAPER}
    if not quick:
        single = bench_single(150.0, repeats=repeats)
        extra["single AAP1 A run, 150 s at dt 1 ms (paper profile): compile s"] = single["compile_s"]
        extra["single AAP1 A run, 150 s at dt 1 ms (paper profile): run s (median)"] = single["run_s"]
        rates[("float64", 1)] = 150_000 / single["run_s"]
        extra["turns"] = bench_turns(4096, 2 * repeats + 1, 10_000, repeats)
        tiles = bench_levers(32768, steps // 5, 2 * repeats + 1, (SHIPPED, NO_TILES))
        robust = bench_levers(SMALL, steps, 2 * repeats + 1, ROBUST_LEVERS, "robust")
        paper = bench_levers(4096, steps, 2 * repeats + 1)
        extra["levers"] = pd.concat([paper, tiles, robust], ignore_index=True)
        extra["settings"] = bench_settings(4096, steps, repeats)
        extra["compile split"] = bench_compile_split(4096, steps)
        extra["cache"] = bench_cache(4096, steps, 10_000, 150.0)
        extra["peak RSS of a 100000-row sweep: MB"] = peak_memory_mb(100_000)
    else:
        extra["sweep 16 rows x 2 s, in this process: wall s"] = _sweep_wall(16, 2.0)["wall_s"]
    extra["step cost"], extra["clock GHz"] = bench_step_cost(rates, os.cpu_count() or 1)
    extra["devices"] = [str(d) for d in jax.devices()]
    return df, extra


def targets(df: pd.DataFrame, extra: dict) -> pd.DataFrame:
    """The measured figures next to the targets (float64, batch 4096, the same run)."""
    comp = df[(df["impl"] == "jax float64") & (df["batch"] == 4096)]["compile_s"].iloc[0]
    cache = extra["cache"].set_index("process")
    first, nxt = cache.index
    sweep = "sweep 10000 rows, wall s"
    single = extra["single AAP1 A run, 150 s at dt 1 ms (paper profile): run s (median)"]
    t = extra["turns"].set_index("impl")
    turns, turns_range = t["JAX float64 is (median of rounds)"], t["JAX float64 is (range of rounds)"]
    robust, robust_range = (
        t["x paper profile, same size (median of rounds)"],
        t["x paper profile, same size (range of rounds)"],
    )
    single_compile = extra["single AAP1 A run, 150 s at dt 1 ms (paper profile): compile s"]
    small = f"jax float64 robust, batch {SMALL}"
    nb, n1, npy = "numba prange full hybrid", "numba prange stage 1", "numpy unrolled full hybrid"
    rows = [  # figure, measured, target, range of the rounds (timed in turns)
        (
            "robust / paper profile, batch 4096 (timed in turns)",
            robust["jax float64 robust"],
            ">= 0.85",
            robust_range["jax float64 robust"],
        ),
        (f"robust / paper profile, batch {SMALL} (timed in turns)", robust[small], ">= 0.85", robust_range[small]),
        ("x numba prange full hybrid (timed in turns)", turns[nb], ">= 1.0 in every run", turns_range[nb]),
        ("x numba prange stage 1 (timed in turns)", turns[n1], ">= 1.0", turns_range[n1]),
        ("x numpy unrolled full hybrid (timed in turns)", turns[npy], ">= 10", turns_range[npy]),
        ("float32 / float64 (timed in turns)", 1 / turns["jax float32"], ">= 1.8", ""),
        ("compile s, batch 4096", comp, "<= 3", ""),
        ("  the same, a user's next process (compilation cache)", cache.loc[nxt, "compile s, batch 4096"], "<= 3", ""),
        ("compile s, one 150 s run at dt 1 ms", single_compile, "<= 2", ""),
        ("one 150 s run at dt 1 ms, s after compile", single, "<= 0.3", ""),
        ("10 000-row 150 s sweep, s wall with compile (fresh process)", cache.loc[first, sweep], "<= 15", ""),
        ("  the same, a user's next process (compilation cache)", cache.loc[nxt, sweep], "<= 15", ""),
    ]
    return pd.DataFrame(rows, columns=["figure", "measured", "target", "range of the rounds"])


def _v(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


HARDWARE_SWEEPS = {  # label -> sweep file: the robust profile on the ideal loop, and on the laboratory arm
    "robust profile, ideal loop (mc_aap1_robust.toml)": "mc_aap1_robust",
    "robust profile, laboratory arm (mc_aap1_hardware.toml)": "mc_aap1_hardware",
}
HARDWARE_MARK = ("<!-- hardware loop: python -m analysis.bench --hardware -->", "<!-- /hardware loop -->")


def bench_hardware(rows: int = 1024, steps: int = 1000, rounds: int = 5) -> pd.DataFrame:
    """The laboratory arm's loop (every uncertainty on, a 1 kHz sampled controller) against
    the robust profile's ideal loop, ``rows`` rows of each sweep file (more draws per grid
    point where the file has fewer), ``steps`` steps, timed in turns over ``rounds`` rounds:
    the median rate and the median over rounds of its ratio to the ideal loop's."""
    from pmlum_jax.sweep import read_toml

    definitions = {}
    for label, name in HARDWARE_SWEEPS.items():
        raw = read_toml(ROOT / "sweeps" / f"{name}.toml")
        raw["run"] = dict(raw["run"], samples=-(-rows // 4))  # four disturbance levels
        definitions[label] = raw
    runs = time_in_turns(definitions, rows, steps, rounds)
    ideal = np.array(next(iter(runs.values()))[1])
    return pd.DataFrame(
        [
            {
                "loop": label,
                "rows": rows,
                "first call s (compile and one run)": first,
                "traj-steps/s (median)": float(np.median(r)),
                "x ideal loop (median of rounds)": float(np.median(np.array(r) / ideal)),
                "x ideal loop (range of rounds)": _range(np.array(r) / ideal),
            }
            for label, (first, r) in runs.items()
        ]
    )


def _range(x) -> str:
    return f"{np.min(x):.3g} - {np.max(x):.3g}"


def hardware_section(table: pd.DataFrame) -> list[str]:
    return [
        HARDWARE_MARK[0],
        "## The laboratory arm's loop",
        "",
        "`sweeps/mc_aap1_hardware.toml` (a 1 kHz sampled controller on encoder readings with a delay, "
        "finite-difference velocities, torque limit, motor lag, friction on every joint, model error per "
        "field) against the robust profile's ideal loop (`sweeps/mc_aap1_robust.toml`), the same number of "
        "rows of each, timed in turns in one process; rates in trajectory-steps per second "
        f"({machine_line()}, load average {os.getloadavg()[0]:.2f} at the end). With every uncertainty off "
        "a run is the ideal loop: its lowered XLA program is the one of the code before the uncertainties "
        "existed, text for text (paper, robust and robust with model error).",
        "",
        md(table),
        "",
        HARDWARE_MARK[1],
    ]


def splice_hardware(page: str, table: pd.DataFrame) -> str:
    """``page`` with its hardware-loop section replaced (or appended)."""
    return splice(page, HARDWARE_MARK, "\n".join(hardware_section(table)))


def main(argv=None) -> dict:
    p = parser(__doc__)
    p.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (median; default 3)")
    p.add_argument(
        "--hardware", action="store_true", help="only the laboratory arm's loop: its section of the page, rewritten"
    )
    a = p.parse_args(argv)
    out = out_dir(a)
    (out / NAME).mkdir(exist_ok=True)
    if a.hardware:
        table = bench_hardware(*((64, 100, 1) if a.quick else (1024, 1000, 2 * a.repeats + 1)))
        table.to_csv(out / NAME / "hardware.csv", index=False)
        page = out / f"{NAME}.md"
        page.write_text(splice_hardware(page.read_text() if page.exists() else "# Performance\n", table))
        print(md(table))
        return {"hardware": table}
    clock = Timer()
    c = cpu()
    load0 = os.getloadavg()[0]
    df, extra = run(quick=a.quick, repeats=a.repeats)
    extra["load average (1 min) at the start and the end"] = (
        f"{load0:.2f}, {os.getloadavg()[0]:.2f} on {c['cores']} cores"
    )
    df.to_csv(out / NAME / "bench.csv", index=False)
    table = df.rename(columns={"rate": "traj-steps/s", "run_s": "run s (median)", "compile_s": "compile s"})
    r = df.set_index(["impl", "batch"])["rate"]
    big = max(b for i, b in r.index if i == "jax float64")
    ref = df.set_index("impl")["rate"]
    hs = c["host_settings"]
    lines = [
        "# Performance",
        "",
        f"Measured by `python -m analysis.bench` on **{c['model']}** ({c['cores']} cores; ISA flags "
        f"{c['isa']}; {c['system']}; {c['devices']} XLA host device(s); JAX {c['jax']}). XLA flags added by "
        f"`import pmlum_jax`: {' '.join(hs.get('xla_flags_added', [])) or 'none'} (docs: `pmlum_jax/host.py`), "
        "so XLA generates AVX code without FMA whatever the CPU offers, for bitwise-reproducible rows.",
        "",
        "What is measured: the full two-stage AAP1 closed loop (stage 1, switching, steering with sb_margin = 0.3 "
        "and link-m feedback; random initial angles) through `pmlum_jax.rollout_batch`, in trajectory-steps per "
        f"second, compile time apart, median of {a.repeats} runs, against baselines run in the same process: "
        "the loops a good engineer would write (`analysis/baselines.py`, each checked against the engine in "
        "`tests/test_baselines.py`): NumPy over the batch with the closed form unrolled into (B,) vectors "
        "(stage 1, and the full hybrid controller with switching, steering, link-m feedback and the same "
        "metrics), Numba `@njit(parallel=True)` with `prange` over trajectories (the same two); and two older, weaker "
        "ones kept for continuity: a NumPy RK4 with `einsum` over (B, n, n) (stage 1) and a SciPy `solve_ivp` "
        "(RK45, rtol 1e-8) loop per trajectory (stage 1, counted in equivalent steps of dt = 10 ms). These "
        "machines are shared and noisy: `spread` is the slowest over the fastest of the timed repeats; other "
        "processes on the machine slow whole runs down alike, which no spread shows, so compare rows of one run "
        "only.",
        "",
        md(table),
        "",
        f"- float64 at batch {big}: **{r[('jax float64', big)]:.3g} trajectory-steps/s**, "
        f"{r[('jax float64', big)] / ref['numpy vectorised RK4']:.3g} x the NumPy baseline and "
        f"{r[('jax float64', big)] / ref['scipy solve_ivp loop']:.3g} x the SciPy loop"
        + (f"; float32 {r[('jax float32', big)]:.3g}." if ("jax float32", big) in r.index else "."),
        "- against the baselines a good engineer would write (`analysis/baselines.py`, checked against "
        "the engine in `tests/test_baselines.py`): "
        + "; ".join(
            f"{r[('jax float64', big)] / ref[name]:.2g} x {name}"
            for name in BASELINES
            if "unrolled" in name or "numba" in name
        )
        + " (the Numba loops need the `bench` extra).",
    ]
    if ("jax float64 robust", big) in r.index:
        lines.append(
            "- the robust profile (every remedy on: what the README's first command, the Monte Carlo study and the "
            "tuner run), on the same rows: "
            + "; ".join(
                f"batch {b}: {r[('jax float64 robust', b)]:.3g} trajectory-steps/s, "
                f"{r[('jax float64 robust', b)] / r[('jax float64', b)]:.2f} x the paper profile"
                for i, b in r.index
                if i == "jax float64 robust" and ("jax float64", b) in r.index
            )
            + " (run minutes apart; the ratios of the targets are timed in turns; the robust rows run the paper "
            "rows' executable, so their compile time is 0)."
        )
    if not a.quick:
        lines += ["", "## Against the targets of the performance issue", "", md(targets(df, extra)), ""]
    tables = {
        k: extra.pop(k) for k in ("turns", "levers", "settings", "compile split", "cache", "step cost") if k in extra
    }
    lines += [f"- {k}: {_v(v)}" for k, v in extra.items()]
    sections = (
        (
            "turns",
            "Head to head, timed in turns",
            "The table above times each implementation on its own, minutes apart, on a shared machine. Here JAX "
            "(batch 4096; the paper and the robust profile also at batch 1024, a sweep chunk) and the baselines of "
            "the targets run one after another in each round, so a change of load hits all alike; the ratios of the "
            "targets are the medians over the rounds, beside the range of the rounds. The 10 000-row, 150 s sweeps "
            "(chunk size the default, "
            "compiled before the rounds) run in the first rounds only (as many as the repeats); their rate is "
            "row-steps per second of wall time:",
        ),
        (
            "levers",
            "What each lever of the step buys",
            "The full hybrid, float64, at batch 4096 (and 32 768 for the tiles; the robust profile at batch 1024, "
            "a sweep chunk, for the levers it needs), with the batch-level step's levers switched off one at a time "
            "(trace-time settings of `pmlum_jax/simulation.py`; every setting gives the same bits, "
            "`tests/test_events.py`):",
        ),
        (
            "settings",
            "What the process-wide settings cost and buy",
            "`import pmlum_jax` caps XLA at AVX without FMA, for bitwise-reproducible rows, and has XLA compile a "
            "whole rollout loop as one function instead of dispatching each kernel of the step on its own, "
            "without the copies XLA otherwise makes of every value a conditional hands through "
            "(`pmlum_jax/host.py`). Each row below is a fresh process with other settings: the float64 rate at "
            "batch 4096, the single 150 s run at dt 1 ms, and whether three rows of the bench give the same bits "
            "in that batch, in a batch of 5 and alone (150 s each).",
        ),
        (
            "compile split",
            "Where a cold compile goes",
            "Each function compiled cold in a fresh process (empty caches), with jax's staged API: tracing to a "
            "jaxpr, lowering to StableHLO, then XLA: its HLO passes (timed from XLA's own log of them) and its "
            "backend, the rest of the XLA compile (buffer assignment, LLVM IR emission, LLVM's optimisation and "
            "machine code). The last column is the XLA compile of another fresh process with LLVM's optimisation "
            "off (`--xla_backend_optimization_level=0`), whose code runs several times slower: the difference is "
            "LLVM's optimisation.",
        ),
        (
            "cache",
            "The compilation cache",
            "`import pmlum_jax` keeps XLA's compiled executables on disk (`pmlum_jax/host.py`). Two fresh processes "
            "share a new, empty cache: the first call at batch 4096 (trace and compile, or load) and the 10 000-row, "
            "150 s sweep of the targets (chunk size the default, compile included):",
        ),
    )
    names = {"rate": "traj-steps/s", "run_s": "run s (median)", "single_run_s": "single run s"}
    for key, title, text in sections:
        if key in tables:
            lines += ["", f"## {title}", "", text, "", md(tables[key].rename(columns=names))]
    lines += [
        "",
        "## Where the time goes",
        "",
        "Read from the HLO XLA compiles for one device's shard (`analysis/hlo.py`): kernels per step of one of its "
        "tiles (fusions and other "
        "non-trivial instructions) per step, element-ops (arithmetic, comparisons, selects inside them, "
        "recomputation included) and bytes read and written by the kernels, per trajectory-step. A conditional "
        "runs one branch, so each count is the range from the cheapest to the dearest branch of every one. "
        "The peak assumes 2 vector add/multiply ports of 4 float64 (8 float32) lanes per core at the clock "
        f"measured by a dependent integer chain ({_v(extra.get('clock GHz'))} GHz); XLA is held to AVX without FMA.",
        "",
        md(tables["step cost"]),
    ]
    notes = []
    if ("jax float64", 1) in r.index:
        notes.append(
            f"At batch 1 the JAX loop runs {r[('jax float64', 1)]:.3g} trajectory-steps/s, "
            f"{r[('jax float64', 1)] / ref['numpy vectorised RK4']:.2g} x the vectorised NumPy baseline."
        )
    lines += [""] + notes + ["", f"Table as CSV: [performance/bench.csv]({NAME}/bench.csv).", ""]
    lines += [NOTES.read_text().rstrip("\n")]  # hand-written, kept beside the generated tables
    lines += footer("bench", a.quick, clock())
    hardware = bench_hardware(*((64, 100, 1) if a.quick else (1024, 1000, 2 * a.repeats + 1)))
    hardware.to_csv(out / NAME / "hardware.csv", index=False)
    (out / f"{NAME}.md").write_text(splice_hardware("\n".join(lines), hardware))
    print("\n".join(lines))
    return dict(table=df, extra=extra, cpu=c, page=out / f"{NAME}.md", machine=machine_line(c))


if __name__ == "__main__":
    main()
