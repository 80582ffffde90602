"""Everything vmaps, and bad input fails early with a message naming the field."""

import re

import jax
import numpy as np
import pytest

import pmlum_jax as pj
from pmlum_jax.simulation import rollout, rollout_batch, stack

QD = np.array([1.4290, -1.0792, -1.8458])


@pytest.mark.slow
def test_batch_of_64_equals_64_single_runs():
    rng = np.random.default_rng(0)
    arm = pj.preset("AAP1")
    scns = []
    for i in range(64):
        q0 = QD + rng.normal(0, 0.3, 3)
        qd0 = [0.0, 0.0, rng.uniform(-0.1, 0.1)]
        scns.append(
            pj.make_scenario(
                arm,
                q0,
                QD,
                qd0=qd0,
                P=rng.uniform(0.8, 3),
                D=rng.uniform(1, 3),
                eta1=rng.uniform(0, 0.9),
                eta2=rng.uniform(0, 0.9),
                sb_margin=0.3,
                link_m_feedback=bool(i % 2),
                dt=1e-2,
            )
        )
    n_steps = 3000
    batch = jax.tree.map(np.asarray, rollout_batch(stack(scns), n_steps))
    assert len(set(batch["status"].tolist())) > 1  # the batch exercises several outcomes
    for i in range(64):
        single = jax.tree.map(np.asarray, rollout(scns[i], n_steps)[0])
        for k, v in single.items():  # bitwise: see the ISA note in pmlum_jax/__init__.py
            np.testing.assert_array_equal(batch[k][i], v, err_msg=k)


def test_float32_option_runs_in_single_precision():
    import jax.numpy as jnp

    scn = pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], QD, dt=1e-2, dtype=jnp.float32)
    met, (q, *_rest) = rollout(scn, 1500, True)
    assert q.dtype == jnp.float32
    ref, _ = rollout(pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], QD, dt=1e-2), 1500)
    assert np.isfinite(float(ref["t1"])) and abs(float(met["t1"]) - float(ref["t1"])) <= 0.05
    # and nothing of it in float64: Python constants in a select would make it float64 work
    hlo = rollout.lower(scn, 1500, True).compile().as_text()
    assert not re.findall(r"= f64\[[^\]]*\]\S* ([\w-]+)\(", hlo)


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: pj.preset("AAP9"), "AAP1, AAP2, AAAP1, AAAP2"),
        (lambda: pj.Arm(m=[1, -1], L=[1, 1], l=[0.5, 0.5], J=[0.1, 0.1]), "'m'"),
        (lambda: pj.Arm(m=[1, 1], L=[1, 0], l=[0.5, 0.5], J=[0.1, 0.1]), "'L'"),
        (lambda: pj.Arm(m=[1, 1], L=[1, 1], l=[0.5, 0.5], J=[0.1, 0]), "'J'"),
        (lambda: pj.Arm(m=[1, 1], L=[1, 1], l=[0.5, 1.5], J=[0.1, 0.1]), "'l'"),
        (lambda: pj.Arm(m=[1, 1, 1], L=[1, 1], l=[0.5, 0.5], J=[0.1, 0.1]), "'L'"),
        (lambda: pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6], QD), "'q0'"),
        (lambda: pj.make_scenario(pj.preset("AAP1"), [0.7, np.nan, 0.8], QD), "'q0'"),
        (lambda: pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], QD, P=[1, 2, 3]), "'P'"),
        (lambda: pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], QD, D=-1), "'D'"),
        (lambda: pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], QD, eta1=1.0), "'eta1'"),
        (lambda: pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], QD, eta2=-0.1), "'eta2'"),
        (lambda: pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], QD, dt=0), "'dt'"),
        (lambda: pj.paper_case("AAP1", "D"), "A, B, C"),
        (lambda: pj.paper_case("AAP1", "C", dist_joints="some"), "'dist_joints'"),
    ],
)
def test_bad_input_names_the_field(call, field):
    with pytest.raises(ValueError) as e:
        call()
    msg = str(e.value)
    assert field in msg and "\n" not in msg


def test_diverging_row_is_flagged_not_fatal():
    arm = pj.preset("AAP1")
    ok = pj.make_scenario(arm, [0.7, 0.6, 0.8], QD, dt=1e-2)
    # an absurd amplitude from the ideal PVP start on the singular edge spins the PL up
    bad = pj.make_scenario(
        arm, [QD[0], QD[1], -np.pi / 2 - 1e-9], QD, qd0=[0, 0, -5.0], steer_start=True, dt=1e-2, eta2=0.0
    )
    met = jax.tree.map(np.asarray, rollout_batch(stack([ok, bad]), 2000))
    assert pj.simulation.STATUSES[met["status"][1]] == "diverged"
    assert pj.simulation.STATUSES[met["status"][0]] != "diverged"
    assert np.all(np.isfinite(met["final_q_error"][1]))  # frozen at its last finite state


def test_rollout_batch_pads_to_the_devices_and_unpads():
    """An odd batch over the host devices gives each row's single-run result, unpadded."""
    import jax

    from pmlum_jax.simulation import rollout, rollout_batch, stack

    arm = pj.preset("AAP1")
    rng = np.random.default_rng(5)
    scns = [
        pj.make_scenario(arm, rng.uniform(0.3, 1.0, 3), [1.4290, -1.0792, -1.8458], dt=0.01, profile="robust")
        for _ in range(5)
    ]
    met = rollout_batch(stack(scns), 300)
    assert met["t1"].shape == (5,) and len(jax.devices()) >= 1
    for i, s in enumerate(scns):
        one, _ = rollout(s, 300)
        for k in ("t1", "final_q_error", "max_abs_tau", "status"):
            np.testing.assert_array_equal(np.asarray(met[k][i]), np.asarray(one[k]))


def test_a_sweep_compiles_once_per_shape():
    """Three chunks of one sweep: one trace of the batched rollout (the design rests on it)."""
    from pmlum_jax.simulation import _rollout_batch
    from pmlum_jax.sweep import run_sweep

    definition = {
        "name": "traces",
        "preset": "AAP1",
        "run": {"dt": 0.02, "t_final": 2.0, "chunk_size": 4},
        "axes": {"q0_1": {"uniform": [0.4, 1.0]}, "eta1": {"values": [0.3, 0.5, 0.7]}},
    }
    definition["run"]["samples"] = 4  # 12 rows -> 3 chunks
    before = _rollout_batch._cache_size()
    df = run_sweep(definition, progress=False)
    assert len(df) == 12 and _rollout_batch._cache_size() == before + 1
    run_sweep(dict(definition, seed=1), progress=False)  # other data, same shapes: no new trace
    assert _rollout_batch._cache_size() == before + 1


@pytest.mark.slow  # the reverse-mode rollout compiles for about 20 s
def test_rollout_gradient_is_finite_and_matches_central_differences():
    """The rollout is differentiable in every initial angle (the PL's too: rows that do not start
    steering at t = 0 must not leak the NaN of a cycle never started into the gradient)."""
    import jax

    from pmlum_jax.simulation import rollout

    scn = pj.make_scenario(pj.preset("AAP1"), [0.7, 0.6, 0.8], [1.4290, -1.0792, -1.8458], dt=0.01, profile="robust")

    def f(q0):
        return rollout(scn._replace(q0=q0), 300)[0]["final_endpoint_error"]

    g = np.asarray(jax.grad(f)(scn.q0))
    h = 1e-6
    fd = np.array([(f(scn.q0 + h * e) - f(scn.q0 - h * e)) / (2 * h) for e in np.eye(3)])
    assert np.all(np.isfinite(g)) and np.all(np.abs(fd) > 1e-3)
    np.testing.assert_allclose(g, fd, rtol=1e-6)
