"""Gain tuning: exact gradients of the surrogate loss, Adam lowers it, outputs load and run."""

import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import pmlum_jax as pj
from pmlum_jax import tuning as T
from pmlum_jax.cli import main
from pmlum_jax.sweep import read_params

# small but complete: model error, a disturbance on every joint, per-joint gains and eta
CFG = T.LossConfig(horizon=2.0, dt=0.05, K=2, n_sub=16, w_tau=1.0, w_pl=10.0)  # 8 substeps diverge on a 0.74 s cycle
SAMPLING = T.Sampling(q0_std=0.1, pl_vel=0.01, dist_max=0.002, model_error=0.05)


@pytest.fixture(scope="module")
def problem():
    c, prob = T.setup("AAP1", "A")
    cond = T.draw_conditions(c, 2, 3, 0, SAMPLING, 0.3)
    return c, prob, cond


def test_grad_matches_central_differences(problem):
    """``loss_and_grad`` (jax.value_and_grad of the loss, what ``tune`` uses) vs central FD."""
    c, prob, cond = problem
    assert not np.allclose(np.asarray(cond.dist), 0) and not np.allclose(np.asarray(cond.plant.m), c["arm"].m)
    raw = T.init_raw([1.3, 0.9], [1.6, 2.1], 2, shared=False, eta=(0.4, 0.6))

    def f(r):
        return float(T.loss_and_grad(r, CFG, prob, cond)[0][0])

    (val, terms), g = T.loss_and_grad(raw, CFG, prob, cond)
    assert all(float(terms[k]) > 0 for k in ("itse", "effort", "pl"))  # every term is live
    flat, unravel = ravel_pytree(raw)
    g_flat = np.asarray(ravel_pytree(g)[0])
    eps = 1e-5
    fd = np.array(
        [(f(unravel(flat.at[i].add(eps))) - f(unravel(flat.at[i].add(-eps)))) / (2 * eps) for i in range(flat.size)]
    )
    assert np.all(np.abs(fd) > 1e-8)  # every parameter moves the loss
    err = np.linalg.norm(g_flat - fd) / np.linalg.norm(fd)
    assert err < 1e-4 and np.max(np.abs(g_flat - fd) / np.abs(fd)) < 1e-4, (g_flat, fd)


@pytest.fixture(scope="module")
def tuned():
    res = T.tune(
        "AAP1",
        "A",
        iters=6,
        batch=2,
        seed=3,
        shared=False,
        tune_eta=True,
        lr=0.05,
        cfg=CFG,
        sampling=SAMPLING,
        progress=False,
    )
    return res


def test_adam_lowers_the_training_loss(tuned, problem):
    h = tuned.history
    assert h.shape == (6,) and np.all(np.isfinite(h))
    assert h[-1] < h[0]
    # the final parameters are better than the initial ones on the training batch
    _, prob, cond = problem
    raw = T.init_raw(
        tuned.params["P"], tuned.params["D"], 2, shared=False, eta=(tuned.params["eta1"], tuned.params["eta2"])
    )
    final = float(T.loss_and_grad(raw, CFG, prob, cond)[0][0])
    assert final < h[0]
    assert tuned.final_loss == pytest.approx(final, rel=1e-12)  # loss.png's last point: tuned.toml's loss
    assert all(p > 0 for p in tuned.params["P"] + tuned.params["D"])
    assert 0 < tuned.params["eta1"] < 1 and 0 < tuned.params["eta2"] < 1


@pytest.mark.slow
def test_outputs_load_and_simulate(tuned, tmp_path):
    T.compare(tuned, n_eval=2, t_final=5.0, dt=0.02, grid_n=2)
    files = tuned.write(tmp_path / "tune")
    assert {f.name for f in files} == {"tuned.toml", "loss.png", "comparison.csv", "comparison.md"}
    assert all(f.stat().st_size > 0 for f in files)
    df = tuned.comparison
    assert list(df["gains"])[0] == "paper" and list(df["gains"])[-1] == "tuned" and len(df) == 3
    assert "sb_margin = 0.3" in (tmp_path / "tune" / "comparison.md").read_text()
    base = read_params(tmp_path / "tune" / "tuned.toml")
    assert set(base) == {"P", "D", "eta1", "eta2"}
    np.testing.assert_array_equal(base["P"], tuned.params["P"])
    np.testing.assert_array_equal(base["D"], tuned.params["D"])
    assert base["eta1"] == tuned.params["eta1"]
    rc = main(
        [
            "simulate",
            "--params",
            str(tmp_path / "tune" / "tuned.toml"),
            "--t-final",
            "5",
            "--dt",
            "0.01",
            "--out",
            str(tmp_path / "sim"),
        ]
    )
    assert rc == 0
    import json

    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["t_final"] == 5


def test_shared_toml_is_scalar_and_bad_config_fails():
    res = T.TuneResult(
        params={"P": [2.0, 2.0], "D": [3.0, 3.0]},
        initial={},
        history=np.ones(1),
        terms={},
        path={},
        preset="AAP1",
        case="A",
        shared=True,
        tune_eta=False,
        seed=0,
        cfg=CFG,
        sampling=SAMPLING,
        options=dict(sb_margin=0.3, link_m_feedback=True),
    )
    text = res.toml()
    assert "P = 2.0\n" in text and "eta1" not in text
    with pytest.raises(ValueError, match="n_sub"):
        T.LossConfig(n_sub=7)
    assert pj.make_scenario  # the package API stays importable alongside
