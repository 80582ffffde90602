"""Robustness report: rates, Wilson intervals and counts against hand-built frames."""

import json
import sys
import types

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from pmlum_jax import cli
from pmlum_jax.report import (
    plot_ecdfs,
    plot_status,
    plot_success_by_axis,
    report_markdown,
    robustness_report,
    status_counts,
    success_by_axis,
    wilson_interval,
)
from pmlum_jax.simulation import STATUSES


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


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


# ----------------------------------------------------------------------------- figures (issue 18)


def _inside(fig, artists):
    """Every artist's drawn box lies within the figure (nothing clipped at an edge)."""
    fig.canvas.draw()
    r, box = fig.canvas.get_renderer(), fig.bbox
    for t in artists:
        if t.get_text():
            bb = t.get_window_extent(r)
            assert box.x0 - 1 <= bb.x0 and bb.x1 <= box.x1 + 1 and box.y0 - 1 <= bb.y0 and bb.y1 <= box.y1 + 1, (
                t.get_text()
            )


def _titles(fig):
    return [fig._suptitle] * (fig._suptitle is not None) + [a.title for a in fig.axes] + list(fig.texts)


def grid_frame(n=400, seed=0):
    """Two-level sb_margin, a switch, a continuous angle and a model error whose converged rows end
    |model_error| x 0.8 m off (the forward kinematics of a plant with scaled links)."""
    rng = np.random.default_rng(seed)
    me = rng.uniform(-0.1, 0.1, n)
    lf = rng.choice([0.0, 1.0], n)
    ok = rng.uniform(size=n) < 0.5 + 0.4 * lf
    return pd.DataFrame(
        {
            "q0_3": rng.uniform(0.5, 1.1, n),
            "sb_margin": rng.choice([0.3, 0.5], n),
            "link_m_feedback": lf,
            "model_error": me,
            "status": np.where(ok, "converged", "timeout"),
            "t_converged": np.where(ok, 50.0, np.nan),
            "final_endpoint_error": np.where(ok, 0.8 * np.abs(me) + 1e-6 * rng.uniform(size=n), 0.5),
        }
    )


def test_grid_and_switch_axes_are_drawn_as_categories():
    df = grid_frame()
    fig = plot_success_by_axis(df, ["q0_3", "sb_margin", "link_m_feedback"], bins=10)
    cont, sb, lf = fig.axes[:3]
    assert [t.get_text() for t in sb.get_xticklabels()] == ["0.3", "0.5"]
    assert [t.get_text() for t in lf.get_xticklabels()] == ["off", "on"]
    assert list(sb.get_xticks()) == [0, 1] and list(lf.get_xticks()) == [0, 1]
    for a in (sb, lf):  # points with error bars, no line drawn between the categories
        assert all(line.get_linestyle() == "None" for line in a.lines if len(line.get_xdata()) == 2)
    assert any(line.get_linestyle() == "-" for line in cont.lines)  # the binned angle: a line
    assert not any(t.get_text() in ("0.3", "0.5") for t in cont.get_xticklabels())
    _inside(fig, _titles(fig))
    # a text axis (profile, preset, case) is a category too, and never binned
    df["profile"] = np.where(df["link_m_feedback"] > 0, "robust", "paper")
    t = success_by_axis(df, "profile", bins=1)
    assert t["profile"].tolist() == ["paper", "robust"] and t["n"].sum() == len(df)
    fig = plot_success_by_axis(df, ["profile"], bins=1)
    assert [x.get_text() for x in fig.axes[0].get_xticklabels()] == ["paper", "robust"]
    assert "### profile\n" in report_markdown(df, ["profile"], bins=1)


def test_endpoint_error_cause_is_stated_where_model_error_is_an_axis(tmp_path):
    from pmlum_jax.report import _r, endpoint_error_cause

    df = grid_frame()
    c = endpoint_error_cause(df, ["model_error"])
    assert c["axis"] == "model_error" and c["n"] == int(df["status"].eq("converged").sum())
    assert c["r"] > 0.9999 and c["per_unit"] == pytest.approx(0.8, rel=1e-3)
    assert c["max"] == pytest.approx(df.loc[df["status"] == "converged", "final_endpoint_error"].max())
    paths = robustness_report(df, ["q0_3", "sb_margin", "model_error"], tmp_path / "r")
    md = paths["report.md"].read_text()
    assert f"r = {_r(c['r'])}" in md and "forward kinematics" in md
    assert _r(0.9999951) == "0.999995" and _r(1.0) == "1.00000" and _r(0.99786) == "0.99786"
    fig = plot_ecdfs(df, ["model_error"])
    texts = " ".join(t.get_text() for t in _titles(fig))
    assert f"{_r(c['r'])}" in texts and "forward kinematics" in texts
    _inside(fig, _titles(fig))
    # no model error axis (or only 'dist'): no claim
    assert endpoint_error_cause(df, ["q0_3"]) is None
    assert "forward kinematics" not in report_markdown(df, ["q0_3"])
    # an error the model error does not explain: the correlation, without the claim
    noisy = df.assign(final_endpoint_error=np.random.default_rng(1).uniform(0, 0.1, len(df)))
    md = report_markdown(noisy, ["model_error"])
    assert "correlates with |model_error|" in md and "forward kinematics" not in md


def _trajectory(n_t=2001, t_end=100.0):
    """A synthetic 3-joint run: approach cycles at 20-30 s (before the switch), steering from
    40 s, done from 80 s; every curve near the top of its panel at the start."""
    t = np.linspace(0, t_end, n_t)
    mode = np.select([(t >= 20) & (t < 30), (t >= 40) & (t < 80), t >= 80], [3, 1, 2], 0)
    q_d = np.array([0.7, 0.6, -1.8])
    q = q_d + np.exp(-t / 10)[:, None] * np.array([0.5, 0.3, 1.0])
    return (
        {
            "t": t,
            "mode": mode,
            "q": q,
            "qd": np.gradient(q, t, axis=0),
            "tau": np.cos(t)[:, None] * np.array([0.1, 0.2]),
            "endpoint": np.c_[0.4 + 0.1 * np.exp(-t / 10), 0.7 + 0.1 * np.exp(-t / 10)],
        },
        q_d,
    )


def test_trajectory_figure_legends_colours_and_stage_shading():
    from matplotlib.colors import to_hex

    from pmlum_jax.plots import EVENTS, plot_trajectory

    traj, q_d = _trajectory()
    fig = plot_trajectory(
        traj, q_d, (0.4, 0.7), 40.0, "synthetic", t1=15.0, t_converged=85.0, tol_q=1e-3, status="converged"
    )
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    panels = [a for a in fig.axes if a.get_legend() is not None]
    assert len(panels) == 5
    for a in panels:  # legends beside the panels, off the data
        lb, ab = a.get_legend().get_window_extent(r), a.get_window_extent(r)
        assert lb.x0 >= ab.x1 - 1, a.get_title()
    a_q, a_err = fig.axes[0], panels[-1]
    curves = {to_hex(line.get_color()) for line in a_q.lines if line.get_label().startswith("q")}
    events = {lab: to_hex(c) for c, _, lab in EVENTS.values()}
    assert len(curves) == 3 and len(set(events.values())) == 3
    assert not curves & set(events.values())  # t1, t_converged: not q3's green, not each other's
    drawn = {line.get_label(): to_hex(line.get_color()) for line in a_err.lines}
    assert drawn["t1 (S_a reached)"] == events["t1 (S_a reached)"] != drawn["t_converged"]
    labels = [t.get_text() for t in a_err.get_legend().get_texts()]
    assert "stage 2: steering cycles" in labels and "approach cycles (stage 1, §7.2)" in labels
    # the stage-2 shading starts at the switch; the approach cycles before it are shaded apart
    blue = [p for p in a_err.patches if to_hex(p.get_facecolor()) == to_hex("tab:blue")]
    gold = [p for p in a_err.patches if to_hex(p.get_facecolor()) == to_hex("gold")]
    assert blue and min(p.get_x() for p in blue) >= 40.0 - 1e-9
    assert gold and max(p.get_x() + p.get_width() for p in gold) <= 40.0
    _inside(fig, _titles(fig))


def test_monte_carlo_level_figure_labels_follow_the_run():
    from analysis.monte_carlo import _level_figure

    def table(rates):
        return pd.DataFrame(
            {
                "dist [N m]": [0.0, 2e-5, 5e-5, 2e-4],
                "rate": rates,
                "95 % CI lo": np.maximum(np.array(rates) - 0.05, 0),
                "95 % CI hi": np.minimum(np.array(rates) + 0.05, 1),
            }
        )

    levels = {"mc_aap1": table([0.0, 0.0, 0.1, 0.9]), "mc_aap1_robust": table([0.0, 0.0, 0.1, 0.95])}
    fig = _level_figure(levels, 40.0)
    ax = fig.axes[0]
    assert ax.get_ylabel() == "converged and held at 40 s"  # the run's horizon, not the full study's
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(r) for t in ax.texts]
    assert len(boxes) == 8
    for i in range(len(boxes)):  # equal rates of the two studies: the labels do not overlap
        for j in range(i + 1, len(boxes)):
            assert not boxes[i].overlaps(boxes[j]), (ax.texts[i].get_text(), ax.texts[j].get_text())
    _inside(fig, list(ax.texts) + _titles(fig))
