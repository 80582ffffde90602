"""``pmlum bench``: throughput of the two-stage closed loop against baselines run alongside.

Measures, in one process, the full hybrid AAP1 closed loop (stage 1, switching, steering) as
trajectory-steps per second at batch 1, 256 and 4096 in float64 and float32 (compile time
apart, median of repeats), against two baselines implemented here:

* a NumPy RK4 vectorised over the batch, integrating the same plant and PFL controller
  with the stage-1 law only (no switching logic, no steering input), so it does less work
  per step than the JAX loop;
* SciPy ``solve_ivp`` (RK45, rtol 1e-8) per trajectory on the same stage-1 closed loop,
  counted in equivalent steps of ``dt``.

Then the sweep targets: a 10 000-row, 150 s AAP1 sweep at dt = 10 ms (wall time), and the
peak resident memory of a 100 000-row sweep (a separate process; memory is flat in the
horizon, so a 1 s horizon is used).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from .model import coefficient_terms, preset
from .cases import PAPER, paper_case
from .simulation import _rollout_batch, make_scenario, n_steps_for, rollout
from .sweep import run_sweep

QD = np.array(PAPER["AAP1"]["q_d"])
Q0 = np.array(PAPER["AAP1"]["q0"])
DT = 0.01


def _scenarios(batch: int, dtype):
    rng = np.random.default_rng(0)
    arm = preset("AAP1")
    base = make_scenario(arm, Q0, QD, P=1.01, D=1.775, sb_margin=0.3, link_m_feedback=True,
                         dt=DT, dtype=dtype)
    scn = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape) + 0, base)
    return scn._replace(q0=scn.q0 + jnp.asarray(rng.normal(0, 0.2, (batch, 3)), scn.q0.dtype))


def bench_jax(batch: int, dtype, n_steps: int, repeats: int = 3) -> dict:
    scn = _scenarios(batch, dtype)
    devices = jax.devices()
    if len(devices) > 1 and batch % len(devices) == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        scn = jax.device_put(scn, NamedSharding(Mesh(np.array(devices), ("b",)), PartitionSpec("b")))
    token = jnp.ones((), jnp.int32)  # see simulation.rollout_batch
    t = time.perf_counter()
    compiled = _rollout_batch.lower(scn, n_steps, False, token).compile()
    compile_s = time.perf_counter() - t
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(scn, token))
        runs.append(time.perf_counter() - t)
    run_s = float(np.median(runs))
    return dict(compile_s=compile_s, run_s=run_s, rate=batch * n_steps / run_s)


def _aap1_coefficients() -> np.ndarray:
    """``c_ij`` of the absolute-angle mass matrix of AAP1 as a NumPy (n, n) array."""
    return np.array(jax.tree.map(np.asarray, coefficient_terms(preset("AAP1"))))


def _numpy_field(c, P, D, q_d, q, qd):
    """Vectorised plant + PFL stage-1 controller (exact model), q and qd of shape (B, n)."""
    n = q.shape[1]
    th = np.cumsum(q, 1)
    s, co = np.sin(th), np.cos(th)
    cosd = co[:, :, None] * co[:, None, :] + s[:, :, None] * s[:, None, :]
    sind = s[:, :, None] * co[:, None, :] - co[:, :, None] * s[:, None, :]
    S = np.tril(np.ones((n, n)))
    M = np.einsum("ki,bij,jl->bkl", S.T, c * cosd, S)
    H = np.einsum("bij,bj->bi", c * sind, np.cumsum(qd, 1) ** 2) @ S
    v = -P * (q[:, :-1] - q_d[:-1]) - D * qd[:, :-1]
    qdd_p = -(np.einsum("bj,bj->b", M[:, -1, :-1], v) + H[:, -1]) / M[:, -1, -1]
    return np.concatenate([v, qdd_p[:, None]], 1)


def bench_numpy(batch: int, n_steps: int) -> dict:
    c = _aap1_coefficients()
    rng = np.random.default_rng(0)
    q = Q0 + rng.normal(0, 0.2, (batch, 3))
    qd = np.zeros_like(q)
    f = lambda t, q, qd: _numpy_field(c, 1.01, 1.775, QD, q, qd)  # noqa: E731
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


def bench_scipy(n_traj: int, t_final: float) -> dict:
    from scipy.integrate import solve_ivp

    c = _aap1_coefficients()

    def rhs(t, y):
        return np.concatenate([y[3:], _numpy_field(c, 1.01, 1.775, QD, y[None, :3], y[None, 3:])[0]])

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(n_traj):
        y0 = np.concatenate([Q0 + rng.normal(0, 0.2, 3), np.zeros(3)])
        solve_ivp(rhs, (0, t_final), y0, method="RK45", rtol=1e-8, atol=1e-10)
    run_s = time.perf_counter() - t0
    return dict(run_s=run_s, rate=n_traj * round(t_final / DT) / run_s)


def bench_single(t_final: float = 150.0, dt: float = 1e-3, repeats: int = 3) -> dict:
    """One paper AAP1 case A run (metrics only): compile time and median run time."""
    c = paper_case("AAP1", "A")
    c.pop("meta")
    scn = make_scenario(c.pop("arm"), c.pop("q0"), c.pop("q_d"), **c, dt=dt)
    n = n_steps_for(t_final, dt)
    t = time.perf_counter()
    compiled = rollout.lower(scn, n).compile()
    compile_s = time.perf_counter() - t
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(scn))
        runs.append(time.perf_counter() - t)
    return dict(compile_s=compile_s, run_s=float(np.median(runs)))


def _sweep_def(rows: int, t_final: float) -> dict:
    return {"name": "bench", "seed": 0, "preset": "AAP1", "case": "A",
            "base": {"sb_margin": 0.3, "link_m_feedback": True},
            "run": {"dt": DT, "t_final": t_final, "chunk_size": 2048, "samples": rows},
            "axes": {"q0_3": {"uniform": [0.5, 1.1]}, "qd0_3": {"uniform": [-0.05, 0.05]}}}


def peak_memory_mb(rows: int) -> float:
    """Peak RSS of a fresh process running a ``rows``-row sweep (1 s horizon), in MB.

    Read from the child's own ``VmHWM``: ``ru_maxrss`` would carry the parent's peak over
    the fork.
    """
    code = ("import json, re, pmlum_jax.sweep as s, pmlum_jax.bench as b; "
            f"df = s.run_sweep(b._sweep_def({rows}, 1.0), progress=False); "
            "kb = int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1)); "
            "print(json.dumps([len(df), kb]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    n, kb = json.loads(out.stdout.strip().splitlines()[-1])
    assert n == rows
    return kb / 1024


def run(quick: bool = False) -> tuple[pd.DataFrame, dict]:
    """All measurements; ``quick`` shrinks every size for a smoke test."""
    steps = 200 if quick else 1500
    rows = []
    for dtype, name in ((jnp.float64, "float64"), (jnp.float32, "float32")):
        for batch in ((1, 64) if quick else (1, 256, 4096)):
            r = bench_jax(batch, dtype, steps if batch > 1 else 10 * steps)
            rows.append(dict(impl=f"jax {name}", batch=batch, **r))
    nb = 256 if quick else 4096
    rows.append(dict(impl="numpy vectorised RK4", batch=nb, compile_s=0.0, **bench_numpy(nb, 20 if quick else 100)))
    rows.append(dict(impl="scipy solve_ivp loop", batch=1, compile_s=0.0, **bench_scipy(1 if quick else 4, 5.0 if quick else 15.0)))
    df = pd.DataFrame(rows)
    ref = df.set_index("impl")["rate"]
    df["x numpy"] = df["rate"] / ref["numpy vectorised RK4"]
    df["x scipy"] = df["rate"] / ref["scipy solve_ivp loop"]
    single = bench_single(15.0 if quick else 150.0)
    extra = {f"single AAP1 A run, {15 if quick else 150} s at dt 1 ms: compile s": single["compile_s"],
             "  ... run s (median)": single["run_s"]}
    n_rows, horizon = (200, 10.0) if quick else (10_000, 150.0)
    t = time.perf_counter()
    out = run_sweep(_sweep_def(n_rows, horizon), progress=False)
    extra[f"sweep {n_rows} rows x {horizon:g} s at dt {DT} s: wall s"] = time.perf_counter() - t
    extra["sweep statuses"] = out["status"].value_counts().to_dict()
    mem_rows = 2_000 if quick else 100_000
    extra[f"peak RSS of a {mem_rows}-row sweep: MB"] = peak_memory_mb(mem_rows)
    extra["devices"] = [str(d) for d in jax.devices()]
    return df, extra
