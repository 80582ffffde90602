"""The uncertainties of a real arm (pmlum_jax.loop and its stages), each against a closed form
or an invariant: friction's energy loss and stopping time, zero-order hold on a linear plant,
quantization, delay, saturation; with every option off, the shipped sweeps' bits of before."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm

import pmlum_jax as pj
from pmlum_jax import actuator, loop, plant, sensor
from pmlum_jax.errors import UserError
from pmlum_jax.integrator import odeint, rk4_step
from pmlum_jax.model import kinetic_energy
from pmlum_jax.params import MODEL_ERROR_REMEDIES, robust_entries
from pmlum_jax.sweep import read_toml

ROOT = Path(__file__).resolve().parent.parent
Q_D = [1.4290, -1.0792, -1.8458]


def _plant(**kw):
    values = loop.resolve(3, kw)
    return loop.build(values, 0.01, (0, 0), 1).plant


def _rotor(cfg, inertia, qd0, dt, n):
    """A free link of inertia ``inertia`` under the plant's friction of its joint 0."""

    def f(t, x):
        q, qd = x
        return qd, -plant.friction(cfg, jnp.stack([qd, qd, qd]))[0] / inertia

    q, qd = odeint(f, (jnp.zeros(()), jnp.asarray(qd0)), dt, n)
    return np.asarray(q), np.asarray(qd)


def test_viscous_friction_drains_a_free_links_energy_at_the_analytic_rate():
    b, inertia, qd0, dt, n = 2e-3, 0.04165, 0.5, 1e-3, 4000
    _, qd = _rotor(_plant(viscous=b), inertia, qd0, dt, n)
    t = dt * np.arange(1, n + 1)
    energy = 0.5 * inertia * qd**2
    np.testing.assert_allclose(energy, 0.5 * inertia * qd0**2 * np.exp(-2 * b * t / inertia), rtol=1e-9)


def test_viscous_friction_on_a_free_arm_dissipates_exactly_its_power():
    """On the whole free AAP1 arm (tau = 0), E(t) - E(0) = -int sum_i b_i qd_i^2 dt."""
    arm, b = pj.preset("AAP1"), np.array([1e-2, 2e-2, 4e-2])
    cfg = _plant(viscous=b)

    def f(t, x):
        return x[1], plant.accel(arm, cfg, *x, jnp.zeros(3))

    dt, n = 1e-3, 3000
    x0 = (jnp.asarray([0.3, -0.5, 1.0]), jnp.asarray([1.0, -2.0, 3.0]))
    q, qd = odeint(f, x0, dt, n)
    q, qd = np.vstack([x0[0][None], q]), np.vstack([x0[1][None], qd])
    energy = np.asarray(jax.vmap(kinetic_energy, (None, 0, 0))(arm, jnp.asarray(q), jnp.asarray(qd)))
    power = (qd**2 * b).sum(axis=1)
    dissipated = np.concatenate([[0.0], np.cumsum((power[1:] + power[:-1]) / 2 * dt)])  # trapezoid, O(dt^2)
    assert energy[-1] < 0.7 * energy[0]  # it is dissipating
    np.testing.assert_allclose(energy - energy[0], -dissipated, atol=1e-6 * energy[0])


def test_coulomb_friction_stops_a_coasting_link_at_the_analytic_time_and_holds_it():
    """cf tanh(qd / v_s) decelerates at cf / I until |qd| ~ v_s: the stop at t_s = I qd0 / cf,
    at the angle I qd0^2 / (2 cf), to within the regularisation's time I v_s / cf."""
    cf, v_s, inertia, qd0, dt = 0.01, 1e-3, 0.04165, 0.05, 1e-4
    t_s, tau_v = inertia * qd0 / cf, inertia * v_s / cf
    n = int(round((t_s + 1.0) / dt))
    q, qd = _rotor(_plant(coulomb=cf, coulomb_v=v_s), inertia, qd0, dt, n)
    t = dt * np.arange(1, n + 1)
    sliding = t < t_s - 5 * tau_v
    np.testing.assert_allclose(qd[sliding], qd0 - cf / inertia * t[sliding], atol=2 * v_s)
    stopped = t > t_s + 10 * tau_v
    assert np.all(np.abs(qd[stopped]) < 1e-3 * v_s)
    assert abs(q[stopped][0] - inertia * qd0**2 / (2 * cf)) < 2 * v_s * tau_v + 1e-3 * q[stopped][0]
    assert np.ptp(q[stopped]) < 1e-3 * v_s * tau_v  # held there


@pytest.mark.parametrize("lag", [0.0, 0.004])
def test_zero_order_hold_on_a_linear_plant_matches_the_discrete_time_solution(lag):
    """x'' = tau, tau the lagged command of a PD law sampled every 5 steps and held
    (loop.tick, actuator.command and actuator.lagged as the loop uses them), integrated by
    RK4 against the exact discretisation of the plant with its lag over a control period."""
    P, D, dt, N, periods = 4.0, 3.0, 1e-3, 5, 60
    values = loop.resolve(2, {"lag": lag, "control_period": N * dt})
    hw = loop.build(values, dt, (0, 0), 1)
    x, tau_act, cmd = jnp.asarray([1.0, -0.5]), jnp.zeros(1), jnp.zeros(1)
    sim = []
    for k in range(N * periods):
        if loop.tick(hw, k):
            cmd = actuator.command(hw.actuator, -P * x[:1] - D * x[1:], jnp.zeros(1))
            sim.append(np.asarray(x))

        def f(s, y, tau0, cmd, t0):
            return jnp.stack([y[1], actuator.lagged(hw.actuator, tau0, cmd, s - t0)[0]])

        x = rk4_step(f, k * dt, x, dt, tau_act, cmd, k * dt)
        tau_act = actuator.lagged(hw.actuator, tau_act, cmd, dt)
    # exact: state (x, xd, tau, cmd), cmd constant over a period
    T = N * dt
    if lag:
        A = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, -1 / lag, 1 / lag], [0, 0, 0, 0]])
    else:
        A = np.array([[0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]])
    Phi = expm(A * T)
    z, exact = np.array([1.0, -0.5, 0.0, 0.0]), []
    for _ in range(periods):
        exact.append(z[:2].copy())
        z[3] = -P * z[0] - D * z[1]
        z = Phi @ z
    np.testing.assert_allclose(np.array(sim), np.array(exact), atol=1e-10)
    # the hold matters: a continuous PD (no lag) gives another trajectory
    continuous = [expm(np.array([[0, 1], [-P, -D]]) * T * j) @ np.array([1.0, -0.5]) for j in range(periods)]
    assert np.abs(np.array(sim) - np.array(continuous)).max() > 1e-3


def test_quantization_error_is_at_most_half_a_count():
    q = jax.random.uniform(jax.random.PRNGKey(1), (20000,), minval=-60.0, maxval=60.0)
    for counts in (1.0, 7.0, 2048.0, 4096.0, 2.0**17):
        step = 2 * np.pi / counts
        got = np.asarray(sensor.quantize(q, counts))
        err = np.abs(got - np.asarray(q))
        assert err.max() <= step / 2 * (1 + 1e-9)
        assert err.max() > 0.45 * step  # the bound is reached: it is no finer than a count
        np.testing.assert_allclose(got / step, np.round(got / step), atol=1e-6)
    np.testing.assert_array_equal(sensor.quantize(q, 0.0), q)  # 0 counts: exact


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_a_k_period_delay_shifts_the_controllers_input_by_exactly_k_periods(delay):
    """loop.sense (what the step runs) on a known true trajectory, period 2 steps: the view at
    update j is the true state of update j - k (the initial state before)."""
    n, N, steps = 3, 2, 24
    values = loop.resolve(n, {"control_period": N * 0.01, "delay": delay})
    hw = loop.prepare(loop.build(values, 0.01, (0, 0), delay + 1), n)
    traj = [(jnp.full(n, 0.1 * k), jnp.full(n, -0.01 * k)) for k in range(steps)]
    h = loop.init_state(hw, *traj[0])
    views = []
    for k in range(steps):
        h = loop.sense(hw, h, *traj[k], k, 0.01)
        views.append(np.asarray(h.view_q))
    for k in range(steps):
        update = k // N
        source = max(update - delay, 0) * N
        np.testing.assert_array_equal(views[k], np.asarray(traj[source][0]))


def _robust(t_final=40.0, **kw):
    scn = pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], Q_D, P=1.01, D=1.775, profile="robust", dt=0.01, **kw)
    return pj.simulate(scn, t_final)


@pytest.mark.parametrize("period", [pytest.param(0.0, marks=pytest.mark.slow), 0.05])
def test_saturation_never_lets_the_torque_exceed_the_limit(period):
    free = _robust(control_period=period, hardware=True)
    limit = 0.5 * free.metrics["max_abs_tau"]
    res = _robust(control_period=period, tau_max=limit)
    tau = np.abs(res.trajectory["tau"][:, :2])
    assert tau.max() <= limit and res.metrics["max_abs_tau"] <= limit
    assert tau.max() == pytest.approx(limit)  # it binds
    if period:  # held over each control period of 5 steps
        steps = np.abs(np.diff(res.trajectory["tau"][:-1, :2], axis=0)).max(axis=1) > 0
        assert set(np.flatnonzero(steps) % 5) == {4}


@pytest.mark.slow  # two compiles of 150 s horizons (~15 s)
def test_the_hardware_loop_with_every_option_off_is_the_ideal_loop():
    """The loop of pmlum_jax.loop forced on, every option off and continuous, against the
    ideal loop (hw None): the same physics through other code, to rounding."""
    a, b = _robust(100.0), _robust(100.0, hardware=True)
    assert a.metrics["status"] == b.metrics["status"]
    np.testing.assert_allclose(a.trajectory["q"], b.trajectory["q"], atol=1e-9)


def _off_bits(name: str, base: dict | None = None):
    from pmlum_jax.sweep import load_definition
    from pmlum_jax.sweep.run import run_chunk

    golden = json.loads((ROOT / "tests" / "data" / "off_bits.json").read_text())[name]
    d = load_definition(ROOT / "sweeps" / f"{name}.toml", base=base)
    df = run_chunk(d, d.rows.iloc[golden["rows"]])
    for col, want in golden["metrics"].items():
        got = [x if isinstance(x, str) else float(x).hex() for x in df[col].to_numpy()]
        assert got == want, f"{name}: {col}"


def test_every_option_off_in_a_sweep_file_runs_the_ideal_loop():
    from pmlum_jax.sweep import load_definition

    off = {p.name: p.default for p in loop.HARDWARE}
    d = load_definition(ROOT / "sweeps" / "mc_aap1_robust.toml", base=off)
    assert not d.uses_hardware and d.base_scenario("AAP1", "A", "robust")[0].hw is None
    on = load_definition(ROOT / "sweeps" / "mc_aap1_robust.toml", base=dict(off, viscous=1e-4))
    assert on.base_scenario("AAP1", "A", "robust")[0].hw is not None


@pytest.mark.slow
@pytest.mark.parametrize("name", ["eta_grid", "gain_grid", "mc_aap1", "mc_aap1_robust", "paper_cases", "sb_region"])
def test_every_option_off_gives_the_shipped_sweeps_bits_of_before(name):
    """tests/data/off_bits.json: metrics of rows of each shipped sweep written by the code
    before the uncertainties existed; every option set to its default (off) in [base] too,
    and a robust file's profile as it was then (without the remedies of §7.5-7.6 it gained since)."""
    off = {p.name: p.default for p in loop.HARDWARE}
    robust = read_toml(ROOT / "sweeps" / f"{name}.toml").get("base", {}).get("profile") == "robust"
    _off_bits(name, {**off, **(robust_entries(MODEL_ERROR_REMEDIES) if robust else {})})


@pytest.mark.slow  # three shapes of the sampled loop compiled (~30 s)
def test_a_noisy_row_replays_bit_for_bit_alone_and_in_any_chunking(tmp_path):
    from pmlum_jax.sweep import rerun_row, run_sweep

    d = {
        "name": "noisy",
        "seed": 3,
        "preset": "AAP1",
        "case": "A",
        "base": {"profile": "robust", "control_period": 0.01, "counts": 4096, "tau_noise": 1e-3, "pulses": 2},
        "run": {"dt": 0.01, "t_final": 30.0, "samples": 6, "chunk_size": 4},
        "axes": {"angle_noise": {"values": [0.0, 1e-4]}, "pulse_amp_3": {"uniform": [0.0, 0.05]}},
    }
    a = run_sweep(d, progress=False)
    b = run_sweep(dict(d, run=dict(d["run"], chunk_size=12)), progress=False)
    cols = ["final_endpoint_error", "max_abs_tau", "t1"]
    np.testing.assert_array_equal(a[cols].to_numpy(), b[cols].to_numpy())
    assert a["final_endpoint_error"].nunique() == len(a)  # the noise differs from row to row
    alone = rerun_row(d, 7)
    assert alone["final_endpoint_error"] == a.loc[7, "final_endpoint_error"]
    assert alone["max_abs_tau"] == a.loc[7, "max_abs_tau"]


@pytest.mark.parametrize(
    "options, message",
    [
        ({"viscous": -1.0}, "'viscous' must be >= 0"),
        ({"coulomb": float("nan")}, "'coulomb' must be >= 0"),
        ({"angle_noise": float("inf"), "control_period": 0.01}, "'angle_noise' must be >= 0"),
        ({"control_period": 0.015}, "'control_period' must be 0 or a whole multiple of dt"),
        ({"tau_max": 0.0}, "'tau_max' must be > 0"),
        ({"counts": 0.5, "control_period": 0.01}, "'counts' must be 0 (off) or >= 1"),
        ({"delay": 1.5, "control_period": 0.01}, "'delay' must be a whole number >= 0"),
        ({"angle_noise": 1e-3}, "'angle_noise' acts at control updates: it needs a control_period > 0"),
        ({"viscous": [0.0, 1.0]}, "'viscous' must have 1 or 3 entries (one per joint)"),
        ({"pulses": 9}, "'pulses' must be a whole number in [0, 8]"),
    ],
)
def test_bad_uncertainties_are_refused_in_one_line_naming_the_key(options, message):
    with pytest.raises(UserError) as e:
        pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], Q_D, dt=0.01, **options)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_a_delay_past_the_horizon_is_refused_before_any_rollout():
    scn = pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], Q_D, dt=0.01, control_period=0.5, delay=20)
    with pytest.raises(UserError, match="'delay' of 20 control periods reaches past the horizon"):
        pj.simulate(scn, 10.0)


@pytest.mark.parametrize(
    "axes, message",
    [
        ({"viscous_3": {"values": [0.0, -1e-3]}}, "'axes.viscous_3' must be >= 0"),
        ({"delay": {"values": [0, 2]}}, "'axes.delay' acts at control updates"),
        ({"control_period": {"values": [0.01, 0.025]}}, "'axes.control_period' must be 0 or a whole multiple"),
        ({"tau_max": {"values": [0.0]}}, "'axes.tau_max' must be > 0"),
        ({"delay": {"values": [1, 50000]}, "control_period": {"values": [0.01]}}, "'axes.delay' of 50000"),
    ],
)
def test_a_sweep_file_with_bad_uncertainties_is_refused_in_one_line(axes, message):
    from pmlum_jax.sweep import load_definition

    d = {"name": "bad", "preset": "AAP1", "run": {"dt": 0.01, "t_final": 100.0}, "axes": axes}
    with pytest.raises(UserError) as e:
        load_definition(d)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_the_counter_based_noise_is_standard_normal_and_independent():
    """loop.draws: 3000 steps x 8 draws of one row, against N(0, 1) (KS), with no correlation
    from step to step or between draws; another row's stream differs."""
    from scipy.stats import kstest

    values = loop.resolve(3, {"control_period": 0.01, "angle_noise": 1e-3})
    hw = loop.prepare(loop.build(values, 0.01, (0, 0), 1), 3)
    x = np.asarray(jax.vmap(lambda k: loop.draws(hw, k, 0, 8))(jnp.arange(3000)))
    assert kstest(x.ravel(), "norm").pvalue > 1e-3
    assert abs(x.mean()) < 0.03 and abs(x.std() - 1) < 0.03
    assert abs(np.corrcoef(x[:-1, 0], x[1:, 0])[0, 1]) < 0.06 and abs(np.corrcoef(x[:, 0], x[:, 1])[0, 1]) < 0.06
    other = loop.prepare(hw._replace(seed_row=jnp.asarray([0, 1], jnp.uint32)), 3)
    assert not np.array_equal(np.asarray(loop.draws(other, 5, 0, 8)), x[5])
