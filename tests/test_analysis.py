"""The study scripts of analysis/ in their --quick mode, so that they cannot rot (the README's
promises are checked in test_readme.py)."""

import json
import re
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # analysis/ is a top-level folder of the repository, not installed
    sys.path.insert(0, str(ROOT))

STATUSES = {"converged", "not_switched", "steering_failed", "timeout", "diverged"}


def _image(path: Path):
    assert path.stat().st_size > 5_000, path
    img = mpimg.imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 200
    assert np.unique(img.reshape(-1, img.shape[-1]), axis=0).shape[0] > 20  # not blank


def _page(path: Path) -> str:
    text = path.read_text()
    assert re.search(r"^\|.*\|\n\|[-:| ]+\|$", text, re.M), "no Markdown table"
    assert "Quick mode" in text  # the page says its numbers mean nothing
    for link in re.findall(r"\]\(([^)#]+)", text):  # own files next to the page, other pages in docs/
        if not link.startswith("http") and not link.startswith("../"):
            assert (path.parent / link).exists() or (ROOT / "docs" / link).exists(), link
    return text


@pytest.mark.slow
def test_paper_cases_quick(tmp_path):
    from analysis import paper_cases

    res = paper_cases.main(["--quick", "--out", str(tmp_path)])
    text = _page(tmp_path / "paper_cases.md")
    assert "## What differs from the paper" in text and "| preset" in text
    for label in ("paper", "robust_all", "robust_active"):
        t = pd.read_csv(tmp_path / "paper_cases" / f"{label}.csv")
        assert len(t) == 12 and set(t["status"]) <= STATUSES
    p = res["tables"]["paper"]
    ab = p[p["case"].isin(["A", "B"])]
    assert np.isfinite(ab["t1"]).all()  # stage 1 reaches S_a in every undisturbed case
    np.testing.assert_allclose(ab["t1"], ab["t1_closed_form"], atol=0.05)
    assert not np.isfinite(p.loc[p["case"] == "C", "t1"]).any()  # the literal PD law never reaches S_a in C
    assert (res["thresholds"]["e_paper_t1"] > 1e-5).all()
    for name in ("t1.png", "passive_torque.png"):
        _image(tmp_path / "paper_cases" / name)


@pytest.mark.slow  # ~20 s / ~7 s: the default run stays under ~3.5 min on 2 cores
def test_monte_carlo_quick(tmp_path):
    from analysis import monte_carlo

    res = monte_carlo.main(["--quick", "--out", str(tmp_path)])
    text = _page(tmp_path / "monte_carlo.md")
    assert "## Against the target" in text and "## Failures and why" in text
    for name in monte_carlo.STUDIES:
        lv = pd.read_csv(tmp_path / name / "success_by_level.csv")
        assert list(lv["rows"]) == [10] * 4  # 10 draws per disturbance level
        assert ((lv["rate"] >= 0) & (lv["rate"] <= 1)).all()
        assert (lv["95 % CI lo"] <= lv["rate"]).all() and (lv["rate"] <= lv["95 % CI hi"]).all()
        assert (tmp_path / name / "report.md").read_text().startswith("# Monte Carlo robustness report")
        _image(tmp_path / name / "success_by_axis.png")
        assert len(res["frames"][name]) == 40
    # the two studies draw the same rows
    a, b = (res["frames"][n] for n in monte_carlo.STUDIES)
    np.testing.assert_array_equal(
        a[["q0_1", "qd0_3", "dist", "model_error"]], b[["q0_1", "qd0_3", "dist", "model_error"]]
    )
    _image(tmp_path / "monte_carlo_levels.png")


@pytest.mark.slow
def test_roa_quick(tmp_path):
    from analysis import roa

    res = roa.main(["--quick", "--out", str(tmp_path)])
    text = _page(tmp_path / "roa.md")
    assert "**Criterion.**" in text and "converged = held" in text
    assert len(res["pvp"]) == 2 * 73 * 9 and res["pvp"]["admissible"].sum() > 0
    pvp = pd.read_csv(tmp_path / "roa" / "pvp_admissible.csv")
    assert len(pvp) == res["pvp"]["admissible"].sum() and pvp["admissible"].all()
    # converged = status converged (in the box to the horizon) within the cycle budget
    assert (pvp.loc[pvp["converged"], "status"] == "converged").all()
    assert (pvp.loc[pvp["converged"], "n_cycles"] <= roa.N_CYCLES_MAX).all()
    s = res["summary"]
    for c in ("admissible_frac", "converged_frac", "failed_frac", "still_steering_frac", "reached_frac"):
        assert ((s[c] >= 0) & (s[c] <= 1)).all(), c
    np.testing.assert_allclose(s["converged_frac"] + s["failed_frac"] + s["still_steering_frac"], 1.0)
    assert len(res["literal"]) == len(res["robust"]) == 36
    assert len(res["one_cycle_summary"]) == 4  # 2 eta pairs x period correction off/on
    for name in (
        "pvp_circle",
        "pvp_zoom_cycles",
        "pvp_zoom_error",
        "initial_angles_literal",
        "initial_angles_robust",
        "one_cycle",
    ):
        _image(tmp_path / "roa" / f"{name}.png")


@pytest.mark.slow
def test_tuning_quick(tmp_path):
    from analysis import tuning

    tuning.main(["--quick", "--out", str(tmp_path)])
    text = _page(tmp_path / "tuning.md")
    assert "## Monte Carlo distribution" in text and "## The paper's 12 cases" in text
    cmp = pd.read_csv(tmp_path / "tuning" / "comparison.csv")
    assert list(cmp["setting"]) == ["defaults", "es", "cma", "random"] and (cmp["n"] == 8).all()
    assert ((cmp["success"] >= 0) & (cmp["success"] <= 1)).all()
    assert "[base]" in (tmp_path / "tuning" / "mc_aap1_robust.toml").read_text()
    for name in ("progress.png", "comparison.png", "sensitivity.png", "paper_progress.png"):
        _image(tmp_path / "tuning" / name)


def test_tuning_checkpoints_are_named_by_what_the_run_depends_on(tmp_path):
    """A preset's checkpoint is resumed only by a run with the same definition, knobs and
    settings: any other gets another file (it would have resumed a stale one)."""
    from analysis import tuning
    from pmlum_jax import tuning as T
    from pmlum_jax.sweep import load_definition

    def path(dt=0.01, names=tuning.PAPER_NAMES, iters=4):
        d = load_definition(tuning.paper_definition("AAP1", dt, 150.0))
        space = T.make_space(d, names, None, T.Pool.draw(d, 0, d.seed))
        return tuning.checkpoint_path(tmp_path, "AAP1", d, space, T.Settings(iters=iters))

    assert path() == path() and path().parent == tmp_path and path().name.startswith("checkpoint_AAP1_")
    assert len({path(), path(dt=0.02), path(names=["eta1", "eta2"]), path(iters=5)}) == 4


@pytest.mark.slow  # a benchmark, even in its quick mode (34 s)
def test_bench_quick(tmp_path):
    from analysis import bench

    res = bench.main(["--quick", "--repeats", "1", "--out", str(tmp_path)])
    text = _page(tmp_path / "performance.md")
    assert "Measured by `python -m analysis.bench`" in text and res["cpu"]["model"] in text
    t = pd.read_csv(tmp_path / "performance" / "bench.csv")
    assert {"jax float64", *bench.BASELINES} <= set(t["impl"])
    assert (t["rate"] > 0).all() and (t["run_s"] > 0).all()
    assert res["extra"]["numpy baseline model vs pmlum_jax.model (max abs diff)"] < 1e-12
    assert bench.NOTES.read_text().strip() in text  # the hand-written notes stay on the page


@pytest.mark.slow
def test_baselines_quick_writes_to_out(tmp_path, capsys):
    from analysis import baselines

    baselines.main(["--quick", "--out", str(tmp_path)])
    res = json.loads((tmp_path / "baselines.json").read_text())
    assert res["batch"] == 64 and res["n_steps"] == 50 and res["numpy_hybrid"]["rate"] > 0


@pytest.mark.slow
def test_bench_peak_memory_subprocess():
    from analysis import bench

    assert 50 < bench.peak_memory_mb(64) < 4000


def test_pmlum_bench_is_no_longer_a_command(capsys):
    from pmlum_jax.cli import main

    with pytest.raises(SystemExit) as e:
        main(["bench"])
    assert e.value.code == 2
    assert "invalid choice: 'bench'" in capsys.readouterr().err


def test_hlo_pass_seconds_reads_each_modules_span_from_the_xla_log():
    from analysis.bench import _hlo_pass_seconds

    log = "\n".join(
        [
            "I1216 19:24:49.000000 1 hlo_pass_pipeline.cc:303] Running HLO pass pipeline on module jit_a: x",
            "I1216 19:24:49.500000 1 hlo_pass_pipeline.cc:176] HLO pass: dce time: 5 us",
            "I1216 19:24:50.250000 1 hlo_pass_pipeline.cc:303] Running HLO pass pipeline on module jit_b: y",
            "I1216 19:24:50.300000 1 other.cc:1] not a pass line",
            "I1216 19:25:01.250000 1 hlo_pass_pipeline.cc:176] HLO pass: dce time: 5 us",
        ]
    )
    spans = _hlo_pass_seconds(log)
    assert spans == pytest.approx({"jit_a": 0.5, "jit_b": 11.0})


def _texts_inside(fig):
    """Every axis label and title of ``fig`` lies wholly inside the figure (none clipped)."""
    fig.canvas.draw()
    r, box = fig.canvas.get_renderer(), fig.bbox
    for ax in fig.axes:
        for t in (ax.title, ax.xaxis.label, ax.yaxis.label):
            if t.get_text():
                bb = t.get_window_extent(r)
                assert box.x0 <= bb.x0 and bb.x1 <= box.x1 and box.y0 <= bb.y0 and bb.y1 <= box.y1, t.get_text()


def test_tuning_figures_from_their_tables_are_whole_and_unzoomed():
    """The comparison's success axis runs over 0-100 % (it started at 92 %, which made gaps of
    a few rows look large) and says each value; the paper-case figure, drawn from its table,
    clips no label (its y label ran past the top)."""
    import matplotlib.pyplot as plt

    from analysis import tuning

    tab = pd.DataFrame(
        dict(setting=["defaults", "es"], success=[0.964, 0.991], ci_lo=[0.95, 0.983], ci_hi=[0.974, 0.995])
    ).assign(converged=[987, 1015], n=1024, t_conv_median=[96.8, 72.5], t_conv_p95=[152.3, 116.8], tau_p95=[3.9, 3.1])
    fig = tuning._comparison_figure(tab)
    assert fig.axes[0].get_ylim() == (0.0, 1.0)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert any("96.4 %" in t and "987/1024" in t for t in texts) and any("99.1 %" in t for t in texts)
    pc = pd.DataFrame(dict(preset=["AAP1"] * 3 + ["AAP2"] * 3, iteration=[0, 5, 10] * 2))
    pc = pc.assign(objective=[0.6, 0.5, 0.55, 3.0, 0.7, 0.72], chosen=[False, True, False, False, False, True])
    fig = tuning.paper_progress_figure(pc)
    _texts_inside(fig)
    stars = [ln for ln in fig.axes[0].lines if ln.get_marker() == "*" and len(ln.get_xdata())]
    assert [(ln.get_xdata()[0], ln.get_ydata()[0]) for ln in stars] == [(5, 0.5), (10, 0.72)]
    plt.close("all")


@pytest.mark.slow  # ~45 s: nine small sweeps
def test_robustness_quick(tmp_path):
    from analysis import robustness

    res = robustness.main(["--quick", "--out", str(tmp_path)])
    text = _page(tmp_path / "robustness.md")
    assert "## Breakdown levels" in text and "## The laboratory arm" in text and "## The Coulomb model" in text
    for c in robustness.CRITERIA:
        if c.key in robustness.QUICK:
            _image(tmp_path / "robustness" / f"{c.key}.png")
            for p in robustness.PROFILES:
                t = res["tables"][(c.key, p)]
                assert list(t["rows"]) == [4, 4] and (t["lo"] <= t["rate"]).all() and (t["rate"] <= t["hi"]).all()
    long = pd.read_csv(tmp_path / "robustness" / "success_by_level.csv")
    assert set(long["profile"]) == set(robustness.PROFILES)


def test_robustness_breakdown_is_the_first_level_below_the_threshold():
    from analysis.robustness import CRITERIA, breakdown, scores

    assert breakdown([0, 1, 2, 3], [1.0, 0.95, 0.6, 0.95], 0.9) == 2  # the first, not the last
    assert breakdown([0, 1], [1.0, 0.95], 0.9) is None
    signed = next(c for c in CRITERIA if c.signed)
    table = pd.DataFrame({"level": [-0.2, -0.1, 0.0, 0.1, 0.2], "rate": [0.4, 0.8, 1.0, 0.95, 0.85]})
    s = scores(signed, table)
    assert s[("-", 0.9)] == -0.1 and s[("-", 0.5)] == -0.2 and s[("+", 0.9)] == 0.2 and s[("+", 0.5)] is None


def test_every_robustness_criterion_is_a_valid_sweep():
    """Each criterion's definition (and the laboratory arm's) loads: its axes, levels and
    steps pass the sweep checks (a stiff friction level would be refused)."""
    from analysis import robustness
    from pmlum_jax.sweep import load_definition

    for c in robustness.CRITERIA:  # the profiles differ in [base] controller options only
        assert len(load_definition(robustness.definition(c, "tuned", quick=False)).rows) == 200 * len(c.levels)
    assert len(load_definition(robustness.scale_definition(quick=False)).rows) == 200 * 9
    for name, entries in {**robustness.PROFILES, **robustness.HARDWARE_VARIANTS}.items():
        d = load_definition(robustness.hardware_definition(name, entries, quick=False))
        assert len(d.rows) == 200 and all(d.base[k] == v for k, v in entries.items() if k != "profile")


def test_every_remedy_of_the_robustness_page_is_a_valid_sweep():
    """Each remedy's sweeps load with the criterion's rows; a followed option takes the level."""
    from analysis import robustness
    from pmlum_jax.sweep import load_definition

    by_key = {c.key: c for c in robustness.CRITERIA}
    for i, (key, _, without, with_, follow) in enumerate(robustness.REMEDIES):
        c = by_key[key]
        for side, extra in (("without", without), ("with", with_)):
            if extra is None:
                continue
            d = robustness.remedy_definition(c, i, side, extra, follow if side == "with" else None, quick=False)
            rows = load_definition(d).rows
            assert len(rows) == 200 * len(c.levels)
            if follow is not None and side == "with":
                assert (rows[follow] == rows[c.axes[0]]).all()


def test_the_hardware_section_of_the_performance_page_is_replaced_in_place():
    from analysis.bench import HARDWARE_MARK, splice_hardware

    t1, t2 = pd.DataFrame({"loop": ["a"], "x": [1.0]}), pd.DataFrame({"loop": ["b"], "x": [2.0]})
    page = splice_hardware("# Performance\n\nbody\n", t1)
    assert page.startswith("# Performance\n\nbody\n") and HARDWARE_MARK[0] in page and "| a " in page
    again = splice_hardware(page + "\ntail\n", t2)
    assert again.count(HARDWARE_MARK[0]) == 1 and "| b " in again and "| a " not in again and again.endswith("tail\n")


def test_the_model_error_grid_section_is_replaced_in_place_and_kept_by_a_full_run(tmp_path):
    from analysis._common import splice
    from analysis.tuning import GRID_ANCHOR, GRID_MARK, grid_of, write_page

    def splice_grid(page, section):
        return splice(page, GRID_MARK, section, GRID_ANCHOR)

    one, two = (f"{GRID_MARK[0]}\n## Grid\n\n{x}\n{GRID_MARK[1]}" for x in ("first", "second"))
    page = splice_grid(f"# Tuning\n\nbody\n\n{GRID_ANCHOR}\n\ntail\n", one)
    assert page.startswith("# Tuning\n\nbody\n\n" + GRID_MARK[0]) and page.endswith(f"{GRID_ANCHOR}\n\ntail\n")
    again = splice_grid(page, two)
    assert again.count(GRID_MARK[0]) == 1 and "second" in again and "first" not in again
    assert again.replace(two, one) == page and grid_of(again) == two
    assert splice_grid("# Other\n", one) == f"# Other\n\n{one}\n" and grid_of("# Other\n") is None
    path = tmp_path / "tuning.md"
    path.write_text(again)
    write_page(path, f"# Tuning, rewritten\n\n{GRID_ANCHOR}\n")  # what a full run of the page does
    assert path.read_text() == f"# Tuning, rewritten\n\n{two}\n\n{GRID_ANCHOR}\n"


@pytest.mark.slow  # ~16 s: a small grid of sweeps
def test_model_error_grid_quick(tmp_path):
    from analysis import tuning

    (tmp_path / "tuning.md").write_text(f"# Tuning\n\nbody\n\n{tuning.GRID_ANCHOR}\n\ntail\n")
    tab = tuning.main(["--model-error-grid", "--quick", "--out", str(tmp_path)])["grid"]
    labels = [k for k, f in tuning.GRID_FILES.items() if f is None or f.exists()]
    assert list(dict.fromkeys(tab["setting"])) == labels
    assert list(tab["level"]) == ["-0.1", "0", "+0.1", "held-out"] * len(labels)
    assert list(tab["n"]) == [4, 4, 4, 8] * len(labels)
    assert ((tab["success"] >= tab["ci_lo"]) & (tab["success"] <= tab["ci_hi"])).all()
    assert (tab.loc[tab["setting"] == "defaults", "vs_defaults"] == 0).all()
    assert pd.read_csv(tmp_path / "tuning" / "model_error_grid.csv").shape == tab.shape
    text = _page(tmp_path / "tuning.md")
    assert text.startswith("# Tuning\n\nbody\n\n") and text.endswith(f"{tuning.GRID_ANCHOR}\n\ntail\n")
    assert text.count("## Success against the model-error level") == 1
    assert all(f"**{label}**" in text for label in labels)
    _image(tmp_path / "tuning" / "model_error_grid.png")
