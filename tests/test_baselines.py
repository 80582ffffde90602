"""The baselines of analysis/baselines.py against the JAX engine, on the same start states."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the analysis package

import pmlum_jax as pj  # noqa: E402
from analysis import baselines as bl  # noqa: E402
from pmlum_jax.model import mass_bias_terms  # noqa: E402
from pmlum_jax.simulation import rollout_batch  # noqa: E402

B = 64
METRICS = ("t1", "t_switch", "t_converged", "n_cycles", "status")


@pytest.fixture(scope="module")
def states():
    return bl.start_states(B)  # the paper's AAP1 q0 + N(0, 0.2), at rest


@pytest.fixture(scope="module")
def jax_stage1(states):
    """The engine's state after 300 steps: t1 is about 11.5 s, so no trajectory leaves stage 1."""
    met, traj = rollout_batch(bl.jax_scenario(*states), 300, record=True)
    assert np.all(np.isnan(np.asarray(met["t_switch"])))
    return np.asarray(traj[0][:, -1]), np.asarray(traj[1][:, -1])


def test_closed_form_is_the_engines_model():
    """The unrolled passive row and torques equal pmlum_jax.model/controllers.pfl (arm as a
    run-time input, as in a rollout: then XLA folds nothing and they agree to the bit)."""
    rng = np.random.default_rng(3)
    q, qd, v = rng.normal(0, 2, (500, 3)), rng.normal(0, 2, (500, 3)), rng.normal(0, 2, (500, 2))
    arm = jax.tree.map(lambda a: jnp.broadcast_to(a, (500,) + a.shape) + 0, pj.preset("AAP1"))

    def ref(arm, q, qd, v):
        tau, qdd_p = pj.controllers.pfl(*mass_bias_terms(arm, q, qd), [v[0], v[1]])
        return jnp.stack(tau + [qdd_p])

    r = np.asarray(jax.jit(jax.vmap(ref))(arm, q, qd, v))
    cc = bl.aap1_constants()[:6]
    for trig, exact in (("engine", True), ("libm", False)):
        sc = bl._np_sincos_engine if trig == "engine" else bl._np_sincos_libm
        qdd_p, tau0, tau1 = bl._np_pfl(cc, q[:, 1], q[:, 2], *qd.T, *v.T, sc, torques=True)
        got = np.stack([tau0, tau1, qdd_p], 1)
        if exact:
            np.testing.assert_array_equal(got, r)
        else:
            np.testing.assert_allclose(got, r, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("trig", ["libm", "engine"])
def test_numpy_stage1_matches_engine(states, jax_stage1, trig):
    q, qd = bl.numpy_stage1(*states, n_steps=300, trig=trig)
    np.testing.assert_allclose(q, jax_stage1[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(qd, jax_stage1[1], rtol=0, atol=1e-9)
    if trig == "engine":  # same operations in the same order: the same bits
        np.testing.assert_array_equal(q, jax_stage1[0])
        np.testing.assert_array_equal(qd, jax_stage1[1])


@pytest.mark.parametrize("trig", ["libm", "engine"])
def test_numba_stage1_matches_engine(states, jax_stage1, trig):
    pytest.importorskip("numba")
    q, qd = bl.numba_stage1(*states, n_steps=300, trig=trig)
    np.testing.assert_allclose(q, jax_stage1[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(qd, jax_stage1[1], rtol=0, atol=1e-9)
    if trig == "engine":
        np.testing.assert_array_equal(q, jax_stage1[0])
        np.testing.assert_array_equal(qd, jax_stage1[1])


def _compare_hybrid(q0, qd0, n_steps, trig="libm", fn=bl.numba_hybrid, **ctrl):
    met = jax.tree.map(np.asarray, rollout_batch(bl.jax_scenario(q0, qd0, **ctrl), n_steps))
    got = fn(q0, qd0, n_steps=n_steps, trig=trig, **ctrl)
    for k in METRICS:
        np.testing.assert_array_equal(got[k], met[k], err_msg=k)  # NaN-equal
    np.testing.assert_allclose(got["max_abs_tau"], met["max_abs_tau"], rtol=1e-9, atol=0)
    return met, got


@pytest.mark.slow  # a check of the bench's baselines
@pytest.mark.parametrize("fn", [bl.numpy_hybrid, bl.numba_hybrid])
def test_the_baselines_flag_a_stage_1_that_loses_its_links_as_the_engine_does(fn):
    """Past RK4's stability limit (dt = 2.9 s) stage 1 grows: each row is diverged once a
    link's reach under eq. 16 has grown by a turn (simulation._is_bad), below 1e3 rad/s,
    and frozen at the same step in the engine and the baselines."""
    if fn is bl.numba_hybrid:
        pytest.importorskip("numba")
    q0, qd0 = bl.start_states(8, seed=2, noise=0.5)
    met, got = _compare_hybrid(q0, qd0, 60, trig="engine", fn=fn, dt=2.9)
    assert (met["status"] == 4).all() and (np.abs(got["qd"]) < 1e3).all()
    np.testing.assert_array_equal(got["max_abs_tau"], met["max_abs_tau"])


@pytest.mark.slow  # the bitwise Numba check below runs the same loop in the default set
def test_numba_hybrid_matches_engine(states):
    """The bench's scenario (paper profile, sb_margin 0.3, link-m feedback), 150 s."""
    pytest.importorskip("numba")
    met, _ = _compare_hybrid(*states, 15000)
    assert np.isfinite(met["t_switch"]).sum() >= 20 and met["n_cycles"].max() >= 5


@pytest.mark.slow  # a check of the bench's baselines; the default set keeps the bitwise Numba one
def test_numba_hybrid_matches_engine_on_every_transition():
    """A looser stop rule and tolerance box so that DONE, its re-steer and the fallback to
    STAGE1 happen within 150 s (STEER -> DONE, DONE -> STEER, STEER -> STAGE1 all occur)."""
    pytest.importorskip("numba")
    q0, qd0 = bl.start_states(B, seed=1, noise=0.5)
    met, _ = _compare_hybrid(q0, qd0, 15000, stop_q=1e-4, stop_v=1e-4, tol_q=1e-4, tol_v=1e-4)
    statuses = set(np.asarray(met["status"]).tolist())
    assert {0, 1, 2, 3} <= statuses  # converged, not_switched, steering_failed, timeout


@pytest.mark.slow  # a check of the bench's baselines; the default set keeps the bitwise Numba one
def test_numpy_hybrid_matches_engine(states):
    """The NumPy full hybrid on the bench's scenario, 150 s (libm trig: agrees but for last bits)."""
    met, got = _compare_hybrid(*states, 15000, fn=bl.numpy_hybrid)
    assert np.isfinite(met["t_switch"]).sum() >= 20 and met["n_cycles"].max() >= 5


@pytest.mark.slow  # a check of the bench's baselines; the default set keeps the bitwise Numba one
def test_numpy_hybrid_engine_trig_on_every_transition():
    """With the engine's sincos the NumPy full hybrid gives the engine's bits through DONE,
    its re-steer and the fallback to STAGE1."""
    q0, qd0 = bl.start_states(B, seed=1, noise=0.5)
    ctrl = dict(stop_q=1e-4, stop_v=1e-4, tol_q=1e-4, tol_v=1e-4)
    met, got = _compare_hybrid(q0, qd0, 15000, trig="engine", fn=bl.numpy_hybrid, **ctrl)
    assert {0, 1, 2, 3} <= set(np.asarray(met["status"]).tolist())
    np.testing.assert_array_equal(got["max_abs_tau"], met["max_abs_tau"])
    np.testing.assert_array_equal(np.abs(bl._np_wrap(got["q"] - bl.Q_D)), met["final_q_error"])


def test_numba_hybrid_engine_trig_is_bitwise(states):
    """With the engine's sincos, every operation is the engine's, in its order, with XLA's
    rewrites of divisions (analysis/baselines.py): 150 s of steering give the same bits."""
    pytest.importorskip("numba")
    met, got = _compare_hybrid(*states, 15000, trig="engine")
    np.testing.assert_array_equal(got["max_abs_tau"], met["max_abs_tau"])
    np.testing.assert_array_equal(np.abs(bl._np_wrap(got["q"] - bl.Q_D)), met["final_q_error"])


def test_measure_smoke():
    out = bl.measure(batch=8, n_steps=20, repeats=1)
    assert out["numpy_stage1"]["rate"] > 0 and {"avx2", "fma", "avx512f"} <= set(out["machine"])
