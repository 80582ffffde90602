"""The command line: a paper case end to end, the 12-case table, one-line errors."""

import json

import numpy as np
import pandas as pd
import pytest

from pmlum_jax.cli import main
from pmlum_jax.paper import paper_table

KEYS = ("t1", "t_switch", "n_cycles", "t_converged", "final_q_error", "final_endpoint_error", "max_abs_tau", "status")


def test_simulate_writes_summary_trajectory_and_figure(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(["simulate", "--preset", "aap1", "--case", "B", "--t-final", "20", "--dt", "0.01", "--out", str(out)]) == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert set(KEYS) <= set(summary) and summary["status"] == "not_switched"
    assert abs(summary["t1"] - 12.44) < 0.011  # the closed-form t1 of the paper's gains
    traj = pd.read_parquet(out / "trajectory.parquet")
    assert len(traj) == 2001 and {"t", "q3", "qd3", "tau1", "x", "y", "mode"} <= set(traj.columns)
    assert traj["qd3"].iloc[0] == 0.01  # case B's PL velocity
    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert "t1" in capsys.readouterr().out


def test_simulate_bad_input_is_one_line_exit_2(tmp_path, capsys):
    for argv, field in (
        [["--preset", "AAP9"], "AAP9"],
        [["--q0", "0.1 0.2"], "'q0'"],
        [["--eta", "0.5 1.2"], "'eta2'"],
        [["--target", "5 5"], "workspace"],
    ):
        assert main(["simulate", *argv, "--t-final", "1", "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert field in err and err.count("\n") == 1


@pytest.mark.slow
def test_paper_table_t1_is_the_closed_form_and_disturbance_blocks_the_switch():
    df = paper_table(t_final=20.0, dt=0.02)
    assert len(df) == 12 and set(df["preset"]) == {"AAP1", "AAP2", "AAAP1", "AAAP2"}
    free = df[df["case"] != "C"]
    np.testing.assert_allclose(free["t1"], free["t1_closed_form"], atol=0.021)
    # a constant 0.002 N m on every joint leaves a steady error above e1 = 1e-4: no S_a
    assert df.loc[df["case"] == "C", "t1"].isna().all()
    assert (df.loc[df["case"] == "C", "status"] == "not_switched").all()


def test_sigterm_stops_a_command_as_ctrl_c_does_with_exit_143(monkeypatch, capsys):
    import os
    import signal

    from pmlum_jax.cli import simulate

    def killed(a):
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not interrupt the command")

    monkeypatch.setattr(simulate, "cmd_simulate", killed)
    assert main(["simulate"]) == 143
    assert capsys.readouterr().err == "pmlum: terminated\n"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is the command's only


def test_sigterm_in_a_sweep_records_the_interruption(tmp_path, monkeypatch, capsys):
    import os
    import signal

    from pmlum_jax.sweep import run

    (tmp_path / "s.toml").write_text(
        'name = "t"\npreset = "AAP1"\n[run]\ndt = 0.01\nt_final = 0.5\nsamples = 4\nchunk_size = 2\n'
        "[axes.q0_3]\nuniform = [0.5, 1.1]\n"
    )
    write = run._write_atomic

    def write_then_terminate(*args, **kwargs):  # the first chunk is written, then SIGTERM arrives
        write(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(run, "_write_atomic", write_then_terminate)
    assert main(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--no-progress"]) == 143
    err = capsys.readouterr().err
    assert err.startswith("pmlum: terminated: 2 of 4 rows done") and err.count("\n") == 1
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["rows_done"] == 2
    monkeypatch.setattr(run, "_write_atomic", write)
    assert main(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    resumed, manifest = run.load_results(tmp_path / "out")  # the same command resumed: the same rows
    assert manifest["rows_skipped"] == 2
    pd.testing.assert_frame_equal(resumed, run.run_sweep(str(tmp_path / "s.toml"), progress=False))
