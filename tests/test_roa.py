"""ROA maps and the one-cycle map (pmlum_jax.roa) against eq. 45 and the nilpotent predictions."""

import json

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from pmlum_jax import roa
from pmlum_jax.cli import main

PI = np.pi


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


Q_GRID = roa.pl_angle_grid(12) + 0.05  # 12 angles over the circle, none on a quadrant edge
V_GRID = np.linspace(-0.2, 0.2, 7)


def s_b_reference(q20, v0, q2d):
    """Eqs. 45a-d with explicit open quadrants Q1..Q4 of angles wrapped to (-pi, pi]."""

    def wrap(a):
        return PI - np.mod(PI - np.asarray(a, float), 2 * PI)

    def quadrant(a):
        return np.select(
            [(0 < a) & (a < PI / 2), (PI / 2 < a) & (a < PI), (-PI < a) & (a < -PI / 2), (-PI / 2 < a) & (a < 0)],
            [1, 2, 3, 4],
            0,
        )

    q, qd = wrap(q20), float(wrap(q2d))
    Qd = int(quadrant(qd))
    toward = {
        1: (q > qd) & (v0 < 0),
        2: (q < qd) & (v0 > 0),  # (a), (b)
        3: (q > qd) & (v0 < 0),
        4: (q < qd) & (v0 > 0),
    }[Qd]  # (c), (d)
    return (quadrant(q) == Qd) & toward


@pytest.fixture(scope="module")
def roa_frames():
    """A 12 x 7 ROA frame (every cell simulated, 2 steps) for a q2d in each quadrant and AAP1's."""
    return {
        q2d: roa.roa_map(
            "AAP1", Q_GRID, V_GRID, [(0.5, 0.5)], dt=0.01, t_final=0.02, q2d=q2d, cells="all", progress=False
        )
        for q2d in (0.9, 2.3, -2.3, -0.7, -1.8458)
    }


@pytest.fixture(scope="module")
def one_cycle():
    """One cycle near AAP1's q2d: A grows as eta2 falls (eq. 43), with and without the correction."""
    etas = [(0.5, 0.999), (0.5, 0.99), (0.5, 0.9), (0.5, 0.5)]
    return roa.one_cycle_map(
        "AAP1", [-1.84, -1.83, -1.82], [-0.004, -0.002], etas, (False, True), dt=0.005, progress=False
    )


def test_admissible_mask_is_eq45_cell_by_cell(roa_frames):
    for q2d, df in roa_frames.items():
        ref = s_b_reference(df["q20"].to_numpy(), df["v0"].to_numpy(), q2d)
        assert len(df) == 12 * 7
        np.testing.assert_array_equal(df["admissible"].to_numpy(), ref)
        # the rollout itself starts steering at t = 0 exactly in the S_b cells
        np.testing.assert_array_equal(df["t_switch"].to_numpy() == 0.0, ref)
        np.testing.assert_array_equal(np.isfinite(df["A_first"].to_numpy()), ref)
        if q2d != -1.8458:  # AAP1's S_b strip (0.27 rad wide) holds no angle of this grid
            assert ref.sum() >= 3
    assert not roa_frames[-1.8458]["admissible"].any()


def test_default_map_simulates_only_admissible_cells_and_resumes(tmp_path):
    # 8 admissible cells, dt and horizon as in the CLI test below: one compiled rollout serves both
    q, v = np.linspace(-1.84, -1.60, 4), np.linspace(-0.1, 0.1, 5)
    kw = dict(etas=[(0.5, 0.5)], dt=0.02, t_final=40.0, q_grid=q, v_grid=v, progress=False)
    df = roa.roa_map("AAP1", out=tmp_path / "s", **kw)
    ref = s_b_reference(df["q20"].to_numpy(), df["v0"].to_numpy(), -1.8458)
    np.testing.assert_array_equal(df["simulated"].to_numpy(), ref)
    assert (df.loc[~ref, "status"] == roa.NOT_ADMISSIBLE).all()
    assert df.loc[ref, "status"].isin(["converged", "timeout", "steering_failed", "diverged"]).all()
    # converged cells really reached the tolerance box within the cycle budget
    conv = df[df["converged"]]
    assert len(conv) > 0 and (conv["t_converged"] <= 40.0).all() and (conv["n_cycles"] <= 30).all()
    again = roa.roa_map("AAP1", out=tmp_path / "s", **kw)
    manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert manifest["rows_skipped"] == ref.sum()
    np.testing.assert_array_equal(again["final_pl_error"].to_numpy(), df["final_pl_error"].to_numpy())


def test_an_interrupted_map_resumes_with_the_same_rows(tmp_path, monkeypatch):
    """Ctrl-C once the first of two chunks is written: the same call resumes from the folder
    and gives the rows of a run that was never stopped (the test above's shape: no new compile)."""
    from pmlum_jax.sweep import run as sweep_run

    q, v = np.linspace(-1.84, -1.60, 8), np.linspace(-0.1, 0.1, 5)  # 16 admissible cells
    kw = dict(etas=[(0.5, 0.5)], dt=0.02, t_final=40.0, q_grid=q, v_grid=v, progress=False, chunk_size=8)
    full = roa.roa_map("AAP1", **kw)
    write = sweep_run._write_atomic

    def write_then_ctrl_c(*args, **kwargs):
        write(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_run, "_write_atomic", write_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        roa.roa_map("AAP1", out=tmp_path / "m", **kw)
    manifest = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["rows_done"] == 8 and manifest["chunks"] == 2
    monkeypatch.setattr(sweep_run, "_write_atomic", write)
    resumed = roa.roa_map("AAP1", out=tmp_path / "m", **kw)
    assert json.loads((tmp_path / "m" / "manifest.json").read_text())["rows_skipped"] == 8
    pd.testing.assert_frame_equal(resumed, full)


def test_one_cycle_ratios_approach_eta_as_amplitude_vanishes(one_cycle):
    """Eqs. 27 and 36 hold as A -> 0; at eta2 = 0.5 the PL covers only (1 + eta2)/2 of v0 T."""
    off = one_cycle[one_cycle["period_correction"] == 0]
    by = {e2: g for e2, g in off.groupby("eta2")}
    small = by[0.999]
    assert small["A_first"].max() < 0.1
    assert np.abs(small["misfit_q"]).max() < 1e-3  # ratio_q -> eta1
    nearest = small[small["q20"] == -1.84]  # 0.006 rad from q2d: the PL barely moves
    assert np.abs(nearest["dv_ratio"] - 1).max() < 1e-2  # (1 - v1/v0) -> (1 - eta2), eq. 36
    # eq. 36 uses sin(2 q2^0) at the start: its error grows with the PL's travel, not with A
    dv = small.groupby("q20")["dv_ratio"].mean()
    assert np.all(np.diff(dv.to_numpy()) > 0) and dv.max() - 1 < 0.05
    worst = [np.abs(by[e2]["misfit_q"]).max() for e2 in (0.999, 0.99, 0.9, 0.5)]
    assert np.all(np.diff(worst) > 0)  # the position misfit grows with A^2 ~ (1 - eta2)
    for e2, g in by.items():  # measured Delta q / (v0 T) = (1 + eta2)/2: the mean velocity
        assert np.abs(g["dq_ratio"] - (1 + e2) / 2).max() < 3e-3
    big = by[0.5]
    assert big["misfit_q"].min() > 0.1  # so at eta2 = 0.5 ratio_q misses eta1 = 0.5 by > 0.1
    # eq. 41 with the mean velocity brings the position ratio back to eta1
    on = one_cycle[(one_cycle["period_correction"] == 1) & (one_cycle["eta2"] == 0.5)]
    assert np.abs(on["misfit_q"]).max() < 0.2 * big["misfit_q"].min()
    # ... by a period 2 / (1 + eta2) = 4/3 times longer (T is rounded to 2 dt = 0.01 s)
    np.testing.assert_allclose(on["T_first"].to_numpy() / big["T_first"].to_numpy(), 4 / 3, rtol=0.02)


def test_initial_angle_map_stage1_is_independent_of_the_pl_angle():
    """Stage 1 is linear in the active errors (eq. 16), so t1 does not depend on q0 of the PL."""
    df = roa.initial_angle_map(
        "AAP1", (2, 3), [0.3, 0.6], [-1.0, 0.8, 2.0], [(0.5, 0.5)], dt=0.02, t_final=12.0, progress=False
    )
    assert len(df) == 6
    np.testing.assert_array_equal(df["admissible"].to_numpy(), np.isfinite(df["t_switch"].to_numpy()))
    for _, g in df.groupby("q0_2"):
        assert np.isfinite(g["t1"]).all() and g["t1"].nunique() == 1


def _assert_image(path):
    img = mpimg.imread(path)
    assert path.stat().st_size > 10_000 and img.shape[0] > 200 and img.shape[1] > 200
    assert np.unique(img.reshape(-1, img.shape[-1]), axis=0).shape[0] > 50  # not blank


def test_figures_are_written_and_not_blank(roa_frames, one_cycle, tmp_path):
    df = roa_frames[0.9]
    figs = {
        "cycles": roa.plot_roa(df, 0.9),
        "error": roa.plot_roa(df, value="log10_error", zoom=True),
        "status": roa.plot_roa(df, value="status"),
        "one_cycle": roa.plot_one_cycle(one_cycle[one_cycle["eta2"].isin([0.999, 0.5])]),
    }
    for name, fig in figs.items():
        fig.savefig(tmp_path / f"{name}.png", dpi=80)
        _assert_image(tmp_path / f"{name}.png")
    assert len(figs["one_cycle"].axes) == 4 * 2 * 2  # 4 rows (2 etas x 2 corrections), 2 maps + colour bars
    with pytest.raises(ValueError, match="value"):
        roa.plot_roa(df, value="nope")


@pytest.mark.slow
def test_cli_writes_tables_figures_and_summary(tmp_path, capsys):
    out = tmp_path / "r"
    rc = main(
        [
            "roa",
            "--nq",
            "24",
            "--nv",
            "5",
            "--vmax",
            "0.1",
            "--q2d",
            "-2.3",
            "--eta",
            "0.5",
            "0.5",
            "--eta",
            "0.7",
            "0.7",
            "--t-final",
            "40",
            "--dt",
            "0.02",
            "--one-cycle",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    for name in ("roa.parquet", "roa.csv", "one_cycle.parquet", "one_cycle.csv", "summary.md"):
        assert (out / name).stat().st_size > 0
    for name in ("roa.png", "roa_zoom_cycles.png", "roa_zoom_error.png", "one_cycle.png"):
        _assert_image(out / name)
    md = (out / "summary.md").read_text()
    assert "admissible_frac" in md and "misfit_q_median_abs" in md
    assert main(["roa", "--preset", "nope", "--out", str(out)]) == 2
    assert "unknown preset" in capsys.readouterr().err


# ----------------------------------------------------------------------------- figures and flags (issue 18)


def _inside(fig):
    """The suptitle and every panel title lie within the figure, and none says nan."""
    fig.canvas.draw()
    r, box = fig.canvas.get_renderer(), fig.bbox
    texts = [fig._suptitle] + [a.title for a in fig.axes if a.get_visible()]
    for t in texts:
        if t is None or not t.get_text():
            continue
        bb = t.get_window_extent(r)
        assert box.x0 - 1 <= bb.x0 and bb.x1 <= box.x1 + 1 and bb.y1 <= box.y1 + 1, t.get_text()
        assert "nan" not in t.get_text().lower(), t.get_text()
    return texts


def _dots(ax):
    return [line for line in ax.lines if line.get_marker() == "o" and line.get_markerfacecolor() == "k"]


def test_map_titles_fit_say_n_a_and_unresolved_cells_are_dotted(roa_frames, one_cycle):
    for value in ("cycles", "status", "log10_error"):  # one panel: the narrowest figure
        _inside(roa.plot_roa(roa_frames[0.9], value=value))
    texts = _inside(roa.plot_one_cycle(one_cycle[one_cycle["eta2"] == 0.5].assign(resolved=False)))
    assert any("median |misfit| n/a" in t.get_text() for t in texts)
    empty = roa_frames[-1.8458]  # no cell of this grid in S_b
    fig = roa.plot_roa(empty)
    texts = [t.get_text() for t in _inside(fig)]
    assert any("no cell admissible (0 of 84)" in t for t in texts)
    # unresolved admissible cells carry a dot on every map, the initial-angle maps included
    df = roa_frames[0.9].copy()
    bad = df["admissible"] & (df["q20"] > 1.0)
    df["resolved"] = ~bad
    for value in ("cycles", "status"):
        fig = roa.plot_roa(df, value=value, zoom=True)
        (dots,) = _dots(fig.axes[0])
        assert len(dots.get_xdata()) == bad.sum() > 0
    angles = df.rename(columns={"q20": "q0_2", "v0": "q0_3"}).drop(columns="q2d").assign(q2d=-1.8)
    for value in ("cycles", "status"):
        fig = roa.plot_roa(angles, value=value)
        (dots,) = _dots(fig.axes[0])
        assert len(dots.get_xdata()) == bad.sum()
        assert any("unresolved" in t.get_text() for t in fig.axes[0].get_legend().get_texts())
        _inside(fig)


def test_full_plane_map_shows_s_b_enlarged_in_an_inset(roa_frames):
    df = roa_frames[0.9]
    assert df["admissible"].mean() < roa.INSET_BELOW
    fig = roa.plot_roa(df)
    (ins,) = fig.axes[0].child_axes
    qa = df.loc[df["admissible"], "q20"]
    lo, hi = ins.get_xlim()
    assert lo <= qa.min() and qa.max() <= hi and hi - lo < 0.5 * (2 * PI)  # zoomed on the S_b cells
    assert "enlarged" in ins.get_title()
    assert not roa.plot_roa(df, zoom=True).axes[0].child_axes  # the zoomed map needs none
    _inside(fig)


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--t-final", "0"], "--t-final"),
        (["--t-final", "-5"], "--t-final"),
        (["--t-final", "0.013"], "--t-final"),
        (["--dt", "-0.01"], "--dt"),
        (["--dt", "0"], "--dt"),
        (["--dt", "0.003"], "--t-final"),  # the default 400 s is not whole steps of 0.003 s
        (["--over-initial-angles", "--t-final", "0"], "--t-final"),
        (["--nq", "1"], "--nq"),
        (["--nv", "0"], "--nv"),
        (["--vmax", "0"], "--vmax"),
        (["--n-cycles-max", "0"], "--n-cycles-max"),
        (["--eta", "1.5", "0.5"], "--eta"),
        (["--sb-margin", "2"], "--sb-margin"),
        (["--over-initial-angles", "--angles", "2", "2"], "--angles"),
    ],
)
def test_cli_flags_are_checked_before_computing(tmp_path, capsys, monkeypatch, argv, flag):
    import pmlum_jax.cli.roa as cli_roa

    def never(*a, **k):
        raise AssertionError("a map was computed")

    for name in ("roa_map", "initial_angle_map", "one_cycle_map"):
        monkeypatch.setattr(cli_roa, name, never)
    out = tmp_path / "r"
    assert main(["roa", *argv, "--no-progress", "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert (
        len(err) == 1
        and err[0].startswith(f"pmlum: error: '{flag}' must be")
        or (err[0].startswith(f"pmlum: error: '{flag}' = ") and "whole number of steps" in err[0])
    ), err
    assert "<dict>" not in err[0] and "run." not in err[0]
    assert not out.exists()  # nothing written either


# ----------------------------------------------------------------------------- small maps (issue 27), no rollout


def _pvp_frame(q_grid, v_grid, q2d, cycles):
    """A PVP map frame as :func:`roa.roa_map` returns it, without a rollout: every S_b cell
    converged after ``cycles[k]`` cycles for the k-th eta pair."""
    etas = [(0.5, 0.5), (0.7, 0.7)][: len(cycles)]
    df = roa._grid_cells(q_grid, v_grid, etas, "q20", "v0")
    adm = roa.s_b_mask(df["q20"], df["v0"], q2d)
    n = np.select([df["eta1"] == e[0] for e in etas], cycles)
    return df.assign(
        q2d=q2d,
        admissible=adm,
        converged=adm,
        n_cycles=np.where(adm, n, np.nan),
        outcome=np.where(adm, "converged", roa.NOT_ADMISSIBLE),
        status=np.where(adm, "converged", roa.NOT_ADMISSIBLE),
        final_pl_error=np.where(adm, 1e-5, np.nan),
        resolved=True,
        preset="AAP1",
        dt=0.01,
        t_final=40.0,
        n_cycles_max=60,
    )


def _meshes(ax):
    return [c for c in ax.collections if isinstance(c, plt.matplotlib.collections.QuadMesh)]


def test_a_map_whose_cells_all_took_17_cycles_has_a_colour_scale_around_17():
    """Every converged cell took 17 cycles: the scale is 16.5-17.5 with one tick, 17 (it spanned 15.3-18.7)."""
    fig = roa.plot_roa(_pvp_frame(Q_GRID, V_GRID, 0.9, [17]), zoom=True)
    cb = _meshes(fig.axes[0])[0].colorbar
    assert (cb.vmin, cb.vmax) == (16.5, 17.5)
    fig.canvas.draw()
    lo, hi = cb.ax.get_ylim()
    assert [t.get_text() for t, v in zip(cb.ax.get_yticklabels(), cb.ax.get_yticks()) if lo <= v <= hi] == ["17"]


def test_panels_of_one_map_share_one_colour_scale():
    fig = roa.plot_roa(_pvp_frame(Q_GRID, V_GRID, 0.9, [12, 40]))
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>" and _meshes(ax)][:2]
    norms = {(m.norm.vmin, m.norm.vmax) for ax in panels for m in _meshes(ax)[:1]}
    assert norms == {(12.0, 40.0)}
    assert sum(ax.get_label() == "<colorbar>" for ax in fig.axes) == 1


@pytest.mark.parametrize("q2d", [0.9, -1.8458])
def test_cells_stop_at_the_s_b_outline(q2d):
    """A cell centred in S_b but reaching past pi/2 is cut at S_b's outline, on the map and in
    its inset (it spilled past the outline)."""
    q = roa.pl_angle_grid(24) + 0.2  # cells 0.26 rad wide: the one nearest the edge reaches past it
    df = _pvp_frame(q, V_GRID, q2d, [17])
    edge = np.pi / 2 if q2d > 0 else -np.pi / 2
    lo, hi = sorted((q2d, edge))
    inside = q[roa.s_b_mask(q, -0.1, q2d)]
    assert ((inside - (q[1] - q[0]) / 2 < lo) | (inside + (q[1] - q[0]) / 2 > hi)).any()  # one cell crosses a side
    for zoom in (True, False):
        fig = roa.plot_roa(df, zoom=zoom)
        axes = [fig.axes[0], *fig.axes[0].child_axes]
        for ax in axes:
            fig.canvas.draw()
            box = ax.transData.inverted().transform(
                _meshes(ax)[0].get_clip_path().get_fully_transformed_path().get_extents()
            )
            (x0, y0), (x1, y1) = box
            assert lo - 1e-6 <= x0 and x1 <= hi + 1e-6 and y1 <= 1e-6, (zoom, box)


def test_a_one_column_one_cycle_map_is_one_cell_wide():
    """A grid with one S_b column: its cells are one grid step wide and the axis spans S_b
    (the cells filled the whole axis, 1 rad wide)."""
    q2d = -1.8458
    q = roa.pl_angle_grid(361)
    col = q[(q > q2d) & (q < -np.pi / 2)][3]
    df = roa._grid_cells(q, V_GRID, [(0.5, 0.5)], "q20", "v0")
    df = df[(df["q20"] == col) & roa.s_b_mask(df["q20"], df["v0"], q2d)]
    df = df.assign(period_correction=0.0, misfit_q=0.05, misfit_v=-0.02, resolved=True, q2d=q2d, preset="AAP1")
    fig = roa.plot_one_cycle(df.assign(dt=0.005))
    ax = fig.axes[0]
    x = _meshes(ax)[0].get_coordinates()[..., 0]
    np.testing.assert_allclose(x.max() - x.min(), q[1] - q[0])
    lo, hi = ax.get_xlim()
    assert lo < q2d + 0.01 and hi > -np.pi / 2 - 0.01  # the whole of S_b


def test_initial_angle_map_axes_stay_within_pi():
    """Angles over (-pi, pi]: each axis is [-pi, pi], the cell across pi drawn on both sides
    (the axis ran past pi)."""
    a = roa.pl_angle_grid(6)
    df = roa._grid_cells(a, a, [(0.5, 0.5)], "q0_2", "q0_3")
    ok = df["q0_2"] > 0
    df = df.assign(
        admissible=True,
        converged=ok,
        n_cycles=np.where(ok, 20.0, np.nan),
        outcome=np.where(ok, "converged", "failed"),
        status=np.where(ok, "converged", "steering_failed"),
        resolved=True,
        final_pl_error=1e-4,
        q2d=-1.8458,
        preset="AAP1",
        dt=0.01,
        t_final=40.0,
        n_cycles_max=60,
    )
    for value in ("status", "cycles"):
        ax = roa.plot_roa(df, value=value).axes[0]
        assert ax.get_xlim() == (-PI, PI) and ax.get_ylim() == (-PI, PI)
        xy = _meshes(ax)[0].get_coordinates()
        assert xy[..., 0].min() <= -PI and xy[..., 0].max() >= PI and xy[..., 1].min() <= -PI
