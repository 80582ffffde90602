"""Tuning: the ES estimator against finite differences of the smoothed objective, a tuned run
beating a bad start on held-out rows, the command line's refusals, interrupt (Ctrl-C, SIGTERM,
SIGKILL) and resume bit for bit, and tuned.toml read back by ``simulate --params`` and
``sweep --params``.

Every rollout here has one shape (16 rows, 100 s at dt = 0.05 s), so the file compiles once.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from scipy.stats import norm

from pmlum_jax import tuning as T
from pmlum_jax.cli import main
from pmlum_jax.io import folder_lock
from pmlum_jax.sweep import load_definition, read_params, read_toml

BATCH = 16  # rows per rollout call: 2 pairs x 4 rows, and every other call here
TINY = {
    "name": "tiny",
    "seed": 0,
    "preset": "AAP1",
    "case": "A",
    "base": {"profile": "robust", "tol_q": 0.005, "tol_v": 0.005},
    "run": {"dt": 0.05, "t_final": 100.0, "samples": 16, "chunk_size": BATCH},
    "axes": {"q0_3": {"uniform": [0.7, 0.9]}},
}
SETTINGS = T.Settings(iters=12, train_rows=16, rows=4, pairs=2, sigma=0.3, lr=0.15, check_every=4, check_rows=16)


def _toml(d: dict) -> str:
    lines = [f'name = "{d["name"]}"', f"seed = {d['seed']}", f'preset = "{d["preset"]}"', f'case = "{d["case"]}"']
    for table in ("base", "run"):
        lines.append(f"[{table}]")
        for k, v in d[table].items():
            lines.append(f"{k} = " + (f'"{v}"' if isinstance(v, str) else str(v).lower()))
    for name, spec in d["axes"].items():
        lines.append(f"[axes.{name}]")
        lines += [f"{k} = {v}" for k, v in spec.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def tiny_file(tmp_path_factory):
    """The tiny sweep as a file, with a deliberately bad start (eta2 = 0.45: most rows time out)."""
    path = tmp_path_factory.mktemp("tiny") / "tiny.toml"
    bad = dict(TINY, base=dict(TINY["base"], eta2=0.45))
    path.write_text(_toml(bad))
    return path


def test_es_gradient_matches_finite_differences_of_the_smoothed_objective():
    """A hybrid-like score (two steps and a bowl) whose Gaussian smoothing is known in closed
    form: the antithetic estimate of ``es_gradient`` converges to the central differences of
    ``F_s``, though the pathwise derivative is 0 almost everywhere on the steps."""
    sigma, z = 0.2, np.array([0.25, -0.1])

    def f(Z):
        return (Z[:, 0] > 0.3) + 2.0 * (Z[:, 1] > -0.2) + 0.5 * Z[:, 0] ** 2

    def F(z):  # E f(z + sigma eps), eps ~ N(0, I)
        return norm.cdf((z[0] - 0.3) / sigma) + 2 * norm.cdf((z[1] + 0.2) / sigma) + 0.5 * (z[0] ** 2 + sigma**2)

    h = 1e-5
    fd = np.array([(F(z + h * e) - F(z - h * e)) / (2 * h) for e in np.eye(2)])
    eps = np.random.default_rng(0).standard_normal((400_000, 2))
    g = T.es_gradient(f(z + sigma * eps), f(z - sigma * eps), eps, sigma)
    np.testing.assert_allclose(g, fd, rtol=0.02)
    assert np.all(np.abs(fd) > 0.5)  # both coordinates are live


def test_space_stays_in_range_and_refuses_bad_names():
    d = load_definition(TINY)
    pool = T.Pool.draw(d, 2, 1)
    sp = T.make_space(d, ["eta1", "P", "D_2", "approach_v"], {"eta1": (0.3, 0.9)}, pool)
    start = np.array([0.7, 1.01, 1.775, 0.05])  # the robust profile's eta1, approach_v; case A's gains
    X = sp.x(np.array([[-50.0, -50, -50, -50], [50, 50, 50, 50]]))
    np.testing.assert_allclose(X, [[0.3, *(start[1:] / 4)], [0.9, *(start[1:] * 4)]], rtol=1e-12)
    np.testing.assert_allclose(sp.x(sp.z0)[0], start, rtol=1e-12)
    assert [k.log for k in sp.knobs] == [False, True, True, True]
    for names, ranges, msg in (
        (["tol_q"], None, "success tolerance"),
        (["approach"], None, "a switch"),
        (["bogus"], None, "not a controller option"),
        (["eta1"], {"eta1": (0.2, 1.5)}, "outside the declared range"),
        (["q0_3"], None, "not a controller option"),
        (["dob_tau"], {"dob_tau": (0.6, 2.0)}, "outside its interval"),
        (["P", "P_1"], None, "both P"),
        (["P_1", "P"], None, "both P"),
    ):
        with pytest.raises(ValueError, match=msg):
            T.make_space(d, names, ranges, pool)
    profiles = load_definition(dict(TINY, axes=dict(TINY["axes"], profile={"values": ["paper", "robust"]})))
    with pytest.raises(ValueError, match="sweeps 'profile' as an axis"):
        T.make_space(profiles, ["eta1"])
    # a point far out, or a value rounded to 6 digits, stays inside an interval open at its end
    eta = T.make_space(d, ["eta2"], None, pool)
    assert eta.knobs[0].hi == 1.0 and 0 < eta.values(np.array([80.0]))["eta2"] < 1


def test_row_scores():
    met = dict(
        status=np.array([0, 0, 1, 3, 4]),
        t_converged=np.array([50.0, 100.0, np.nan, np.nan, np.nan]),
        max_abs_tau=np.array([1.0, 3.0, 1.0, 1.0, 1.0]),
    )
    s = T.row_scores(met, T.Objective(t_final=200.0, tau_max=2.0))
    np.testing.assert_allclose(s, [0.25, 0.5 + 0.5, 3.5, 3.0, 4.0])
    met["max_abs_tau"] = np.array([1.0, np.nan, np.inf, 5.0, 1.0])  # diverged rows: a failure's cost, finite
    s = T.row_scores(met, T.Objective(t_final=200.0, tau_max=2.0))
    np.testing.assert_allclose(s, [0.25, 0.5 + 3.0, 3.5 + 3.0, 3.0 + 1.5, 4.0])


def _fake_tables(space, iters, best_at, scale=None):
    """``history.csv`` and ``checks.csv`` of a run per method without a rollout: each
    method's validation is lowest at iteration ``best_at[method]`` (0.5; a later check ties
    it), and its minibatch objective is ``scale[method]`` times the others'."""
    rng = np.random.default_rng(0)
    traces = []
    for m, best in best_at.items():
        tr, z = T.Trace(m), space.z0.copy()
        for it in range(iters + 1):
            f = 0.5 if it in (best, iters) else 1.0
            tr.checks.append((it, f, z.copy()))
            if f < tr.best_f:  # what run_method keeps
                tr.best_f, tr.best_z = f, z.copy()
            if it < iters:
                tr.path.append(z.copy())
                tr.objective.append((scale or {}).get(m, 1.0) * (1.0 + 0.01 * rng.standard_normal()))
                z = z + 0.03 * rng.standard_normal(z.size)
        traces.append(tr)
    frames = [pd.concat([f(space, tr) for tr in traces]) for f in (T.history_frame, T.checks_frame)]
    return traces, *frames


def _labels(ax):
    """The labels of the y ticks inside the axis' limits, as drawn."""
    ax.figure.canvas.draw()
    lo, hi = sorted(ax.get_ylim())
    return [t.get_text() for t, v in zip(ax.get_yticklabels(), ax.get_yticks()) if lo <= v <= hi and t.get_text()]


def test_progress_figure_marks_each_chosen_check_where_it_was_made():
    """Each method's output is drawn at the iteration of its chosen check (it was drawn at the
    last iteration), on the parameter panels and the objective panel; every line lies inside
    the objective panel (random search's minibatch best ran off its top)."""
    d = load_definition(TINY)
    space = T.make_space(d, ["eta1", "P", "e1"], None, T.Pool.draw(d, 1, 0))
    best_at = {"es": 2, "cma": 4, "random": 1}
    traces, history, checks = _fake_tables(space, 4, best_at, scale={"random": 6.0})
    chosen = T.chosen_checks(checks).set_index("method")
    for tr in traces:  # the chosen check is run_method's best: the first of equal minima
        assert chosen.loc[tr.method, "iteration"] == best_at[tr.method]
        np.testing.assert_allclose(chosen.loc[tr.method, space.names], space.x(tr.best_z)[0], rtol=1e-5)
    fig = T.plot_progress(space, history, checks)
    obj, *panels = fig.axes[: 1 + len(space.knobs)]
    rings = {
        (ln.get_xdata()[0], ln.get_ydata()[0]) for ln in obj.lines if ln.get_mfc() == "none" and len(ln.get_xdata())
    }
    assert rings == {(best_at[m], chosen.loc[m, "validation"]) for m in best_at}
    for ax, name in zip(panels, space.names):
        for i, m in enumerate(best_at):
            dots = [ln for ln in ax.lines if ln.get_color() == f"C{i}" and len(ln.get_xdata()) == 1]
            assert [(ln.get_xdata()[0], ln.get_ydata()[0]) for ln in dots] == [(best_at[m], chosen.loc[m, name])], (
                name,
                m,
            )
    lo, hi = obj.get_ylim()
    ys = np.concatenate([ln.get_ydata() for ln in obj.lines if len(ln.get_xdata())])
    assert lo <= ys.min() and ys.max() <= hi


def test_progress_figure_of_a_short_run_labels_its_ticks_apart():
    """A 3-iteration run moves each option a little: every panel, log-scaled or not, shows at
    least two labelled ticks and no label twice (it showed 1.8, 1.8, 1.7, ... and one tick)."""
    d = load_definition(TINY)
    space = T.make_space(d, ["P", "D", "e1", "eta1"], None, T.Pool.draw(d, 1, 0))
    _, history, checks = _fake_tables(space, 3, {"es": 2, "cma": 3})
    fig = T.plot_progress(space, history, checks)
    assert [ax.get_yscale() for ax in fig.axes[1:5]] == ["log", "log", "log", "linear"]
    for ax in fig.axes[:5]:
        labels = _labels(ax)
        assert len(labels) >= 2 and len(set(labels)) == len(labels), (ax.get_ylabel(), labels)


@pytest.fixture(scope="module")
def tuned(tiny_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    res = T.tune(tiny_file, ["eta2"], settings=SETTINGS, held_out_rows=32, out=out, progress=False)
    return res, out


def test_tuned_beats_the_bad_start_on_held_out_rows(tuned):
    res, out = tuned
    tab = res["table"].set_index("setting")
    assert tab.loc["defaults", "n"] == 32
    assert res["values"]["es"]["eta2"] > 0.5  # moved away from 0.45
    assert tab.loc["es", "success"] >= tab.loc["defaults", "success"] + 0.25, tab
    assert tab.loc["es", "rollouts"] == SETTINGS.iters * BATCH + 4 * SETTINGS.check_rows
    tr = res["traces"][0]
    assert tr.checks[-1][1] < tr.checks[0][1]  # validation objective fell
    text = (out / "tuned.toml").read_text()
    assert 'status = "complete"' in text and 'method = "es"' in text
    for name in ("comparison.csv", "comparison.md", "history.csv", "checks.csv", "progress.png"):
        assert (out / name).stat().st_size > 0


@pytest.mark.slow  # compiles the single-run rollout of simulate: about 10 s more
def test_tuned_toml_round_trips_through_sweep_and_simulate(tuned, tiny_file, tmp_path):
    res, out = tuned
    params = read_params(out / "tuned.toml")
    assert params["profile"] == "robust" and params["eta2"] == res["values"]["es"]["eta2"]
    assert read_toml(out / "tuned.toml")["tuning"]["sweep"] == str(tiny_file)
    # sweep --params: the rows' results equal the tuner's own rollouts of the same rows and values
    assert (
        main(
            [
                "sweep",
                str(tiny_file),
                "--params",
                str(out / "tuned.toml"),
                "--out",
                str(tmp_path / "sw"),
                "--no-progress",
            ]
        )
        == 0
    )
    from pmlum_jax.sweep import load_results

    df, _ = load_results(tmp_path / "sw")
    d = load_definition(tiny_file)
    pool = T.Pool.draw(d, 0, d.seed)
    met = res["evaluator"].run(pool, np.arange(len(pool)), np.full((len(pool), 1), params["eta2"]))
    np.testing.assert_array_equal(df["t_converged"].to_numpy(), met["t_converged"])
    np.testing.assert_array_equal(df["max_abs_tau"].to_numpy(), met["max_abs_tau"])
    # simulate --params: the value reaches the run's settings
    rc = main(
        [
            "simulate",
            "--params",
            str(out / "tuned.toml"),
            "--t-final",
            "1",
            "--dt",
            "0.05",
            "--out",
            str(tmp_path / "sim"),
        ]
    )
    assert rc == 0
    settings = json.loads((tmp_path / "sim" / "summary.json").read_text())["settings"]
    assert settings["eta2"] == params["eta2"] and settings["profile"] == "robust"


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--tune", "tol_q"], "success tolerance"),
        (["--tune", "link_m_feedback"], "a switch"),
        (["--tune", "eta1", "--range", "eta1=0.5:1.2"], "outside the declared range"),
        (["--tune", "eta1", "--iters", "0"], "'--iters' must be an integer >= 1"),
        (["--tune", "eta1", "--pairs", "-1"], "'--pairs' must be an integer >= 1"),
        (["--tune", "eta1", "--tau-max", "0"], "'--tau-max' must be a finite torque > 0"),
        (["--tune", "eta1", "--tau-max", "-2"], "'--tau-max' must be a finite torque > 0"),
        (["--tune", "eta1", "--range", "eta1"], "NAME=LO:HI"),
        (["--tune", "eta1", "--range", "eta1=0.2:0.8", "--range", "eta1=0.3:0.9"], "'--range' names eta1 twice"),
        (["--tune", "eta2", "--objective", "median"], "'--objective' must be one of mean, cvar:ALPHA (0 < ALPHA"),
        (["--tune", "eta2", "--objective", "cvar:0"], "'--objective' must be one of mean, cvar:ALPHA (0 < ALPHA"),
        (["--tune", "eta2", "--objective", "cvar:1.5"], "got 'cvar:1.5'"),
        (["--tune", "eta2", "--objective", "cvar:x"], "got 'cvar:x'"),
        (["--tune", "eta2", "--objective", "worst:q0_3"], "'q0_3' is not a grid axis of"),
        (["--tune", "eta2", "--widen", "eta1=0.1:0.2"], "'--widen' eta1: not a random axis of"),
        (["--tune", "eta2", "--widen", "q0_3=0.9:0.7"], "'--widen' q0_3=0.9:0.7: needs finite LO < HI"),
        (["--tune", "eta2", "--widen", "q0_3"], "'--widen' takes NAME=LO:HI"),
        (["--tune", "eta2", "--widen", "q0_3=0.6:1", "--widen", "q0_3=0.5:1"], "'--widen' names q0_3 twice"),
        (["--tune", "eta2", "--shift", "q0_3=nan:1"], "'--shift' q0_3=nan:1: needs finite LO < HI"),
        (["--tune", "eta2", "--shift", "dist=0:1"], "'--shift' dist: not a random axis of"),
    ],
)
def test_cli_refusals(args, msg, tiny_file, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(T, "rollout_batch", lambda *a, **k: pytest.fail("rolled out before refusing"))
    assert main(["tune", str(tiny_file), *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pmlum: error: ") and msg in err and err.count("\n") == 1, err


def test_cli_refuses_a_sweep_without_random_axes(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(T, "rollout_batch", lambda *a, **k: pytest.fail("rolled out before refusing"))
    grid = dict(TINY, axes={"q0_3": {"values": [0.7, 0.8]}})
    (tmp_path / "grid.toml").write_text(_toml(grid))
    assert main(["tune", str(tmp_path / "grid.toml"), "--tune", "eta1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no random axes" in err and err.count("\n") == 1


def test_a_second_tuning_run_on_a_folder_in_use_stops_at_once(tiny_file, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(T, "rollout_batch", lambda *a, **k: pytest.fail("rolled out before refusing"))
    out = tmp_path / "o"
    out.mkdir()
    with folder_lock(out, T.LOCK_NAME, "tuning run"):  # what a running `pmlum tune --out o` holds
        assert main(["tune", str(tiny_file), "--tune", "eta2", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "is in use by another tuning run" in err and err.count("\n") == 1, err
    assert not (out / "run.json").exists()  # the refused run wrote nothing


def _ctrl_c():
    raise KeyboardInterrupt  # what Ctrl-C raises (SIGINT itself is ignored in a background job)


def _sigterm():
    os.kill(os.getpid(), signal.SIGTERM)


def _tune_args(tiny_file, out) -> list[str]:
    """A 6-iteration tuning run into ``out``, what the interrupt and resume tests run."""
    args = ["tune", str(tiny_file), "--tune", "eta2", "--iters", "6", "--train-rows", "16", "--rows", "4"]
    args += ["--pairs", "2", "--sigma", "0.3", "--check-every", "2", "--check-rows", "16", "--held-out-rows", "16"]
    return args + ["--out", str(out), "--no-progress"]


def _found(out):
    """What a tuning run in ``out`` found: all it wrote but its wall times and its command."""
    import pandas as pd

    toml = read_toml(out / "tuned.toml")
    toml["tuning"].pop("command", None)  # the command line, where main() was not given one
    tables = {name: pd.read_csv(out / name) for name in ("history.csv", "checks.csv")}
    return toml, tables, pd.read_csv(out / "comparison.csv").drop(columns="wall_s")


def _assert_same_run(out, expected):
    import pandas as pd

    toml, tables, comparison = _found(out)
    assert toml == expected[0]
    for name, table in tables.items():
        pd.testing.assert_frame_equal(table, expected[1][name], check_exact=True)
    pd.testing.assert_frame_equal(comparison, expected[2], check_exact=True)


@pytest.fixture(scope="module")
def uninterrupted(tiny_file, tmp_path_factory):
    """What the tuning run of :func:`_tune_args` finds when nothing stops it."""
    out = tmp_path_factory.mktemp("uninterrupted") / "o"
    assert main(_tune_args(tiny_file, out)) == 0
    return _found(out)


@pytest.mark.parametrize("interrupt, status, word", [(_ctrl_c, 130, "interrupted"), (_sigterm, 143, "terminated")])
def test_interrupt_writes_best_so_far_and_resumes(
    interrupt, status, word, tiny_file, uninterrupted, tmp_path, capsys, monkeypatch
):
    """Ctrl-C and SIGTERM alike; the resumed run ends bit for bit where an uninterrupted one does."""
    args = _tune_args(tiny_file, tmp_path / "o")
    real, calls = T.Evaluator.candidates, []

    def flaky(self, *a, **k):
        calls.append(1)
        if len(calls) == 4:
            interrupt()
        return real(self, *a, **k)

    monkeypatch.setattr(T.Evaluator, "candidates", flaky)
    assert main(args) == status
    assert f"pmlum: {word}: best parameters so far" in capsys.readouterr().err
    toml = read_toml(tmp_path / "o" / "tuned.toml")
    assert toml["tuning"]["status"] == "interrupted" and toml["tuning"]["iterations"] == 3
    assert 0 < toml["base"]["eta2"] < 1
    monkeypatch.setattr(T.Evaluator, "candidates", real)
    done = []
    monkeypatch.setattr(T.Evaluator, "candidates", lambda self, *a, **k: done.append(1) or real(self, *a, **k))
    assert main(args) == 0
    assert len(done) == 3  # resumed at iteration 3 of 6
    assert read_toml(tmp_path / "o" / "tuned.toml")["tuning"]["status"] == "complete"
    _assert_same_run(tmp_path / "o", uninterrupted)


@pytest.mark.slow  # a subprocess and its compile (10-20 s); the default set resumes after Ctrl-C and SIGTERM (above)
def test_a_killed_tuning_run_resumes_bit_for_bit(tiny_file, uninterrupted, tmp_path):
    """SIGKILL (no clean-up at all) once an iteration's checkpoint is on disk; the same command
    resumes from it and ends where an uninterrupted run does."""
    out = tmp_path / "o"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pmlum_jax", *_tune_args(tiny_file, out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "checkpoint_es.pkl").exists():
            assert proc.poll() is None, f"the run ended before its first checkpoint: {proc.communicate()[1]}"
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "comparison.csv").exists(), "the kill must land before the run ended"
    assert main(_tune_args(tiny_file, out)) == 0
    _assert_same_run(out, uninterrupted)


def test_a_folder_of_another_tuning_run_is_refused(tiny_file, tmp_path, capsys, monkeypatch):
    out = tmp_path / "o"
    out.mkdir()
    (out / "run.json").write_text('{"fingerprint": "another run"}')
    monkeypatch.setattr(T, "rollout_batch", lambda *a, **k: pytest.fail("rolled out before refusing"))
    assert main(_tune_args(tiny_file, out)) == 2
    err = capsys.readouterr().err
    assert err == f"pmlum: error: {out} holds another tuning run (other file or settings); use another --out\n"


def test_a_check_cut_short_is_run_on_resume(tiny_file, tmp_path, capsys, monkeypatch):
    """An interrupt during a validation check (the slow part of an iteration): the resumed run
    runs that check first, so every due check is in the record."""
    import pandas as pd

    args = ["tune", str(tiny_file), "--tune", "eta2", "--iters", "4", "--train-rows", "16", "--rows", "4"]
    args += ["--pairs", "2", "--check-every", "2", "--check-rows", "16", "--held-out-rows", "16"]
    args += ["--out", str(tmp_path / "o"), "--no-progress"]
    real, checks = T.Evaluator.run, []

    def cut(self, pool, idx, X=None):
        if X is not None and np.all(X == X[0]):  # one point on every row: a check
            checks.append(1)
            if len(checks) == 2:  # the check after iteration 2 (the first is the start's)
                raise KeyboardInterrupt
        return real(self, pool, idx, X)

    monkeypatch.setattr(T.Evaluator, "run", cut)
    assert main(args) == 130
    capsys.readouterr()
    monkeypatch.setattr(T.Evaluator, "run", real)
    assert main(args) == 0
    checks = pd.read_csv(tmp_path / "o" / "checks.csv")
    assert list(checks["iteration"]) == [0, 2, 4]


# --- risk-aware tuning: objectives, training and shifted rows, the bias estimate -----------------


def test_cvar_and_worst_level_of_known_scores():
    """CVaR: the mean of the worst ceil(alpha n) scores (0.1 x 30 is 3 rows, not 4); worst: the
    largest per-level mean; both per candidate along the last axis."""
    s = np.arange(1.0, 11.0)
    assert T.Risk("cvar", 0.2)(s) == 9.5  # 9 and 10
    assert T.Risk("cvar", 0.25)(s) == 9.0  # ceil(2.5) = 3 rows: 8, 9, 10
    assert T.Risk("cvar", 0.01)(s) == 10.0  # at least one row
    assert T.Risk("cvar", 1.0)(s) == T.Risk()(s) == 5.5
    assert T.Risk("cvar", 0.1)(np.arange(30.0)) == 28.0  # 27, 28, 29
    np.testing.assert_array_equal(T.Risk("cvar", 0.5)(np.array([[4.0, 1, 3, 2], [0, 0, 8, 0]])), [3.5, 4.0])
    scores, levels = np.array([[1.0, 5, 3, 10, 0], [2, 2, 2, 2, 9]]), np.array(["a", "b", "a", "c", "c"])
    np.testing.assert_array_equal(T.Risk("worst", axis="dist")(scores, levels), [5.0, 5.5])  # b: 5; c: (2 + 9) / 2
    assert str(T.Risk("cvar", 0.2)) == "cvar:0.2" and str(T.Risk("worst", axis="dist")) == "worst:dist"


def test_es_gradient_of_a_cvar_fitness_matches_finite_differences():
    """The ES estimate with each candidate's fitness the CVaR over fixed rows (the worst half of
    four rows of steps and bowls) converges to the central differences of the smoothed CVaR
    ``E_eps CVaR(z + s eps)`` (computed on one large sample of eps: common random numbers)."""
    sigma, z, c = 0.2, np.array([0.25, -0.1]), np.array([-0.3, 0.0, 0.2, 0.4])
    cvar = T.Risk("cvar", 0.5)

    def f(Z):  # (P, 2) points -> (P,) CVaR over the four rows
        rows = (Z[:, :1] > c) + (Z[:, :1] - c) ** 2 + 2.0 * (Z[:, 1:] > -0.2) * c**2
        return cvar(rows)

    ref = np.random.default_rng(1).standard_normal((400_000, 2))
    h = 0.01
    fd = np.array([np.mean(f(z + h * e + sigma * ref) - f(z - h * e + sigma * ref)) / (2 * h) for e in np.eye(2)])
    eps = np.random.default_rng(0).standard_normal((400_000, 2))
    g = T.es_gradient(f(z + sigma * eps), f(z - sigma * eps), eps, sigma)
    np.testing.assert_allclose(g, fd, rtol=0.05)
    assert np.all(np.abs(fd) > 0.2)  # both coordinates are live


def _fake_rollout(scn, n_steps):
    """A stand-in for ``rollout_batch``, NumPy and the same on every machine: rows converge
    where eta2 is near 0.72 (a band that narrows with q0_3), sooner nearer to it."""
    eta2, q = np.asarray(scn.ctrl.eta2, float), np.asarray(scn.q0, float)[:, 2]
    miss = np.abs(eta2 - 0.72) - 0.1 - 0.3 * (q - 0.7)
    status = np.where(miss < 0, 0, np.where(miss < 0.05, 3, 1))
    t = np.where(status == 0, 40 + 80 * np.abs(eta2 - 0.72) + 20 * q, np.nan)
    return dict(status=status, t_converged=t, max_abs_tau=1 + eta2 * q)


def test_the_mean_objective_gives_todays_bits(monkeypatch):
    """``objective="mean"``, given or not, reproduces every method's result as the code before
    the objectives had it (numbers recorded from that code, on the stand-in rollout)."""
    monkeypatch.setattr(T, "rollout_batch", _fake_rollout)
    d = load_definition(dict(TINY, base=dict(TINY["base"], eta2=0.45)))
    today = {  # method: best validation objective, its z, the tuned eta2, the sum of the minibatch objectives
        "es": (0.7057196091893881, 0.5258192202498816, 0.628507, 35.50968683914859),
        "cma": (0.6847607098155019, 0.9368523822399468, 0.718463, 17.094868227111213),
        "random": (0.7000967065799192, 1.002147238235398, 0.731481, 14.623922501404497),
    }
    for kw in ({}, {"objective": "mean"}):
        res = T.tune(d, ["eta2"], methods=tuple(today), settings=SETTINGS, held_out_rows=32, progress=False, **kw)
        got = {
            tr.method: (tr.best_f, float(tr.best_z[0]), res["values"][tr.method]["eta2"], float(sum(tr.objective)))
            for tr in res["traces"]
        }
        assert got == today
        assert res["table"]["t_conv_median"].tolist()[1:] == [62.88831040586338, 55.691830405863385, 56.48735040586338]


def test_worst_level_is_what_a_check_scores(monkeypatch):
    """``worst:dist``: a validation check scores the largest per-level mean of the rows' scores."""
    monkeypatch.setattr(T, "rollout_batch", _fake_rollout)
    grid = dict(TINY, axes=dict(TINY["axes"], dist={"values": [0.0, 1e-5]}))
    d = load_definition(grid)
    s = T.Settings(iters=1, train_rows=16, rows=4, pairs=2, check_every=1, check_rows=16)
    res = T.tune(d, ["eta2"], settings=s, held_out_rows=16, progress=False, objective="worst:dist")
    valid, tr = res["pools"]["valid"], res["traces"][0]
    met = _fake_rollout(res["evaluator"].scenario(valid, np.arange(16)), 0)  # the start's parameters
    scores = T.row_scores(met, T.Objective(d.run.t_final, tr.tau_max))
    per_level = [scores[valid.rows["dist"] == v].mean() for v in (0.0, 1e-5)]
    assert tr.checks[0][1] == max(per_level) != np.mean(scores)
    assert res["bias"]["objective"].tolist() == ["worst:dist"]


WIDE = dict(  # two random axes, one with a bounded range, and a grid axis
    TINY,
    axes=dict(TINY["axes"], model_error={"uniform": [-0.1, 0.1]}, dist={"values": [0.0, 1e-5]}),
)


@pytest.mark.parametrize(
    "args, msg",
    [
        (
            ["--widen", "model_error=-1:0.2"],
            "'--widen' model_error=-1:0.2: outside the values model_error accepts (> -1)",
        ),
        (["--shift", "model_error=-1.5:0"], "'--shift' model_error=-1.5:0: outside the values model_error accepts"),
        (["--shift", "dist=0:1"], "'--shift' dist: not a random axis of"),
        (["--widen", "dist=0:1"], "'--widen' dist: not a random axis of"),
        (["--objective", "worst:model_error"], "'model_error' is not a grid axis of"),
        (["--train-file", "{tiny}", "--objective", "worst:dist"], "'dist' is not a grid axis of"),
        (["--train-file", "{slow}"], "'--train-file' * runs dt = 0.01 s, t_final = 100 s"),
        (["--shift-file", "{slow}"], "'--shift-file' * runs dt = 0.01 s, t_final = 100 s"),
        (["--train-file", "{axis}"], "sweeps it as an axis (eta2)"),
        (["--shift-file", "{four}"], "'--shift-file' * has 4 joints, * 3; use one link count"),
    ],
)
def test_cli_refuses_bad_objectives_and_rows(args, msg, tiny_file, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(T, "rollout_batch", lambda *a, **k: pytest.fail("rolled out before refusing"))
    files = dict(
        wide=WIDE,
        slow=dict(WIDE, run=dict(TINY["run"], dt=0.01)),
        axis=dict(WIDE, axes=dict(WIDE["axes"], eta2={"values": [0.6, 0.7]})),
        four=dict(WIDE, preset="AAAP1"),
    )
    for name, spec in files.items():
        (tmp_path / f"{name}.toml").write_text(_toml(spec))
    args = [a.format(tiny=tiny_file, **{n: tmp_path / f"{n}.toml" for n in files}) for a in args]
    assert main(["tune", str(tmp_path / "wide.toml"), "--tune", "eta2", *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pmlum: error: ") and all(m in err for m in msg.split(" * ")) and err.count("\n") == 1, err


def test_widen_changes_only_the_training_rows():
    """--widen draws the training rows' axis from the wider range (the other axes' draws kept);
    validation, held-out and shifted rows are the file's; the bias estimate's fresh rows come
    from the widened distribution."""
    d = load_definition(WIDE)
    s = T.Settings(train_rows=64, rows=4, pairs=2, check_rows=16)
    pools = [
        T.draw_pools(d, *T.conditions(d, ["eta2"], widen=w)[1:], s, 32) for w in ({}, {"model_error": (-0.4, 0.4)})
    ]
    (base, wide) = pools
    for name in ("valid", "held", "shifted"):
        pd.testing.assert_frame_equal(base[name].rows, wide[name].rows)
    assert base["fresh"] is base["held"] and wide["fresh"] is not wide["held"]
    for p in (wide["train"], wide["fresh"]):
        e = p.rows["model_error"]
        assert e.between(-0.4, 0.4).all() and (e.abs() > 0.1).mean() > 0.5, e.describe()
    pd.testing.assert_frame_equal(
        base["train"].rows.drop(columns="model_error"), wide["train"].rows.drop(columns="model_error")
    )
    assert base["train"].rows["model_error"].abs().max() < 0.1
    assert "--widen model_error uniform in [-0.4, 0.4)" in wide["train"].definition.source


def test_the_default_shift_doubles_each_random_axis_within_its_accepted_values():
    spec = dict(
        TINY,
        axes={
            "q0_3": {"uniform": [0.7, 0.9]},
            "eta1": {"uniform": [0.5, 0.9]},  # in [0, 1): clipped below 1
            "model_error": {"uniform": [-0.6, 0.6]},  # > -1: clipped above -1
            "qd0_3": {"normal": {"mean": 0.0, "std": 0.02, "low": -0.05, "high": 0.05}},
            "model_error_m": {"normal": {"mean": 0.0, "std": 0.1}},  # unbounded: bounded at > -1
            "dist": {"values": [0.0, 1e-5]},  # a grid axis: kept
        },
    )
    d = load_definition(spec)
    got = T.default_shift(d)
    assert got == {
        "q0_3": dict(kind="uniform", low=0.6, high=1.0),
        "eta1": dict(kind="uniform", low=0.3, high=np.nextafter(1.0, 0)),
        "model_error": dict(kind="uniform", low=np.nextafter(-1.0, 0), high=1.2),
        "qd0_3": dict(kind="normal", mean=0.0, std=0.04, low=-0.1, high=0.1),
        "model_error_m": dict(kind="normal", mean=0.0, std=0.2, low=np.nextafter(-1.0, 0), high=np.inf),
    }, got
    _, _, shifted = T.conditions(d, ["eta2"])
    assert shifted.axes["dist"] == d.axes["dist"] and shifted.axes["eta1"].high < 1
    assert "shifted (twice each random axis's half-width): q0_3 uniform in [0.6, 1)" in shifted.source
    rows = T.Pool.draw(shifted, 256, 4).rows
    assert rows["q0_3"].between(0.6, 1.0).all() and (~rows["q0_3"].between(0.7, 0.9)).mean() > 0.3
    assert rows["eta1"].lt(1).all() and rows["model_error"].gt(-1).all() and rows["model_error_m"].gt(-1).all()


def test_the_run_folder_holds_the_ood_table_and_the_bias(tiny_file, tmp_path, capsys):
    """A CVaR run: ood.csv and ood.md hold the held-out and shifted rows side by side for the
    defaults and the result, bias.csv the bias estimate; the command prints them."""
    args = ["tune", str(tiny_file), "--tune", "eta2", "--iters", "2", "--train-rows", "16", "--rows", "4"]
    args += ["--pairs", "2", "--check-every", "2", "--check-rows", "16", "--held-out-rows", "16"]
    args += ["--objective", "cvar:0.5", "--shift", "q0_3=0.6:1.0", "--out", str(tmp_path / "o"), "--no-progress"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    out = tmp_path / "o"
    ood, bias = pd.read_csv(out / "ood.csv"), pd.read_csv(out / "bias.csv")
    assert ood["setting"].tolist() == ["defaults", "es"] and (ood[["held_n", "shifted_n"]] == 16).all().all()
    for col in ("held_success", "shifted_success", "held_objective", "shifted_objective", "shifted_mcnemar_p"):
        assert col in ood
    assert bias[["method", "objective", "train_rows", "fresh_rows"]].values.tolist() == [["es", "cvar:0.5", 16, 16]]
    np.testing.assert_allclose(bias["bias"], bias["fresh_objective"] - bias["train_objective"])
    assert bias["bias_ci_lo"][0] <= bias["bias"][0] <= bias["bias_ci_hi"][0]
    md = (out / "ood.md").read_text()
    assert "--shift q0_3 uniform in [0.6, 1)" in md and "Simulation optimization bias" in md and md.strip() in printed
    assert 'objective = "cvar:0.5"' in (out / "tuned.toml").read_text()
    assert json.loads((out / "run.json").read_text())["objective"] == "cvar:0.5"


def test_the_tuning_page_explains_objectives_shift_and_bias_as_its_script_writes_it():
    """docs/tuning.md holds the section analysis/tuning.py writes (it was added there without a
    re-run of the study); --help names the flags."""
    from pathlib import Path

    from analysis.tuning import RISK_SECTION
    from pmlum_jax.cli import build_parser

    page = (Path(__file__).resolve().parent.parent / "docs" / "tuning.md").read_text()
    assert "\n".join(RISK_SECTION) in page
    (sub,) = [a for a in build_parser()._actions if a.dest == "command"]
    text = sub.choices["tune"].format_help()
    for flag in ("--objective", "cvar:ALPHA", "worst:AXIS", "--widen", "--train-file", "--shift", "--shift-file"):
        assert flag in text, flag
