"""Controllers checked against closed-form solutions and the nilpotent predictions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_arm

import pmlum_jax as pj
from pmlum_jax import controllers as C
from pmlum_jax.simulation import control_params, rollout, rollout_batch, stack

QD_AAP1 = np.array([1.4290, -1.0792, -1.8458])


@pytest.mark.parametrize("P, D", [(1.01, 1.775), (2.0, 4.0), (1.5, 0.8), (1.0, 2.0)])  # under-, over-, light, critical
def test_stage1_t1_matches_linear_closed_form(P, D):
    rng = np.random.default_rng(7)
    arm = random_arm(rng, 4)
    q0, q_d = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)
    qd0 = np.array([0.2, -0.1, 0.05, 0.3])
    dt = 1e-3
    scn = pj.make_scenario(arm, q0, q_d, qd0=qd0, P=[P, P * 1.1, P * 0.9], D=D, dt=dt)
    met, _ = rollout(scn, 30000)
    t1_ref = C.closed_form_t1(q0[:-1] - q_d[:-1], qd0[:-1], [P, P * 1.1, P * 0.9], D, 1e-4, 1e-4, dt, 30)
    assert np.isfinite(t1_ref)
    assert abs(float(met["t1"]) - t1_ref) <= 2 * dt


def test_pfl_torque_equals_eq16_linear_system():
    """impose_active_accel solves eq. 16 written as G_aa tau_a = v - f_a with G = M^-1."""
    rng = np.random.default_rng(3)
    for n in (2, 3, 5):
        arm = random_arm(rng, n)
        q, qd, v = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-2, 2, n - 1)
        tau = C.impose_active_accel(arm, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(v))
        M = np.asarray(pj.mass_matrix(arm, q))
        H = np.asarray(pj.bias_forces(arm, q, qd))
        G = np.linalg.inv(M)
        f = -G @ H
        tau_ref = np.linalg.solve(G[:-1, :-1], v - f[:-1])
        np.testing.assert_allclose(tau[:-1], tau_ref, rtol=1e-9)
        assert tau[-1] == 0
        np.testing.assert_allclose(pj.forward_dynamics(arm, q, qd, tau)[:-1], v, rtol=1e-9, atol=1e-12)


def test_steering_input_has_zero_first_and_second_integral():
    A, T = 1.3, 2.0
    s = np.linspace(0, T, 200001)
    u, u1, u2 = (np.asarray(x) for x in C.steering_input(A, T, jnp.asarray(s[:-1])))
    ds = s[1] - s[0]
    np.testing.assert_allclose(np.cumsum(u) * ds, u1, atol=1e-4)  # u1 is the integral of u
    np.testing.assert_allclose(np.cumsum(u1) * ds, u2, atol=1e-4)
    assert abs(u1[-1]) < 1e-4 and abs(u2[-1]) < 1e-4  # eq. 25
    np.testing.assert_allclose(np.sum(u1**2) * ds, T**3 * A**2 / (32 * np.pi**2), rtol=1e-4)  # eq. 35


def test_steering_input_at_several_times_equals_each_time_alone():
    """The tuple form (shared terms computed once, through a barrier) gives each time's bits."""
    rng = np.random.default_rng(3)
    A, T = jnp.asarray(rng.uniform(0.1, 2, 64)), jnp.asarray(rng.uniform(0.5, 4, 64))
    times = tuple(jnp.asarray(rng.uniform(-0.5, 5, 64)) for _ in range(3))
    piece = jnp.asarray(rng.uniform(-0.5, 5, 64))
    together = jax.jit(lambda *t: C.steering_input(A, T, t, piece, barrier=lambda x: x))(*times)
    for t, got in zip(times, together):
        alone = jax.jit(lambda t: C.steering_input(A, T, t, piece))(t)
        for a, b in zip(got, alone):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_approach_push_with_s_b_given_equals_its_own_test():
    rng = np.random.default_rng(4)
    cp = control_params(2, "robust")
    q2, v = jnp.asarray(rng.uniform(-7, 7, 4096)), jnp.asarray(rng.normal(0, 0.1, 4096))
    q2d = jnp.asarray(rng.uniform(-3.1, 3.1, 4096))
    own = C.approach_push(cp, q2, v, q2d)
    given = C.approach_push(cp, q2, v, q2d, C.s_b(q2, v, q2d))
    assert 0 < int(jnp.sum(own[0])) < 4096  # both outcomes occur
    for a, b in zip(own, given):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def one_cycle(eta2, q20, v0, eta1=0.5, dt=1e-3):
    arm = pj.preset("AAP1")
    scns = [
        pj.make_scenario(
            arm, [QD_AAP1[0], QD_AAP1[1], q20], QD_AAP1, qd0=[0, 0, v0], steer_start=True, eta1=eta1, eta2=e, dt=dt
        )
        for e in eta2
    ]
    m = jax.tree.map(np.asarray, rollout_batch(stack(scns), int(3.0 / dt)))
    N = float(pj.pvp_params(arm).N)
    A, T = m["A_first"], m["T_first"]
    dq_ratio = (m["q_pl_cycle1"] - q20) / (v0 * T)  # eq. 27
    dv_pred = A**2 * T**3 * N**2 * np.sin(2 * q20) / (64 * np.pi**2)  # eq. 36
    dv_ratio = (m["v_pl_cycle1"] - v0) / dv_pred
    return A, dq_ratio, dv_ratio


@pytest.mark.slow
def test_one_cycle_matches_nilpotent_prediction_for_small_amplitude():
    """Small A and small PL travel (q20 near q2d): eq. 27 holds to 0.2 %, eq. 36 to 1 %.
    At eta2 = 0.5 (A about 20 times larger) the position step is only 0.75 of v0 T: the
    velocity changes within the cycle, which eq. 41 ignores (docs/method.md §6); eq. 36 still
    holds to 1 %. Measured with dt = 1 ms; the result is dt-independent to 1e-4."""
    A, dq, dv = one_cycle([0.999, 0.5], q20=-1.84, v0=-0.002)
    assert A[0] < 0.02 and A[1] > 0.3
    assert abs(dq[0] - 1) < 2e-3 and abs(dv[0] - 1) < 1e-2
    assert abs(dq[1] - 0.75) < 0.01 and abs(dv[1] - 1) < 1e-2
    # farther from q2d the PL travels more within the cycle and eq. 36 misses by ~5 %
    _, _, dv_far = one_cycle([0.999], q20=-1.80, v0=-0.02)
    assert 0.02 < dv_far[0] - 1 < 0.1


def test_s_b_regions_and_margin():
    # (c) of eq. 45: q2d in Q3, q20 in Q3 above q2d, moving down
    q2d = -1.8458
    assert C.s_b(-1.7, -0.1, q2d)
    assert not C.s_b(-1.7, 0.1, q2d)  # moving away
    assert not C.s_b(-1.9, -0.1, q2d)  # past the target
    assert not C.s_b(-1.5, -0.1, q2d)  # still in Q4
    assert C.s_b(-1.6, -0.1, q2d) and not C.s_b(-1.6, -0.1, q2d, margin=0.5)  # margin from -pi/2 edge
    # (a), (b), (d) and wrapping
    assert C.s_b(1.0, -0.1, 0.5) and C.s_b(2.0, 0.1, 2.5) and C.s_b(-1.0, 0.1, -0.5)
    assert C.s_b(1.0 + 2 * np.pi, -0.1, 0.5)
    assert not C.s_b(0.4, -0.1, 0.5) and not C.s_b(2.6, 0.1, 2.5)


def test_hybrid_controller_steers_ideal_pvp_to_rest_and_holds():
    """From the ideal PVP start the cycles go on until the PL is at rest at q2d (stop_q,
    stop_v), then stop; the run stays in the tolerance box from t_converged to the horizon."""
    arm = pj.preset("AAP1")
    scn = pj.make_scenario(
        arm,
        [QD_AAP1[0], QD_AAP1[1], -1.7],
        QD_AAP1,
        qd0=[0, 0, -0.05],
        steer_start=True,
        link_m_feedback=True,
        period_correction=True,
    )
    res = pj.simulate(scn, 150.0)
    m, tr = res.metrics, res.trajectory
    assert m["t_switch"] == 0.0 and m["n_cycles"] > 3 and m["status"] == "converged"
    k = int(round(m["t_converged"] / 1e-3))
    err = np.abs(tr["q"] - QD_AAP1).max(axis=1)
    assert np.all(err[k:] <= 1e-3) and np.all(np.abs(tr["qd"][k:]).max(axis=1) <= 1e-3)
    assert err[k - 1] > 1e-3 or np.abs(tr["qd"][k - 1]).max() > 1e-3  # the stay starts at k
    done = np.flatnonzero(tr["mode"] == C.DONE)
    assert done.size and np.all(tr["mode"][done[0] :] == C.DONE)  # stopped once, never resumed
    j = done[0]
    assert abs(tr["q"][j, -1] - QD_AAP1[-1]) <= 1e-6 and abs(tr["qd"][j, -1]) <= 1e-6
