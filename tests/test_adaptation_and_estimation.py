"""The remedies of docs/method.md §7.5-7.9 for model error, sensing and passive-joint friction:
the gain learned from approach cycles and its bound, the period fitted to the amplitude cap, the
state observer, the delay prediction, and planning with the PL's friction."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import pmlum_jax as pj
from pmlum_jax import controllers as C
from pmlum_jax import estimator, loop
from pmlum_jax.errors import UserError
from pmlum_jax.model import pvp_params
from pmlum_jax.params import MODEL_ERROR_REMEDIES, ControlParams, resolve, robust_entries

Q_D = [1.2, 0.4, -1.8456]


def _cp(profile="paper", **kw):
    return ControlParams(**{k: jnp.asarray(v) for k, v in resolve(2, profile, **kw).items()})


def _state(**kw):
    nan = jnp.nan
    st = C.SteerState(
        jnp.int32(C.STAGE1), nan, nan, nan, jnp.int32(0), jnp.int32(0), nan, nan, jnp.float64(1.0), jnp.zeros(6)
    )
    return st._replace(**{k: jnp.asarray(v) for k, v in kw.items()})


def test_the_learned_gain_is_bounded_by_gain_max():
    st = _state(v_c=0.05, dv_pred=-0.001)  # a cycle that predicted -1e-3 rad/s ...
    got = 0.05 - 0.02  # ... and got -2e-2: the plant responds 20 x
    assert float(C.learned_gain(_cp(adapt=True), st, got)) == 4.0  # the default bound
    assert float(C.learned_gain(_cp("robust"), st, got)) == 16.0
    assert float(C.learned_gain(_cp(adapt=True, gain_max=32.0), st, got)) == pytest.approx(20.0)


@pytest.mark.parametrize("adapt_approach", [False, True])
def test_an_approach_cycle_designs_with_the_learned_gain_and_teaches_it(adapt_approach):
    arm = pj.preset("AAP1")
    cp = _cp(approach=True, adapt_approach=adapt_approach)
    st = _state(gain=jnp.float64(4.0))
    q2, v, dv = -1.2, 0.0, -0.02  # sin 2q < 0 here: a cycle can only lower v
    a = C.approach_cycle(arm, cp, st, 0.0, q2, v, dv, 0.01)
    b = C.approach_cycle(arm, cp, _state(), 0.0, q2, v, dv, 0.01)
    # a 4 x larger response asks for half the amplitude (dv ~ (A N)^2, eq. 36)
    assert float(a.A) == pytest.approx(float(b.A) / (2 if adapt_approach else 1))
    # what eq. 36 predicts for the cycle with the N it was designed with: the change it aims for
    # (|sin 2q| >= s_min here), against which the gain learns its end
    assert float(a.dv_pred) == pytest.approx(dv, rel=1e-12) and float(a.v_c) == v
    # its end updates the gain only with adapt_approach
    q = jnp.array([1.2, 0.4, q2])
    ev = C.mode_events(arm, cp, a, float(a.T), q, jnp.zeros(3), jnp.array(Q_D), 0.01, jnp.array([0.1, 0.1, 1.0]))
    assert bool(ev.learn) == adapt_approach and bool(ev.to_stage1)


def _amplitude(cp, N, T, q20, v0):
    return float(8 * np.pi / (N * T) * np.sqrt((cp.eta2 - 1) * v0 / (T * np.sin(2 * q20))))


def test_a_fitted_period_brings_the_amplitude_down_to_the_cap_and_keeps_the_pl_short_of_q2d():
    arm = pj.preset("AAP1")
    N = float(pvp_params(arm).N)
    q2d, q20, v0 = -1.8456, -1.78, -0.09  # fast and close: eq. 41 gives a short period, eq. 43 a big A
    off, on = _cp(A_max=10.0), _cp(A_max=10.0, fit_period=True)
    T41 = float(C.steering_period(off, q20, v0, q2d))
    assert float(C.fitted_period(off, N, q20, v0, q2d)) == T41
    assert _amplitude(off, N, T41, q20, v0) > 10.0
    T = float(C.fitted_period(on, N, q20, v0, q2d))
    assert T > T41 and _amplitude(on, N, T, q20, v0) == pytest.approx(10.0)
    # the room: the PL, at the cycle's mean velocity, covers at most 90 % of its way to q2d
    far = _cp(A_max=1.0, fit_period=True)
    T_room = float(C.fitted_period(far, N, q20, v0, q2d))
    assert T_room * abs((1 + far.eta2) * v0 / 2) == pytest.approx(C.FIT_ROOM * abs(q2d - q20))
    # an amplitude within the cap, or no cap: eq. 41 as it is
    assert float(C.fitted_period(_cp(A_max=1e6, fit_period=True), N, q20, v0, q2d)) == T41
    assert float(C.fitted_period(_cp(fit_period=True, A_max=float("inf")), N, q20, v0, q2d)) == T41


@pytest.mark.slow  # 2 x 150 rows of 200 s
def test_the_robust_profile_holds_at_20_percent_model_error_where_it_did_not_before():
    """Target (a) of the model-error study at one level, on rows no tuning drew: the robust
    profile converges >= 95 % at model error -0.2; the profile before its remedies did not."""
    from analysis.tuning import grid_definition
    from pmlum_jax.sweep import run_sweep

    now = run_sweep(grid_definition([-0.2], 100, 11), progress=False)
    before = run_sweep(grid_definition([-0.2], 100, 11, robust_entries(MODEL_ERROR_REMEDIES)), progress=False)
    assert now["status"].eq("converged").mean() >= 0.95
    assert before["status"].eq("converged").mean() < 0.90


# --- online identification of the inertia coefficients (identify.py, §7.10) -----------------


def _identified(arm_plant, seconds, dt=0.01):
    """The identification run offline over a recorded run of AAP1 on the plant ``arm_plant``
    (the controller's model is the preset; the robust profile without identification): the
    estimate, the plant's and the model's coefficients and the usable flag of each window."""
    from pmlum_jax import identify
    from pmlum_jax.model import coefficient_terms, relative_trig

    arm = pj.preset("AAP1")
    options = {**robust_entries(("identify",)), "profile": "paper"}
    scn = pj.make_scenario(arm, [0.7, 0.6, 0.8], Q_D, arm_plant=arm_plant, dt=dt, **options)
    tr = pj.simulate(scn, seconds).trajectory
    q, qd, tau = (jnp.asarray(tr[k]) for k in ("q", "qd", "tau"))
    theta, ident = identify.init(coefficient_terms(arm), q[0], qd[0])
    accumulate = jax.jit(lambda w, q, qd, tau: identify.accumulate(w, relative_trig(q), qd, tau, dt))
    absorb = jax.jit(lambda ident, q, qd: identify.absorb(ident, q, qd, dt))
    usable = []
    for k in range(len(tr["t"]) - 1):
        ident = ident._replace(window=accumulate(ident.window, q[k], qd[k], tau[k]))
        if (k + 1) % identify.WINDOW == 0:
            ok, ident = absorb(ident, q[k + 1], qd[k + 1])
            usable.append(bool(ok))
    truth = jnp.stack([c for i, row in enumerate(coefficient_terms(arm_plant)) for c in row[i:]])
    return np.asarray(ident.estimate), np.asarray(truth), np.asarray(theta), usable


def test_an_estimate_equal_to_the_model_gives_the_models_pvp_and_mass_matrix():
    """The estimate's layout read back two ways against references that never see it: the
    PVP's ``b2`` and ``N`` that :func:`controllers.model_pvp` reads by index against
    :func:`model.pvp_params` of the arm (eq. 10), and the mass matrix from
    :func:`identify.coefficients` against :func:`model.mass_matrix`, for 2 to 4 links."""
    from pmlum_jax import controllers as C
    from pmlum_jax import identify
    from pmlum_jax.model import coefficient_terms, mass_bias_terms, mass_matrix, pvp_params

    for name, q in (("AAP1", [0.3, -0.7, 1.1]), ("AAAP1", [0.3, -0.7, 1.1, 0.4])):
        arm, q = pj.preset(name), jnp.asarray(q)
        theta, _ = identify.init(coefficient_terms(arm), q, jnp.zeros_like(q))
        cp = pj.make_scenario(arm, np.asarray(q), np.asarray(q), identify=True).ctrl
        st = C.SteerState(*([jnp.zeros(())] * 9), coef=theta)
        np.testing.assert_allclose(C.model_pvp(arm, cp, st), (pvp_params(arm).b2, pvp_params(arm).N), rtol=1e-12)
        n = q.shape[0]
        M, _ = mass_bias_terms(arm, q, jnp.zeros_like(q), coef=identify.coefficients(theta, n))
        np.testing.assert_allclose(jnp.stack([jnp.stack(r) for r in M]), mass_matrix(arm, q), rtol=1e-12)
    two = pj.Arm(*(jnp.asarray(v[-2:]) for v in pj.preset("AAP1")))
    theta, _ = identify.init(coefficient_terms(two), jnp.zeros(2), jnp.zeros(2))
    assert [identify.index(2, i, j) for i, j in ((0, 0), (0, 1), (1, 0), (1, 1))] == [0, 1, 1, 2]
    np.testing.assert_allclose(identify.coefficients(theta, 2), coefficient_terms(two), rtol=0)


def test_the_identification_recovers_the_plants_inertia_coefficients_from_a_30_percent_wrong_model():
    """Checked against the plant's own coefficients (model.coefficient_terms of the plant the
    run never told the controller), on a run whose controller does not identify (so the data
    are those of a wrong model's PFL), the model 2.9 x off: after 10 s within 7 % at dt =
    0.01 s, and the error is the O(dt) of the torque held at each step's start (within 1.5 %
    at dt = 0.002 s); the passive row's ratios, from the torque-free equation, within 0.1 %."""
    plant = pj.preset("AAP1")._replace(**{f: getattr(pj.preset("AAP1"), f) * 0.7 for f in ("m", "L", "l", "J")})
    estimate, truth, model, usable = _identified(plant, 10.0)
    assert np.max(np.abs(model / truth - 1)) > 1.5
    np.testing.assert_allclose(estimate, truth, rtol=0.07)
    fine = _identified(plant, 10.0, dt=0.002)[0]
    np.testing.assert_allclose(fine, truth, rtol=0.015)
    # the ratios the passive row needs (N and the settled state)
    np.testing.assert_allclose(estimate[[2, 4]] / estimate[5], truth[[2, 4]] / truth[5], rtol=1e-3)
    # the first windows leave it underdetermined: not used until it settles
    assert not usable[0] and usable[-1]


def test_a_sampled_row_keeps_its_model_and_with_identify_off_a_row_is_the_same_bits():
    """Identification needs the true state and the applied torque: a sampled row (control_period
    > 0) does not identify, so identify on or off gives it the same bits; an ideal row differs."""
    arm = pj.preset("AAP1")
    plant = arm._replace(m=arm.m * 0.8)

    def run(**kw):
        scn = pj.make_scenario(arm, [0.7, 0.6, 0.8], Q_D, arm_plant=plant, dt=0.01, profile="paper", **kw)
        return pj.simulate(scn, 1.5).trajectory["q"]

    sampled = dict(control_period=0.02, approach=True, settled=True)
    np.testing.assert_array_equal(run(identify=True, **sampled), run(**sampled))
    assert np.abs(run(identify=True) - run()).max() > 1e-6


@pytest.mark.slow  # 2 x 100 rows of 200 s
def test_with_identification_the_robust_profile_holds_at_30_percent_model_error():
    """Target (a) at its hardest level, -0.3, on rows no tuning drew (seed 11): >= 95 % with
    the robust profile; its model-error remedies off, < 60 %."""
    from analysis.tuning import grid_definition
    from pmlum_jax.sweep import run_sweep

    now = run_sweep(grid_definition([-0.3], 100, 11), progress=False)
    without = run_sweep(grid_definition([-0.3], 100, 11, {**robust_entries(("identify",))}), progress=False)
    assert now["status"].eq("converged").mean() >= 0.95
    assert without["status"].eq("converged").mean() < 0.60


# --- the state observer and the delay prediction (estimator.py) ---------------------------


def _cfg(**kw):
    values = loop.resolve(3, dict(control_period=0.01, **kw))
    return loop.prepare(loop.build(values, 0.01, (0, 0), int(values["delay"]) + 1), 3)


def test_the_observers_error_recursion_has_both_poles_at_exp_minus_bandwidth_times_period():
    hw, h = _cfg(observer_bw=20.0), 0.01
    a, y = jnp.zeros(3), jnp.zeros(3)
    # the map from the estimate's error to the next one (y = the truth, here 0 at rest)
    J = jax.jacobian(lambda x: jnp.stack(estimator.observe(hw.estimator, (x[0:1], x[1:2]), a[:1], y[:1], h)))(
        jnp.zeros(2)
    )
    poles = np.linalg.eigvals(np.asarray(J).reshape(2, 2))
    np.testing.assert_allclose(poles, np.exp(-20.0 * h), rtol=1e-6)


def test_the_observer_follows_a_known_acceleration_exactly_and_averages_noise_down():
    """Truth: q = q0 + v0 t + a t^2 / 2 per joint. With the acceleration it is told, the
    observer started on the truth stays on it; on noisy angles its velocity error is far
    below the finite differences' (sqrt(2) sigma / h)."""
    hw, h, n = _cfg(observer_bw=10.0), 0.01, 3
    q0, v0, a = np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.0, -0.1]), np.array([0.2, -1.0, 0.05])
    truth = lambda t: (q0 + v0 * t + a * t * t / 2, v0 + a * t)  # noqa: E731
    x = tuple(map(jnp.asarray, truth(0.0)))
    for k in range(1, 200):
        x = estimator.observe(hw.estimator, x, jnp.asarray(a), jnp.asarray(truth(k * h)[0]), h)
    np.testing.assert_allclose(np.asarray(x[0]), truth(199 * h)[0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(x[1]), truth(199 * h)[1], atol=1e-10)
    rng = np.random.default_rng(0)
    sigma, errs = 1e-4, []
    for k in range(1, 3000):
        q, v = truth(k * h)
        x = estimator.observe(hw.estimator, x, jnp.asarray(a), jnp.asarray(q + sigma * rng.standard_normal(n)), h)
        if k > 500:
            errs.append(np.asarray(x[1]) - v)
    assert np.std(errs) < 0.05 * np.sqrt(2) * sigma / h


@pytest.mark.parametrize("delay", [1, 3])
def test_the_prediction_carries_a_delayed_reading_to_now_with_the_commanded_accelerations(delay):
    """A k-period delay, accelerations held per period (a double integrator): the predicted
    view is the true state now (solve_ivp of the same piecewise-constant acceleration)."""
    h, n = 0.01, 3
    hw = _cfg(delay=delay, predict_delay=True)
    acc = np.array([[0.3 * (j % 3) - 0.2, 1.0 - 0.1 * j, 0.05 * j] for j in range(12)])  # a_j held over update j
    x0 = np.r_[0.1, 0.2, -0.3, 0, 0, 0]
    f = lambda t, x: np.r_[x[n:], acc[min(int(t / h + 1e-9), 11)]]  # noqa: E731
    ode = solve_ivp(f, (0, 12 * h), x0, max_step=h / 50, rtol=1e-12, atol=1e-14, dense_output=True)
    st = loop.init_state(hw, jnp.asarray(ode.y[:n, 0]), jnp.asarray(ode.y[n:, 0]))
    for j in range(12):
        x = ode.sol(j * h)
        st = loop.sense(hw, st, jnp.asarray(x[:n]), jnp.asarray(x[n:]), j, h)
        if j >= delay:
            np.testing.assert_allclose(np.asarray(st.view_q), x[:n], atol=1e-10)
            np.testing.assert_allclose(np.asarray(st.view_qd), x[n:], atol=1e-9)
        st = st._replace(a_buf=jnp.concatenate([jnp.asarray(acc[j])[None], st.a_buf[:-1]]))  # what _update pushes


@pytest.mark.parametrize(
    "options, message",
    [
        ({"observer_bw": -1.0, "control_period": 0.01}, "'observer_bw' must be >= 0"),
        ({"observer_bw": 10.0}, "'observer_bw' acts at control updates: it needs a control_period > 0"),
        ({"predict_delay": True, "delay": 0}, "'predict_delay' acts at control updates"),
        ({"gain_max": 0.5}, "'gain_max' must be >= 1"),
    ],
)
def test_bad_remedy_settings_are_refused_in_one_line(options, message):
    with pytest.raises(UserError, match=message):
        pj.simulate(pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], Q_D, dt=0.01, **options), 1.0)


# --- passive-joint friction the controller plans with (§7.8) --------------------------------


@pytest.mark.parametrize("v0, rtol", [(0.005, 0.02), (0.01, 0.02), (0.05, 1e-4), (0.1, 1e-8)])
def test_the_coast_reach_is_how_far_the_tanh_friction_lets_a_pl_coast(v0, rtol):
    """solve_ivp of ``v' = -a_f tanh(v / v_s)`` to rest against :func:`coast_reach`."""
    cp = _cp(pl_coulomb=1e-4)
    a_f = float(C.friction_decel(cp, pj.preset("AAP1")))
    assert a_f == pytest.approx(1e-4 / float(pvp_params(pj.preset("AAP1")).b2))
    vs = float(cp.pl_coulomb_v)
    ode = solve_ivp(lambda t, x: [x[1], -a_f * np.tanh(x[1] / vs)], (0, 3000), [0.0, v0], rtol=1e-11, atol=1e-15)
    assert float(C.coast_reach(cp, a_f, v0)) == pytest.approx(ode.y[0, -1], rel=rtol)
    assert float(C.coast_reach(cp, 0.0, v0)) == np.inf  # a frictionless PL coasts on


def test_the_friction_aware_approach_aims_at_the_speed_that_coasts_to_q2d():
    cp = _cp(approach=True, pl_coulomb=1e-4)
    a_f = float(C.friction_decel(cp, pj.preset("AAP1")))
    q2d, q2 = -1.8456, -1.2  # q2 in the feeder quadrant next to S_b (d = -1), the PL at rest
    push, dv = C.approach_push(cp, q2, 0.0, q2d, a_f=a_f)
    dist = q2 - q2d  # along d = -1 from q2 to q2d
    assert bool(push) and float(dv) == pytest.approx(-np.sqrt(cp.approach_v**2 + 2 * a_f * dist))
    push0, dv0 = C.approach_push(cp, q2, 0.0, q2d)  # no friction assumed: approach_v
    assert bool(push0) and float(dv0) == -float(cp.approach_v)


def test_a_friction_aware_cycle_leaves_the_friction_its_share():
    arm, q2d = pj.preset("AAP1"), -1.8456
    cp = _cp(pl_coulomb=1e-4, A_max=1e3)
    a_f, N = float(C.friction_decel(cp, arm)), float(pvp_params(arm).N)
    st = C.start_cycle(arm, cp, _state(), 0.0, -1.75, -0.05, q2d, 0.001)
    T, speed, eta2 = float(st.T), 0.05, float(cp.eta2)
    left = abs(q2d + 1.75) - speed * (1 + eta2) / 2 * T
    loss = float(C.friction_loss(cp, a_f, (1 + eta2) / 2 * speed, T))
    want = -(max(eta2 * speed, np.sqrt(2 * a_f * left)) - speed + loss)  # the cycle's own change
    assert float(st.dv_pred) == pytest.approx(want, rel=1e-9) and want > 0  # braking a PL moving -
    slow = C.start_cycle(arm, cp, _state(), 0.0, -1.84, -1e-3, q2d, 0.001)  # the friction brakes enough
    frictionless = C.start_cycle(arm, _cp(A_max=1e3), _state(), 0.0, -1.84, -1e-3, q2d, 0.001)
    assert float(slow.A) == 0.0 and float(frictionless.A) > 0 and N > 0


@pytest.mark.slow  # 2 x 40 rows of 200 s at dt = 2 ms
def test_planning_with_the_passive_friction_converges_rows_the_frictionless_plan_loses():
    import dataclasses

    from analysis import robustness as R
    from pmlum_jax.sweep import run_sweep

    c = next(c for c in R.CRITERIA if c.key == "passive_coulomb")
    d = R.definition(dataclasses.replace(c, levels=(1e-4,)), "robust", False)
    d["run"]["samples"] = 10
    plain = run_sweep(d, progress=False)
    aware = run_sweep(dict(d, base=dict(d["base"], pl_coulomb=1e-4)), progress=False)
    ok = [R.success(df, 200.0).mean() for df in (plain, aware)]
    assert ok[0] <= 0.1 and ok[1] >= 0.3


# --- sawtooth moves for a rough passive joint (controllers.tooth_input, §7.11) ----------------


def test_a_sawtooth_path_is_continuous_and_its_derivatives_are_its_velocity_and_acceleration():
    """Against central differences of its own offset: out by A over T - Tf, back over Tf,
    zero outside [0, T)."""
    A, T, Tf, h = 0.03, 4.1, 0.1, 1e-6
    for s in (0.3, 2.0, 3.9, 4.03, 4.07):
        (a, v, x), (_, _, xp), (_, _, xm) = C.tooth_input(A, T, Tf, (s, s + h, s - h), s)
        (_, vp, _), (_, vm, _) = C.tooth_input(A, T, Tf, (s + h, s - h), s)
        assert v == pytest.approx((xp - xm) / (2 * h), rel=1e-6, abs=1e-12)
        assert a == pytest.approx((vp - vm) / (2 * h), rel=1e-5, abs=1e-9)
    ends = [C.tooth_input(A, T, Tf, (s,), s)[0][2] for s in (0.0, T - Tf, T - 1e-9, T, -0.1)]
    np.testing.assert_allclose(ends, [0.0, A, 0.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("saw_tol", [0.5, 0.25])
def test_with_sawtooth_moves_a_pl_at_rest_is_done_within_saw_tol_and_leaves_done_past_its_midpoint(saw_tol):
    """AAP1 with its links at rest at their targets and a planned rough PL (tol_q 5 mrad): a PL
    resting 0.3 tol_q off q2d is DONE from stage 1 when saw_tol = 0.5, and gets a sawtooth move
    when saw_tol = 0.25; one resting 0.7 tol_q off stays DONE when saw_tol = 0.5 (it leaves
    beyond 0.75 tol_q) and goes back to stage 1 when saw_tol = 0.25 (beyond 0.625 tol_q). In
    DONE it is judged by its angle: a velocity reading of one 17-bit count per millisecond
    (whose point of rest would be 0.05 rad on) does not take it out."""
    from pmlum_jax.model import mass_matrix

    arm = pj.preset("AAP1")
    entries = {**robust_entries(("identify",)), "pl_coulomb": 1e-3, "tol_q": 5e-3, "saw_tol": saw_tol}
    cp = _cp(**entries)  # identify off: the controller's model is the preset's

    def events(mode, frac, v=0.0):
        q = jnp.array([Q_D[0], Q_D[1], Q_D[2] + frac * 5e-3])
        Mp = jnp.asarray(mass_matrix(arm, q))[-1]
        st = _state(mode=jnp.int32(mode))
        return C.mode_events(arm, cp, st, 1.0, q, jnp.array([0.0, 0.0, v]), jnp.array(Q_D), 1e-3, Mp)

    placed, kept = events(C.STAGE1, 0.3), events(C.DONE, 0.7)
    assert float(placed.a_f) > 0
    wide = saw_tol == 0.5
    assert (bool(placed.done), bool(placed.tooth)) == (wide, not wide)
    assert bool(kept.to_stage1) == (not wide) and not bool(kept.done)
    count = 2 * np.pi / 131072 / 1e-3
    read = events(C.DONE, 0.3, count)
    assert float(C.coast_reach(cp, read.a_f, read.v)) > 0.05 and not bool(read.to_stage1)


def test_sawtooth_moves_position_a_rough_pl_on_either_side_of_q2d_where_cycles_cannot():
    """AAP1 at rest 0.05 rad on either side of q2d with 1e-3 N m of Coulomb friction on the
    passive joint, planned (pl_coulomb), tolerance 5 mrad: with the sawtooth moves (the robust
    profile) each run converges and holds without a steering cycle; without them (saw = false)
    neither does."""
    q_d = [1.4290, -1.0792, -1.8458]
    runs = {}
    for e0 in (-0.05, 0.05):
        for saw in (True, False):
            profile = {"profile": "robust"} if saw else robust_entries(("saw",))
            scn = pj.make_scenario(
                pj.preset("AAP1"), q_d[:2] + [q_d[2] + e0], q_d, dt=0.002, coulomb=[0.0, 0.0, 1e-3], pl_coulomb=1e-3,
                tol_q=5e-3, tol_v=5e-3, **profile,
            )  # fmt: skip
            runs[(e0, saw)] = pj.simulate(scn, 100.0).metrics
    for e0 in (-0.05, 0.05):
        on, off = runs[(e0, True)], runs[(e0, False)]
        assert on["status"] == "converged" and on["n_cycles"] == 0, on
        assert abs(on["final_q_error"][-1]) <= 5e-3
        assert off["status"] != "converged", off
    # without the passive friction planned the moves never start: the same bits with and without them
    same = [
        pj.simulate(pj.make_scenario(pj.preset("AAP1"), q_d[:2] + [q_d[2] + 0.05], q_d, dt=0.002, **p), 30.0)
        for p in ({"profile": "robust"}, robust_entries(("saw",)))
    ]
    np.testing.assert_array_equal(same[0].trajectory["q"], same[1].trajectory["q"])


@pytest.mark.slow  # 200 rows of 200 s at dt = 1 ms
def test_the_laboratory_arm_with_its_parameter_file_converges_and_holds_95_percent():
    """Target (c) of the outside-the-box issue, as docs/robustness.md and the README state it:
    the 200 rows of sweeps/mc_aap1_hardware.toml with docs/tuning/mc_aap1_hardware.toml (the
    sawtooth moves of the robust profile) converge and hold at least 20 s before the horizon
    in >= 95 % of rows (the page: 98.5 %)."""
    from analysis import robustness as R
    from pmlum_jax.sweep import run_sweep

    d = R.hardware_definition("file", R.HARDWARE_PARAMS, quick=False)
    df = run_sweep(d, progress=False)
    assert len(df) == 200 and R.success(df, d["run"]["t_final"]).mean() >= 0.95
