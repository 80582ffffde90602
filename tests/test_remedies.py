"""The remedies of docs/method.md §7: S_b approach, disturbance observer, profiles."""

import numpy as np
import pytest

import pmlum_jax as pj
from pmlum_jax import controllers as C
from pmlum_jax.cases import PAPER, paper_case
from pmlum_jax.errors import UserError
from pmlum_jax.simulation import make_scenario, metrics_to_python, rollout


def _run(arm, q0, q_d, qd0, n_steps, **kw):
    scn = make_scenario(arm, q0, q_d, qd0=qd0, dt=0.01, **kw)
    return metrics_to_python(rollout(scn, n_steps)[0])


@pytest.mark.parametrize("preset", ["AAP1", "AAAP1"])
@pytest.mark.parametrize("start", ["at rest", "moving away"])
def test_approach_brings_the_pl_into_s_b_and_it_converges(preset, start):
    """Active links at target and at rest (S_a holds at once); the PL at rest on the far side
    of its circle, or just past q2d moving away from it: S_b never holds by drift."""
    arm, q_d = pj.preset(preset), np.asarray(PAPER[preset]["q_d"])
    q0, qd0 = q_d.copy(), np.zeros_like(q_d)
    side = np.sign(q_d[-1] - np.sign(q_d[-1]) * np.pi / 2)  # the direction S_b needs
    if start == "at rest":
        q0[-1] = C.wrap(q_d[-1] + np.pi - 0.3)
    else:
        q0[-1], qd0[-1] = q_d[-1] + 0.02 * side, 0.02 * side
    assert not C.s_b(q0[-1], qd0[-1], q_d[-1])
    m = _run(arm, q0, q_d, qd0, 30000, profile="robust")
    assert m["n_approach"] >= 1 and np.isfinite(m["t_switch"])
    assert m["status"] == "converged" and m["final_q_error"][-1] <= 1e-3
    # without the approach (the other remedies on) the same PL does not converge in 300 s: at
    # rest it never enters S_b, moving away it drifts the whole circle round first
    m0 = _run(
        arm, q0, q_d, qd0, 30000, sb_margin=0.5, link_m_feedback=True, period_correction=True, dob_tau=0.5, A_max=10.0
    )
    assert m0["status"] != "converged" and m0["n_approach"] == 0
    if start == "at rest":
        assert m0["status"] == "not_switched"


def _case_c(dist_joints, **kw):
    c = paper_case("AAP1", "C", dist_joints=dist_joints)
    c.pop("meta")
    arm = c.pop("arm")
    return _run(arm, c.pop("q0"), c.pop("q_d"), c.pop("qd0"), 20000, **c, **kw)


def test_observer_lets_case_c_switch_with_the_torque_on_the_active_joints():
    literal = _case_c("active")
    assert np.isnan(literal["t1"]) and literal["status"] == "not_switched"  # PD's steady error > e1
    m = _case_c("active", profile="robust")
    assert np.isfinite(m["t1"]) and np.isfinite(m["t_switch"]) and m["status"] == "converged"
    assert max(m["final_q_error"][:-1]) < 1e-4  # below e1: the constant torque is rejected


def test_observer_leaves_the_undisturbed_stage1_loop_linear():
    """Without disturbance the estimate stays ~0 (trapezoid, O(dt^2)), so t1 is the closed form's."""
    c = paper_case("AAP1", "A")
    c.pop("meta")
    arm = c.pop("arm")
    m = _run(arm, c["q0"], c["q_d"], c["qd0"], 3000, P=c["P"], D=c["D"], dob_tau=0.5)
    t1 = C.closed_form_t1((c["q0"] - c["q_d"])[:-1], c["qd0"][:-1], c["P"], c["D"], 1e-4, 1e-4, 0.01, 30)
    assert abs(m["t1"] - t1) <= 0.02


def test_profiles_and_contradictions_are_checked():
    cp = pj.simulation.control_params(2, "robust")
    assert float(cp.approach) == 1 and float(cp.sb_margin) == 0.5
    assert float(pj.simulation.control_params(2, "robust", sb_margin=0.2).sb_margin) == 0.2  # numbers override
    with pytest.raises(UserError, match="unknown profile 'fast'; accepted: paper, robust"):
        pj.simulation.control_params(2, "fast")
    with pytest.raises(UserError, match="'approach' = false contradicts profile 'robust'"):
        pj.simulation.control_params(2, "robust", approach=False)
    with pytest.raises(UserError, match=r"'eta1' must be in \[0, 1\), got 1"):
        pj.simulation.control_params(2, eta1=1.0)


def _cli_error(capsys, argv):
    from pmlum_jax.cli import main

    try:
        rc = main(argv)
    except SystemExit as e:  # argparse
        rc = e.code
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def test_cli_bad_profile_and_contradiction_are_one_line_errors(capsys, tmp_path):
    rc, err = _cli_error(capsys, ["simulate", "--profile", "fast"])
    assert rc == 2 and "--profile" in err[-1] and "paper" in err[-1] and "robust" in err[-1]
    rc, err = _cli_error(capsys, ["simulate", "--profile", "robust", "--no-approach", "--out", str(tmp_path / "x")])
    assert rc == 2 and len(err) == 1
    assert err[0] == (
        "pmlum: error: 'approach' = false contradicts profile 'robust', which turns it on; "
        "use profile 'paper' to pick remedies one by one"
    )
    for base, expect in (
        ('profile = "fast"', "'base.profile' unknown profile 'fast'; accepted: paper, robust"),
        ('profile = "robust"\nsettled = false', "'settled' = false contradicts profile 'robust'"),
    ):
        f = tmp_path / "s.toml"
        f.write_text(f'preset = "AAP1"\n[base]\n{base}\n[run]\nt_final = 1.0\n')
        rc, err = _cli_error(capsys, ["sweep", str(f), "--dry-run"])
        assert rc == 2 and len(err) == 1 and expect in err[0], err
    f.write_text(
        'preset = "AAP1"\n[base]\nprofile = "robust"\n[run]\nt_final = 1.0\n[axes.link_m_feedback]\nvalues = [0, 1]\n'
    )
    rc, err = _cli_error(capsys, ["sweep", str(f), "--dry-run"])
    assert rc == 2 and "'axes.link_m_feedback' = 0 contradicts profile 'robust'" in err[0]


def test_profile_is_a_categorical_sweep_axis():
    from pmlum_jax.sweep import run_sweep

    df = run_sweep(
        {
            "preset": "AAP1",
            "run": {"dt": 0.01, "t_final": 30.0, "chunk_size": 4},
            "axes": {"profile": {"values": ["paper", "robust"]}, "case": {"values": ["A", "C"]}},
            "base": {"dist_joints": "active"},
        },
        progress=False,
    )
    assert sorted(zip(df["profile"], df["case"])) == [("paper", "A"), ("paper", "C"), ("robust", "A"), ("robust", "C")]
    c = df.set_index(["profile", "case"])
    assert np.isnan(c.loc[("paper", "C"), "t1"]) and np.isfinite(c.loc[("robust", "C"), "t1"])  # the observer
    assert np.isfinite(c.loc[("paper", "A"), "t1"]) and np.isfinite(c.loc[("robust", "A"), "t1"])
