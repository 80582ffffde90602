"""What a new user trips over (issue 27, section 3): each case as the user met it, with the
exit code and the one line it must now give, or the values it must now draw."""

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import kstest, truncnorm

from pmlum_jax.cli import main
from pmlum_jax.sweep.definition import PARAM_KEYS

ROOT = Path(__file__).resolve().parent.parent


def first_err(capsys):
    err = capsys.readouterr().err
    return err.splitlines()[0] if err else ""


def sweep_file(tmp_path, body="", run="dt = 0.01\nt_final = 0.5\nsamples = 4\n", name="s"):
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\npreset = "AAP1"\ncase = "A"\n[run]\n{run}{body}')
    return path


# ----------------------------------------------------------------------------- normal axes


@pytest.mark.parametrize(
    "mean, std, low, high",
    [
        (5.0, 0.01, 0.0, 1.0),  # all the mass at high, 400 std from the mean: drew low
        (-3.0, 0.2, 0.0, 1.0),  # all the mass at low, 15 std from the mean: drew high
        (1.5, 0.2, 0.0, 1.0),  # one side, 2.5 std
        (0.0, 0.02, -0.05, 0.05),  # the shipped Monte Carlo files' model error: the mean inside
        (0.7, 0.1, 0.75, np.inf),  # one bound
    ],
)
def test_a_normal_axis_draws_its_truncated_normal_in_either_tail(mean, std, low, high):
    from pmlum_jax.sweep import load_definition

    spec = {"mean": mean, "std": std, "low": low} | ({"high": high} if np.isfinite(high) else {})
    d = load_definition(
        {"preset": "AAP1", "run": {"dt": 0.01, "t_final": 1.0, "samples": 2000}, "axes": {"q0_3": {"normal": spec}}}
    )
    x = d.rows["q0_3"].to_numpy()
    ref = truncnorm((low - mean) / std, (high - mean) / std, loc=mean, scale=std)
    assert ((x >= low) & (x <= high)).all()
    assert kstest(x, ref.cdf).pvalue > 1e-3
    np.testing.assert_allclose(np.quantile(x, [0.1, 0.5, 0.9]), ref.ppf([0.1, 0.5, 0.9]), atol=3 * ref.std() / 10)


def test_the_mean_inside_its_bounds_draws_the_same_bits_as_before():
    """The shipped Monte Carlo files' rows (a normal axis around its mean) are unchanged."""
    import jax

    from pmlum_jax.draws import row_draws

    key = jax.random.PRNGKey(0)
    x = row_draws(key, np.arange(64), [("normal", -0.05, 0.05, 0.0, 0.02)])[:, 0]
    keys = jax.vmap(lambda r: jax.random.fold_in(jax.random.fold_in(key, r), 0))(np.arange(64))
    old = 0.02 * np.asarray(jax.vmap(lambda k: jax.random.truncated_normal(k, -2.5, 2.5))(keys))
    np.testing.assert_array_equal(x, old)


def test_a_normal_axis_with_no_mass_in_its_bounds_is_refused(tmp_path, capsys):
    f = sweep_file(tmp_path, "[axes.q0_3]\nnormal = { mean = 5.0, std = 1e-9, low = 0, high = 1 }\n")
    assert main(["sweep", str(f), "--dry-run"]) == 2
    line = first_err(capsys)
    assert line.startswith("pmlum: error: ") and "'axes.q0_3.normal'" in line and "std from the mean" in line


# ----------------------------------------------------------------------------- a flag and --params


def _file_and_flag(key):
    """A value of ``key`` for a --params file, and a flag setting it to another value: (file
    value, argv, the resolved value the flag gives)."""
    from pmlum_jax.params import BY_NAME

    if key == "profile":
        return "robust", ["--profile", "paper"], "paper"
    p = BY_NAME[key]
    if p.kind == "switch":
        return True, [f"--no-{p.flag[2:]}"], False
    if p.kind == "gains":
        return 2.0, [p.flag, "3"], [3.0, 3.0]
    low, high = (0.3, 0.6) if p.hi is not None else (0.02, 0.03)
    low, high = (low + (p.lo or 0), high + (p.lo or 0)) if p.lo and not p.lo_open else (low, high)
    return low, [p.flag, str(high)], high


def _toml(v):
    return f'"{v}"' if isinstance(v, str) else str(v).lower()


@pytest.mark.parametrize("key", PARAM_KEYS)
def test_a_flag_wins_over_the_params_file_for_every_key_it_can_hold(key, tmp_path):
    from pmlum_jax.cli import build_parser
    from pmlum_jax.cli.simulate import _resolved_settings, case_from_args

    file_value, argv, want = _file_and_flag(key)
    params = tmp_path / "p.toml"
    params.write_text(f"[base]\n{key} = {_toml(file_value)}\n")
    a = build_parser().parse_args(["simulate", "--params", str(params), *argv])
    scn, meta = case_from_args(a)
    got = _resolved_settings(a, scn, meta, 1)[key]
    assert np.asarray(got).tolist() == want


def test_the_tuned_file_with_a_profile_flag_builds_its_case():
    """The issue's command: a TypeError (make_scenario got 'profile' twice)."""
    from pmlum_jax.cli import build_parser
    from pmlum_jax.cli.simulate import case_from_args

    argv = ["simulate", "--preset", "AAP1", "--case", "A", "--profile", "robust"]
    from pmlum_jax.sweep import read_params

    path = ROOT / "docs/tuning/paper_AAP1.toml"
    a = build_parser().parse_args([*argv, "--params", str(path)])
    scn, meta = case_from_args(a)
    eta1 = read_params(path)["eta1"]
    assert meta["profile"] == "robust" and float(scn.ctrl.eta1) == eta1 != 0.7  # the file's value


# ----------------------------------------------------------------------------- roa's eta


@pytest.mark.parametrize(
    "argv, eta", [(["--profile", "robust"], 0.7), (["--profile", "robust", "--eta", "0.6", "0.6"], 0.6)]
)
def test_roa_takes_eta_from_the_profile_unless_given(argv, eta, tmp_path, capsys):
    import pandas as pd

    small = ["--nq", "5", "--nv", "3", "--t-final", "5", "--dt", "0.01", "--no-progress"]
    assert main(["roa", *argv, *small, "--out", str(tmp_path / "roa")]) == 0
    df = pd.read_csv(tmp_path / "roa" / "roa.csv")
    assert set(df["eta1"]) == {eta} and set(df["eta2"]) == {eta}


@pytest.mark.slow  # rollouts and compiles of their own (~6-10 s)
def test_a_row_that_blows_up_in_stage_1_ends_diverged():
    """The row as met: its plant 4.5 % lighter than the model, the loop pumps the PL up to
    276 rad/s and sends the links round (71 kN m), never reaching |qd| = 1e3 at this dt: it
    ended not_switched. Diverged once an active joint's reach under eq. 16 has grown by a
    turn (at 49 s, 7.0 kN m); the plant 4.5 % heavier stays not_switched, its PL spinning at
    1.2 rad/s (18 turns)."""
    from pmlum_jax.sweep import run_sweep

    d = {
        "name": "blowup",
        "preset": "AAAP1",
        "case": "A",
        "base": {"eta1": 0.7, "eta2": 0.7},
        "run": {"dt": 0.01, "t_final": 150.0},
        "axes": {"model_error": {"values": [-0.045, 0.045]}},
    }
    df = run_sweep(d, progress=False)
    assert df["status"].tolist() == ["diverged", "not_switched"]
    assert np.isnan(df["t_switch"]).all() and df["max_abs_tau"][0] < 1e4 and df["max_abs_tau"][1] < 2.0


# ----------------------------------------------------------------------------- report folders


@pytest.mark.slow  # rollouts and compiles of their own (~6-10 s)
def test_a_report_holds_only_its_own_files_after_the_sweep_changed(tmp_path, monkeypatch):
    """As after ``sweep --overwrite`` with other axes: the old axes' tables go, a user's file stays."""
    from pmlum_jax import report as R
    from pmlum_jax.report import robustness_report
    from pmlum_jax.sweep import run_sweep

    for name in ("plot_success_by_axis", "plot_ecdfs", "plot_status"):  # the files matter here, not the figures
        monkeypatch.setattr(R, name, lambda *a, **k: R.plt.figure(figsize=(1, 1)))

    axes = {"q0_3": {"uniform": [0.5, 1.1]}, "dist": {"values": [0.0, 1e-4]}}
    df = run_sweep({"preset": "AAP1", "run": {"dt": 0.01, "t_final": 0.5, "samples": 2}, "axes": axes}, progress=False)
    report = tmp_path / "report"
    robustness_report(df, ["q0_3", "dist"], report)
    (report / "notes.txt").write_text("mine")
    paths = robustness_report(df, ["dist"], report)
    assert sorted(p.name for p in report.iterdir()) == sorted([*paths, "notes.txt"])
    assert "success_by_q0_3.csv" not in paths and "success_by_dist.csv" in paths


# ----------------------------------------------------------------------------- misleading messages


def test_the_sweep_summary_prints_counts_as_integers():
    import pandas as pd

    from pmlum_jax.cli.sweep import summary_markdown

    n = 20_000
    status = np.where(np.arange(n) < 11_730, "not_switched", "converged")
    ones = np.ones(n)
    df = pd.DataFrame(dict(status=status, t_converged=50 * ones, t1=ones, final_endpoint_error=ones, max_abs_tau=ones))
    text = summary_markdown(df)
    for quantity, value in (("rows", "20000"), ("status not_switched", "11730"), ("success rate", "0.4135")):
        assert re.search(rf"^\| {quantity} +\| +{value} \|$", text, re.M), text


@pytest.fixture
def swept(tmp_path):
    """A finished 4-row sweep in tmp_path/out (2 chunks): (definition file, folder)."""
    f = sweep_file(
        tmp_path, "[axes.q0_3]\nuniform = [0.5, 1.1]\n", run="dt = 0.01\nt_final = 0.5\nsamples = 4\nchunk_size = 2\n"
    )
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--out", str(out), "--no-progress"]) == 0
    return f, out


def test_a_corrupt_manifest_is_named_as_invalid_json(swept, capsys):
    f, out = swept
    (out / "manifest.json").write_text('{"hash": "abc", ')
    capsys.readouterr()
    assert main(["sweep", str(f), "--out", str(out), "--no-progress"]) == 2
    line = first_err(capsys)
    assert line.startswith(f"pmlum: error: {out / 'manifest.json'} is not valid JSON") and "--overwrite" in line
    assert main(["sweep", str(f), "--out", str(out), "--no-progress", "--overwrite"]) == 0


def test_report_says_a_killed_sweep_was_interrupted(swept, capsys):
    import json
    import subprocess
    import sys

    from pmlum_jax.sweep import load_results
    from pmlum_jax.sweep.run import LOCK_NAME

    _, out = swept
    m = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps(dict(m, status="running")))  # as SIGKILL leaves it
    (out / "chunks" / "chunk_000001.parquet").unlink()
    capsys.readouterr()
    assert main(["report", str(out)]) == 0
    assert first_err(capsys) == (
        "pmlum: warning: incomplete: 2 of 4 rows (sweep status 'interrupted'); the report covers the finished "
        "rows only (re-run the sweep command to finish it)"
    )
    holder = subprocess.Popen(  # a sweep that runs holds the folder's lock
        [
            sys.executable,
            "-c",
            "import sys, time, filelock; lock = filelock.FileLock(sys.argv[1]); lock.acquire(); "
            "print('held', flush=True); time.sleep(60)",
            str(out / LOCK_NAME),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        assert load_results(out)[1]["status"] == "running"
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()


@pytest.mark.parametrize("command", ["sweep", "tune", "simulate"])
def test_a_file_that_is_not_utf8_is_named(command, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "x"\xff\n[base]\n')
    argv = {"sweep": ["sweep", str(bad), "--dry-run"], "tune": ["tune", str(bad), "--tune", "eta1"]}
    assert main(argv.get(command, ["simulate", "--params", str(bad)])) == 2
    assert first_err(capsys) == f"pmlum: error: {bad}: not UTF-8 text (byte 0xff at offset 10)"


def test_report_to_an_unwritable_out_is_one_line(swept, capsys):
    _, out = swept
    capsys.readouterr()
    assert main(["report", str(out), "--out", "/proc/x"]) == 2
    assert first_err(capsys).startswith("pmlum: error: '--out' /proc/x: cannot create or write this folder")


# ----------------------------------------------------------------------------- tune

TINY_TUNE = """name = "tiny"
preset = "AAP1"
[base]
profile = "robust"
tol_q = 0.005
tol_v = 0.005
eta2 = 0.45
[run]
dt = 0.05
t_final = 100.0
samples = 16
[axes.q0_3]
uniform = [0.7, 0.9]
"""  # the shape of tests/test_tuning.py (batch 16, 2000 steps): one compile for both files


@pytest.mark.slow  # rollouts and compiles of their own (~6-10 s)
def test_tune_all_writes_the_best_methods_result_and_says_which(tmp_path, capsys):
    import pandas as pd

    from pmlum_jax.sweep import read_toml

    (tmp_path / "t.toml").write_text(TINY_TUNE)
    budget = ["--iters", "1", "--train-rows", "16", "--rows", "4", "--pairs", "2", "--check-every", "1"]
    budget += ["--check-rows", "16", "--held-out-rows", "16", "--no-progress"]
    out = tmp_path / "o"
    assert (
        main(["tune", str(tmp_path / "t.toml"), "--tune", "eta2", "--method", "all", *budget, "--out", str(out)]) == 0
    )
    checks = pd.read_csv(out / "checks.csv")
    best = checks.groupby("method", sort=False)["validation"].min().idxmin()
    assert best != "es"  # this start: CMA-ES's first step is the better one (ES was written regardless)
    tuned = read_toml(out / "tuned.toml")
    assert tuned["tuning"]["method"] == best and tuned["base"] == read_toml(out / f"tuned_{best}.toml")["base"]
    assert f"tuned.toml holds {best}'s result" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, msg",
    [
        (
            ["--train-rows", "4", "--rows", "8"],
            "'--rows' (training rows per iteration, 8) must be at most '--train-rows'",
        ),
        (["--range", "e1=0:0.01"], "'--range' e1=0:0.01 is outside the declared range: e1 > 0"),
        (["--range", "eta1=0.3:1"], "'--range' eta1=0.3:1 is outside the declared range: eta1 in [0, 1)"),
    ],
)
def test_tune_refuses_rows_beyond_the_training_rows_and_ranges_beyond_the_declared(
    args, msg, tmp_path, capsys, monkeypatch
):
    from pmlum_jax import tuning

    monkeypatch.setattr(tuning, "rollout_batch", lambda *a, **k: pytest.fail("rolled out before refusing"))
    (tmp_path / "t.toml").write_text(TINY_TUNE)
    assert main(["tune", str(tmp_path / "t.toml"), "--tune", "eta1", "e1", *args, "--out", str(tmp_path / "o")]) == 2
    line = first_err(capsys)
    assert line.startswith("pmlum: error: ") and msg in line


# ----------------------------------------------------------------------------- horizons


@pytest.mark.parametrize("dry", [["--dry-run"], []])
def test_a_sweep_of_too_many_steps_is_refused_in_one_line(dry, tmp_path, capsys, monkeypatch):
    from pmlum_jax.sweep import run

    monkeypatch.setattr(run, "rollout_batch", lambda *a, **k: pytest.fail("rolled out before refusing"))
    f = sweep_file(tmp_path, "[axes.q0_3]\nuniform = [0.5, 1.1]\n", run="dt = 0.01\nt_final = 1e12\nsamples = 4\n")
    assert main(["sweep", str(f), *dry, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert first_err(capsys) == (
        f"pmlum: error: {f}: 'run.t_final' = 1e+12 s at 'run.dt' = 0.01 s makes 1e+14 steps, more than the 1e+08 "
        "a run may take; use a shorter 'run.t_final' or a larger 'run.dt'"
    )


@pytest.mark.parametrize("argv", [["--t-final", "1e9"], ["--dt", "1e-9", "--t-final", "10"]])
def test_simulate_of_too_many_steps_is_refused_in_one_line(argv, tmp_path, capsys):
    """Both aborted with exit 134 (a C++ check failure in XLA)."""
    assert main(["simulate", *argv, "--out", str(tmp_path / "o")]) == 2
    line = first_err(capsys)
    assert line.startswith("pmlum: error: '--t-final' = ") and "more than the 1e+08 a run may take" in line
    assert not (tmp_path / "o").exists()


def test_simulate_refuses_a_trajectory_larger_than_the_memory(tmp_path, capsys, monkeypatch):
    from pmlum_jax.sweep import definition

    monkeypatch.setattr(definition, "available_memory", lambda: 10**5)
    assert main(["simulate", "--t-final", "2", "--dt", "0.01", "--out", str(tmp_path / "o")]) == 2
    assert first_err(capsys) == (
        "pmlum: error: '--t-final' / '--dt' make 200 steps; recording their trajectory takes about 0.000135 GB, "
        "more than the 0.0001 GB available on this machine; use a shorter --t-final or a larger --dt"
    )
