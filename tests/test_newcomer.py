"""What a new user trips over (issue 9): outputs that do not lie or get lost, clean errors and
interrupts, one line each. Every case asserts the exit code and the first line of stderr."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pmlum_jax.cli import main
from pmlum_jax.params import CONTROL

FAST = ["--preset", "AAP1", "--case", "A", "--dt", "0.01", "--t-final", "2"]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")


def first_err(capsys):
    err = capsys.readouterr().err
    return err.splitlines()[0] if err else ""


def _no_nan(s):
    raise ValueError(f"not valid JSON: {s}")


# ----------------------------------------------------------------------------- outputs


def test_summary_json_is_valid_and_records_the_resolved_settings(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", *FAST, "--out", str(out)]) == 0
    text = (out / "summary.json").read_text()
    summary = json.loads(text, parse_constant=_no_nan)  # NaN / Infinity are not JSON
    assert summary["t_converged"] is None  # 2 s: not converged, NaN -> null
    s = summary["settings"]
    for key in ("preset", "case", "q0", "qd0", "q_d", "target", "dist", "dt", "t_final", "pmlum_jax_version"):
        assert key in s, key
    assert {p.name for p in CONTROL} <= set(s)  # every controller parameter
    assert s["q0"] == [0.7, 0.6, 0.8] and s["P"] == [1.01, 1.01] and s["t_final"] == 2.0
    assert s["A_max"] is None and s["link_m_feedback"] is False  # inf -> null; switches as booleans
    import pmlum_jax

    assert summary["pmlum_jax_version"] == pmlum_jax.__version__


def test_simulate_refuses_a_non_empty_out_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "old"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    assert main(["simulate", *FAST, "--out", str(out)]) == 2
    line = first_err(capsys)
    assert line.startswith("pmlum: error: '--out'") and "not empty" in line and "--overwrite" in line
    assert (out / "summary.json").read_text() == "{}"  # nothing was touched
    assert main(["simulate", *FAST, "--out", str(out), "--overwrite"]) == 0
    assert json.loads((out / "summary.json").read_text())["preset"] == "AAP1"


def test_simulate_unwritable_out_fails_before_computing(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    t0 = time.perf_counter()
    assert main(["simulate", *FAST, "--out", str(blocker / "x")]) == 2
    line = first_err(capsys)
    assert line.startswith("pmlum: error: '--out'") and "cannot create or write" in line
    if Path("/proc").is_dir() and sys.platform.startswith("linux"):
        assert main(["simulate", *FAST, "--out", "/proc/x"]) == 2
        assert first_err(capsys).startswith("pmlum: error: '--out' /proc/x")
    assert time.perf_counter() - t0 < 30  # no simulation ran


def test_simulate_horizon_not_whole_steps_is_refused(tmp_path, capsys):
    assert main(["simulate", "--dt", "0.003", "--t-final", "1", "--out", str(tmp_path / "h")]) == 2
    line = first_err(capsys)
    assert line == (
        "pmlum: error: '--t-final' = 1 s is not a whole number of steps of dt = 0.003 s; use 0.999 or 1.002"
    )
    assert not (tmp_path / "h").exists()  # refused before anything was created


# ----------------------------------------------------------------------------- sweep: Ctrl-C, files


def _sweep_file(tmp_path, n_rows=64, extra="", t_final=30.0):
    path = tmp_path / "s.toml"
    path.write_text(f"""
name = "interrupt"
seed = 1
preset = "AAP1"
[base]
sb_margin = 0.3
link_m_feedback = true
[run]
dt = 0.02
t_final = {t_final}
chunk_size = 8
samples = {n_rows}
[axes.qd0_3]
uniform = [-0.05, 0.05]
{extra}""")
    return path


@pytest.mark.slow  # a subprocess and its compile (17-40 s); test_cli checks the interrupt in-process
def test_sweep_ctrl_c_stops_cleanly_and_resumes(tmp_path):
    from pmlum_jax.sweep import load_results, run_sweep

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # e.g. run as a background job
        pytest.skip("SIGINT is ignored in this process, so the child it starts ignores it too")

    path = _sweep_file(tmp_path, t_final=1000.0)  # chunks long enough for the signal to land mid-sweep
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pmlum_jax", "sweep", str(path), "--out", str(out), "--no-progress"],
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "chunks").glob("chunk_*.parquet")):
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    done = len(list((out / "chunks").glob("chunk_*.parquet")))
    assert proc.returncode == 130, f"exit {proc.returncode}, {done} of 8 chunks written; stderr: {err}"
    lines = err.splitlines()
    assert len(lines) == 1, err  # no traceback
    manifest = json.loads((out / "manifest.json").read_text())
    n_done = manifest["rows_done"]
    assert manifest["status"] == "interrupted" and 8 <= n_done < 64
    assert lines[0] == f"pmlum: interrupted: {n_done} of 64 rows done; re-run the same command to resume"
    assert n_done == 8 * len(list((out / "chunks").glob("chunk_*.parquet")))
    assert not list((out / "chunks").glob(".*.tmp"))  # the chunk in flight left nothing behind
    df = run_sweep(str(path), out, progress=False)  # the same command resumes
    assert len(df) == 64 and load_results(out)[1]["status"] == "complete"


def test_sweep_t_final_message_names_the_key_once(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('preset = "AAP1"\n[run]\ndt = 0.003\nt_final = 1.0\n')
    assert main(["sweep", str(path), "--dry-run"]) == 2
    line = first_err(capsys)
    assert line.startswith(f"pmlum: error: {path}: 'run.t_final' = 1 s is not a whole number of steps")
    assert line.replace(str(path), "").count("t_final") == 1


def test_sweep_params_key_that_is_an_axis_warns(tmp_path, capsys):
    path = _sweep_file(tmp_path, n_rows=2, extra="[axes.P]\nvalues = [1.0, 2.0]\n")
    params = tmp_path / "tuned.toml"
    params.write_text("[base]\nP = 3.5\nD = 2.5\n")
    assert main(["sweep", str(path), "--params", str(params), "--dry-run"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err == [f"pmlum: warning: --params: 'P' is an axis of {path}, the file's value is not used"]


@pytest.mark.slow  # ~20 s / ~7 s: the default run stays under ~3.5 min on 2 cores
def test_broken_pipe_exits_quietly(tmp_path):
    path = _sweep_file(tmp_path, n_rows=2)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pmlum_jax", "sweep", str(path), "--dry-run"],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # the reader has gone, as with `| head`
    err = proc.stderr.read().decode()
    proc.stderr.close()
    proc.wait(timeout=120)
    assert proc.returncode == 141 and err == ""


# ----------------------------------------------------------------------------- report


def _fake_results(folder: Path, rows_done: int, rows: int, status: str):
    (folder / "chunks").mkdir(parents=True)
    k = np.arange(rows_done)
    df = pd.DataFrame(
        {
            "row": k,
            "seed": 0,
            "P": np.where(k % 2, 1.0, 2.0),
            "status": np.where(k % 5 == 0, "converged", "timeout"),
            "t_converged": np.where(k % 5 == 0, 50.0, np.nan),
            "final_endpoint_error": 1e-3,
        }
    )
    df.to_parquet(folder / "chunks" / "chunk_000000.parquet", index=False)
    (folder / "manifest.json").write_text(json.dumps({"rows": rows, "status": status, "axes": ["P"]}))


def test_report_of_an_incomplete_sweep_says_so(tmp_path, capsys):
    _fake_results(tmp_path / "sw", 40, 100, "interrupted")
    assert main(["report", str(tmp_path / "sw")]) == 0
    captured = capsys.readouterr()
    line = captured.err.splitlines()[0]
    assert line.startswith("pmlum: warning: incomplete: 40 of 100 rows (sweep status 'interrupted')")
    assert "incomplete: 40 of 100 rows" in captured.out
    md = (tmp_path / "sw" / "report" / "report.md").read_text().splitlines()
    assert md[0] == "# Monte Carlo robustness report" and "incomplete: 40 of 100 rows" in md[2]


def test_report_of_a_complete_sweep_does_not_warn(tmp_path, capsys):
    _fake_results(tmp_path / "sw", 10, 10, "complete")
    assert main(["report", str(tmp_path / "sw")]) == 0
    assert capsys.readouterr().err == ""
    assert "incomplete" not in (tmp_path / "sw" / "report" / "report.md").read_text()


def test_report_of_a_file_says_it_is_a_file(tmp_path, capsys):
    f = tmp_path / "some.toml"
    f.write_text("")
    assert main(["report", str(f)]) == 2
    line = first_err(capsys)
    assert line.startswith(f"pmlum: error: '{f}' is a file, not a sweep result folder")


# ----------------------------------------------------------------------------- roa


def test_roa_grid_missing_s_b_warns_and_writes_no_bare_nan(tmp_path, capsys):
    out = tmp_path / "roa"
    assert main(["roa", "--nq", "11", "--nv", "5", "--no-progress", "--out", str(out)]) == 0
    line = first_err(capsys)
    assert line.startswith("pmlum: warning: no cell of the --nq 11 x --nv 5 grid lies in S_b")
    assert "finer" in line
    md = (out / "summary.md").read_text()
    assert "Warning: no cell" in md and " nan " not in md and "n/a" in md


def test_roa_out_resumes_the_same_command_and_refuses_another(tmp_path, capsys):
    out = tmp_path / "roa"
    base = ["roa", "--nq", "11", "--nv", "5", "--no-progress", "--out", str(out)]
    assert main(base) == 0
    assert main(base) == 0  # the identical command on the same folder: accepted (resumes)
    (out / "one_cycle.csv").write_text("stale")  # a file of an earlier --one-cycle run
    capsys.readouterr()
    assert main([*base, "--n-cycles-max", "20"]) == 2
    line = first_err(capsys)
    assert (
        line.startswith(
            f"pmlum: error: '--out' {out} holds the results of a roa run with other arguments (n_cycles_max)"
        )
        and "--overwrite" in line
    )
    assert main([*base, "--n-cycles-max", "20", "--overwrite"]) == 0
    assert not (out / "one_cycle.csv").exists()  # no stale map beside the new ones
    assert json.loads((out / "roa_args.json").read_text())["n_cycles_max"] == 20
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["roa", "--nq", "11", "--nv", "5", "--out", str(other)]) == 2
    assert "holds other files (notes.txt" in first_err(capsys)
    assert (other / "notes.txt").read_text() == "mine"


# ----------------------------------------------------------------------------- figures


def test_success_by_axis_scales_to_the_data_and_labels_units():
    from pmlum_jax.report import axis_unit, plot_success_by_axis

    rng = np.random.default_rng(0)
    n = 400
    df = pd.DataFrame(
        {
            "q0_3": rng.uniform(-1, 1, n),
            "dist": np.repeat([0.0, 0.002], n // 2),
            "status": np.where(rng.uniform(size=n) < 0.03, "converged", "timeout"),
            "t_converged": 1.0,
            "final_endpoint_error": 1e-3,
        }
    )
    fig = plot_success_by_axis(df, ["q0_3", "dist"], bins=4)
    a = fig.axes[0]
    lo, hi = a.get_ylim()
    assert hi < 0.3 and lo >= -0.02  # 3 % success: not a 0-1 axis
    assert a.get_xlabel() == "q0_3 [rad]" and fig.axes[1].get_xlabel() == "dist [N m]"
    assert axis_unit("qd0_2") == "rad/s" and axis_unit("eta1") == "1" and axis_unit("P_1") == "1/s^2"
    assert axis_unit("model_error_m") == "1, relative"


def test_roa_status_map_colours_converged_cells_as_converged():
    from pmlum_jax import roa

    q, v = np.meshgrid(np.linspace(-1, 1, 4), np.linspace(-1, 1, 3), indexing="ij")
    n = q.size
    status = np.array(["steering_failed", "converged", "timeout", "diverged", "not_switched", "steering_failed"] * 2)
    converged = np.array([True, True, False, False, False, False] * 2)
    df = pd.DataFrame(
        {
            "q0_2": q.ravel(),
            "q0_3": v.ravel(),
            "eta1": 0.5,
            "eta2": 0.5,
            "status": status,
            "admissible": status != "not_switched",
            "converged": converged,
            "held": status == "converged",
            "resolved": True,
            "n_cycles": 3.0,
            "outcome": np.where(converged, "converged", np.where(status == "timeout", "still_steering", "failed")),
            "q2d": -1.8,
            "preset": "X",
            "dt": 0.01,
            "t_final": 10.0,
            "n_cycles_max": 30,
        }
    )
    df.loc[status == "not_switched", "outcome"] = "not_admissible"
    assert len(df) == n
    cat = roa.outcome_category(df)
    # converged = the criterion's column (status converged within the cycle budget), nothing else
    assert cat.iloc[0] == "converged" and cat.iloc[1] == "converged"
    assert cat.iloc[2] == "still steering at the horizon" and cat.iloc[3] == "diverged"
    assert cat.iloc[4] is None and cat.iloc[5] == "failed"
    fig = roa.plot_roa(df, value="status")
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "converged (4)" in labels and "failed (2)" in labels
    colours = set(roa.OUTCOME_COLORS.values())
    assert len(colours) == len(roa.OUTCOME_COLORS)  # one colour per category
    assert roa.FAILED.lower() not in ("#440154", "#7a0010", "#000000")  # not viridis' dark end
