"""Dynamics checked against independent computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_arm

import pmlum_jax as pj
from pmlum_jax.integrator import odeint, rk4_step
from pmlum_jax.model import pvp_mass_and_bias, solve_spd


def lagrangian_dynamics(arm, q, qd, tau):
    """Independent reference: Euler-Lagrange equations by autodiff of the kinetic energy
    written from centre-of-mass positions, qdd = M^-1 (tau - (dM/dt qd - dT/dq))."""

    def com_positions(q):
        th = jnp.cumsum(q)
        s, c = jnp.sin(th), jnp.cos(th)
        tips = jnp.cumsum(jnp.stack([arm.L * s, arm.L * c], 1), 0)
        joints = jnp.concatenate([jnp.zeros((1, 2)), tips[:-1]])
        return joints + jnp.stack([arm.l * s, arm.l * c], 1)

    def T(q, qd):
        v = jax.jvp(com_positions, (q,), (qd,))[1]
        return 0.5 * jnp.sum(arm.m * jnp.sum(v**2, 1)) + 0.5 * jnp.sum(arm.J * jnp.cumsum(qd) ** 2)

    M = jax.hessian(T, 1)(q, qd)
    H = jax.jacfwd(jax.grad(T, 1), 0)(q, qd) @ qd - jax.grad(T, 0)(q, qd)
    return M, H, jnp.linalg.solve(M, tau - H)


@pytest.mark.parametrize("n", [3] + [pytest.param(n, marks=pytest.mark.slow) for n in (2, 4, 5, 6)])
def test_forward_dynamics_matches_lagrangian_autodiff(n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        arm = random_arm(rng, n)
        q, qd, tau = (jnp.asarray(rng.uniform(-3, 3, n)) for _ in range(3))
        M_ref, H_ref, qdd_ref = lagrangian_dynamics(arm, q, qd, tau)
        np.testing.assert_allclose(pj.mass_matrix(arm, q), M_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pj.bias_forces(arm, q, qd), H_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(pj.forward_dynamics(arm, q, qd, tau), qdd_ref, rtol=1e-9, atol=1e-10)


def test_unrolled_solve_matches_lapack():
    rng = np.random.default_rng(0)
    for n in range(2, 7):
        A = rng.normal(size=(n, n))
        M = A @ A.T + n * np.eye(n)
        b = rng.normal(size=n)
        np.testing.assert_allclose(solve_spd(jnp.asarray(M), jnp.asarray(b)), np.linalg.solve(M, b), rtol=1e-12)


def test_rk4_conserves_kinetic_energy_when_unforced(aap1):
    """tau = 0, no gravity: kinetic energy is a constant of motion. Over 20 s from a fast
    state (|qd| up to 3 rad/s) the relative drift measured is 2.8e-11 at dt = 1 ms and
    2.5e-7 at dt = 10 ms; bounds 1e-10 and 1e-6, and the ratio shows RK4's fourth order."""
    q0, qd0 = jnp.array([0.3, -0.5, 1.2]), jnp.array([1.0, -2.0, 3.0])

    def f(t, x):
        return x[1], pj.forward_dynamics(aap1, x[0], x[1], jnp.zeros(3))

    drift = {}
    for dt in (1e-3, 1e-2):
        qs, qds = odeint(f, (q0, qd0), dt, int(round(20 / dt)))
        E = jax.vmap(pj.kinetic_energy, (None, 0, 0))(aap1, qs, qds)
        drift[dt] = float(jnp.max(jnp.abs(E - pj.kinetic_energy(aap1, q0, qd0)))) / float(
            pj.kinetic_energy(aap1, q0, qd0)
        )
    assert drift[1e-3] < 1e-10 and drift[1e-2] < 1e-6
    assert drift[1e-2] / drift[1e-3] > 1e3  # fourth order: 10^4 expected


def test_two_links_reduce_to_closed_form_pendubot():
    rng = np.random.default_rng(1)
    arm = random_arm(rng, 2)
    p = pj.pvp_params(arm)
    for _ in range(5):
        q, qd = jnp.asarray(rng.uniform(-3, 3, 2)), jnp.asarray(rng.uniform(-3, 3, 2))
        M_ref, H_ref = pvp_mass_and_bias(p, q, qd)
        np.testing.assert_allclose(pj.mass_matrix(arm, q), M_ref, rtol=1e-12)
        np.testing.assert_allclose(pj.bias_forces(arm, q, qd), H_ref, rtol=1e-12, atol=1e-14)
        # eq. 12-13: with qdd_1 = u the passive joint obeys qdd_2 = -N sin q2 qd1^2 - (1 + N cos q2) u
        u = rng.uniform(-2, 2)
        M, H = M_ref, H_ref
        tau1 = (M[0, 0] - M[0, 1] * M[1, 0] / M[1, 1]) * u + H[0] - M[0, 1] * H[1] / M[1, 1]  # eq. 22
        qdd = pj.forward_dynamics(arm, q, qd, jnp.array([tau1, 0.0]))
        np.testing.assert_allclose(qdd[0], u, rtol=1e-10)
        np.testing.assert_allclose(
            qdd[1], -p.N * jnp.sin(q[1]) * qd[0] ** 2 - (1 + p.N * jnp.cos(q[1])) * u, rtol=1e-10
        )


def test_endpoint_reproduces_paper_targets():
    """docs/method.md §5: the paper's q_d of AAP1 and AAAP1 reach their stated targets."""
    np.testing.assert_allclose(
        pj.endpoint(pj.preset("AAP1"), jnp.array([1.4290, -1.0792, -1.8458])), [0.4, 0.7], atol=1e-4
    )
    np.testing.assert_allclose(
        pj.endpoint(pj.preset("aaap1"), jnp.array([2.4211, -0.8940, -1.9017, 0.5462])), [1.0, 1.5], atol=2e-4
    )


def test_array_form_equals_the_unrolled_model():
    """``mass_bias_array`` (used under grad by tuning) equals the unrolled ``mass_bias_terms``."""
    from pmlum_jax.model import coefficients, mass_and_bias, mass_bias_array

    rng = np.random.default_rng(1)
    for n in (2, 3, 4):
        arm = random_arm(rng, n)
        q, qd = rng.uniform(-3, 3, n), rng.uniform(-2, 2, n)
        M, H = mass_bias_array(coefficients(arm), jnp.asarray(q), jnp.asarray(qd))
        M0, H0 = mass_and_bias(arm, jnp.asarray(q), jnp.asarray(qd))
        np.testing.assert_allclose(M, M0, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(H, H0, rtol=1e-12, atol=1e-12)


def test_rk4_step_with_inputs_at_the_stage_times_equals_the_input_computed_in_each_stage():
    """``inputs`` (u at t, t + dt/2, t + dt) hand each stage the value it would compute itself."""

    def u(t):
        return jnp.sin(3 * t) + t**2

    def f_self(t, x, a):
        return jnp.stack([x[1], -a * x[0] + u(t)])

    def f_given(t, x, ut, a):
        return jnp.stack([x[1], -a * x[0] + ut])

    x, t, dt = jnp.array([0.3, -1.2]), jnp.asarray(0.7), jnp.asarray(0.01)
    ref = rk4_step(f_self, t, x, dt, 2.0)
    got = rk4_step(f_given, t, x, dt, 2.0, inputs=(u(t), u(t + dt / 2), u(t + dt)))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    assert not np.array_equal(np.asarray(got), np.asarray(rk4_step(f_given, t, x, dt, 2.0, inputs=(u(t),) * 3)))
