"""ROA maps and the one-cycle map (pmlum_jax.roa) against eq. 45 and the nilpotent predictions."""

import json

import matplotlib.image as mpimg
import numpy as np
import pytest

from pmlum_jax import roa
from pmlum_jax.cli import main

PI = np.pi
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
