"""Robustness report: rates, Wilson intervals and counts against hand-built frames."""

import json
import sys
import types

import numpy as np
import pandas as pd
import pytest

from pmlum_jax import cli
from pmlum_jax.report import (
    plot_ecdfs,
    plot_status,
    plot_success_by_axis,
    robustness_report,
    status_counts,
    success_by_axis,
    wilson_interval,
)
from pmlum_jax.simulation import STATUSES

# dist = 0: 90 of 100 converge; dist = 0.002: 10 of 100. P takes 4 values independently of dist.
RATES = {0.0: 90, 0.002: 10}


def synthetic(n_per=100):
    rows = []
    for dist, k in RATES.items():
        for i in range(n_per):
            ok = i < k
            status = "converged" if ok else ("timeout", "diverged", "not_switched")[i % 3]
            rows.append(
                dict(
                    dist=dist,
                    P=[1.0, 2.0, 4.0, 8.0][i % 4],
                    status=status,
                    t1=5.0,
                    t_switch=10.0 if ok else np.nan,
                    t_converged=20.0 + i if ok else np.nan,
                    n_cycles=i % 5,
                    final_q_error_1=1e-4,
                    final_q_error_2=1e-4,
                    final_endpoint_error=10.0 ** -(1 + i % 5) if ok else 0.5,
                    max_abs_tau=1.0,
                )
            )
    df = pd.DataFrame(rows)
    df.insert(0, "row", np.arange(len(df)))
    return df


def closed_form(k, n, z=1.96):
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return c - h, c + h


def test_wilson_matches_closed_form_and_edges():
    for k, n in [(3, 10), (90, 100), (1, 7)]:
        assert wilson_interval(k, n) == pytest.approx(closed_form(k, n), abs=1e-12)
    # A known value (Newcombe 1998): 81 of 263 -> 0.2553 to 0.3662.
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(closed_form(0, 10)[1])
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0, abs=1e-12) and lo == pytest.approx(closed_form(10, 10)[0])
    lo, hi = wilson_interval(np.array([0, 5, 0]), np.array([0, 10, 4]))
    assert np.isnan(lo[0]) and np.isnan(hi[0])
    assert lo[1:] == pytest.approx([closed_form(5, 10)[0], 0.0], abs=1e-12)
    assert np.all(lo[1:] < hi[1:])


def test_success_by_axis_exact_values():
    t = success_by_axis(synthetic(), "dist")
    assert list(t.columns) == ["dist", "n", "successes", "rate", "lo", "hi"]
    assert t["dist"].tolist() == [0.0, 0.002]
    assert t["n"].tolist() == [100, 100]
    assert t["successes"].tolist() == [90, 10]
    assert t["rate"].tolist() == pytest.approx([0.9, 0.1])
    assert t["lo"].tolist() == pytest.approx([closed_form(90, 100)[0], closed_form(10, 100)[0]])
    # P = (1, 2, 4, 8)[i % 4]: i < 90 gives 23, 23, 22, 22 successes at dist 0 and i < 10
    # gives 3, 3, 2, 2 at dist 0.002; 25 rows per P value at each dist.
    tp = success_by_axis(synthetic(), "P")
    assert tp["n"].tolist() == [50, 50, 50, 50]
    assert tp["successes"].tolist() == [26, 26, 24, 24]


def test_success_by_axis_bins():
    x = np.linspace(0.0, 1.0, 101)  # 101 distinct values -> 10 bins of width 0.1
    df = pd.DataFrame({"eta1": x, "status": np.where(x < 0.5, "converged", "timeout")})
    t = success_by_axis(df, "eta1", bins=10)
    assert t["eta1"].to_numpy() == pytest.approx(np.arange(10) * 0.1 + 0.05)
    assert t["n"].sum() == 101 and t["n"].iloc[-1] == 11  # x = 1.0 falls in the last bin
    assert t["rate"].tolist()[:5] == pytest.approx([1.0] * 5)
    assert t["rate"].tolist()[5:] == pytest.approx([0.0] * 5)
    with pytest.raises(ValueError, match="axis 'nope'"):
        success_by_axis(df, "nope")


def test_status_counts_all_five():
    t = status_counts(synthetic())
    assert t["status"].tolist() == list(STATUSES)
    counts = dict(zip(t["status"], t["count"]))
    # failures cycle timeout, diverged, not_switched over i = 90..99 and 10..99
    fails = [("timeout", "diverged", "not_switched")[i % 3] for i in [*range(90, 100), *range(10, 100)]]
    assert counts == {
        "converged": 100,
        "steering_failed": 0,
        **{s: fails.count(s) for s in ("timeout", "diverged", "not_switched")},
    }
    assert t["fraction"].sum() == pytest.approx(1.0)
    e = status_counts(pd.DataFrame({"status": pd.Series(dtype=str)}))
    assert e["status"].tolist() == list(STATUSES) and e["count"].sum() == 0


def test_robustness_report_files(tmp_path):
    paths = robustness_report(synthetic(), ["dist", "P"], tmp_path / "rep")
    names = {
        "success_by_dist.csv",
        "success_by_P.csv",
        "status_counts.csv",
        "success_by_axis.png",
        "ecdfs.png",
        "status.png",
        "report.md",
    }
    assert set(paths) == names
    for name in names:
        assert paths[name].is_file() and paths[name].stat().st_size > 100, name
        if name.endswith(".png"):
            assert paths[name].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv = pd.read_csv(paths["success_by_dist.csv"])
    assert csv["successes"].tolist() == [90, 10]
    md = paths["report.md"].read_text()
    lo, hi = closed_form(100, 200)
    assert "100 of 200 = 0.500" in md
    assert f"{lo:.3f} to {hi:.3f}" in md  # 0.431 to 0.569
    # t_converged among converged rows: 20 + i for i < 90 (dist 0) and for i < 10 (dist 0.002)
    tc = np.r_[20.0 + np.arange(90), 20.0 + np.arange(10)]
    assert f"| {np.quantile(tc, 0.5):#.3g}".rstrip(".") in md
    assert "![ECDFs](ecdfs.png)" in md and "### dist" in md


def test_empty_frame_does_not_crash(tmp_path):
    empty = synthetic().iloc[:0]
    for fig in (plot_success_by_axis(empty, ["dist"]), plot_ecdfs(empty), plot_status(empty)):
        assert any("no data" in t.get_text() for a in fig.axes for t in a.texts)
    paths = robustness_report(pd.DataFrame(), ["dist"], tmp_path)
    md = paths["report.md"].read_text()
    assert "0 of 0 = n/a" in md
    assert pd.read_csv(paths["status_counts.csv"])["count"].sum() == 0


def test_missing_column_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="t_converged"):
        robustness_report(synthetic().drop(columns="t_converged"), ["dist"], tmp_path)


def test_cli_report(tmp_path, monkeypatch, capsys):
    assert cli.main(["report", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["report", str(tmp_path)]) == 2
    assert "no parquet files" in capsys.readouterr().err
    # A result folder in the sweep's layout: manifest.json (with "axes") and chunks/*.parquet.
    (tmp_path / "chunks").mkdir()
    synthetic().to_parquet(tmp_path / "chunks" / "chunk_00000.parquet")
    (tmp_path / "manifest.json").write_text(json.dumps({"axes": ["dist", "P"]}))
    try:
        import pmlum_jax.sweep  # noqa: F401  (the real loader when the sweep module exists)
    except ImportError:
        fake = types.ModuleType("pmlum_jax.sweep")
        fake.load_results = lambda path: (
            pd.read_parquet(path / "chunks"),
            json.loads((path / "manifest.json").read_text()),
        )
        monkeypatch.setitem(sys.modules, "pmlum_jax.sweep", fake)
    assert cli.main(["report", str(tmp_path), "--out", str(tmp_path / "r")]) == 0
    assert "200 trajectories, 100 converged" in capsys.readouterr().out
    t = pd.read_csv(tmp_path / "r" / "success_by_P.csv")
    assert t["successes"].tolist() == [26, 26, 24, 24]
    assert "100 of 200 = 0.500" in (tmp_path / "r" / "report.md").read_text()
