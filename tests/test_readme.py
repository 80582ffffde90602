"""The README's promises, each run or checked: the set-up command, the Python snippet and every
command of its command table, in subprocesses as a user types them (smallest form); its numbers
against the pages that state them; its option table against the declarations; its links; its
size."""

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pmlum_jax.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w.])")


def section(title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", README, re.M | re.S)
    assert m, f"README has no section {title!r}"
    return m.group(1)


def code_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, re.M | re.S)


def table_rows(text: str) -> list[list[str]]:
    lines = [line.strip().strip("|") for line in text.splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.split("|")] for line in lines[2:]]  # header and rule off


def pmlum(argv, cwd, timeout=600):
    """``python -m pmlum_jax ARGV`` in ``cwd``, as a user runs it; fails with its stderr."""
    r = subprocess.run(
        [sys.executable, "-m", "pmlum_jax", *argv], cwd=cwd, capture_output=True, text=True, timeout=timeout
    )
    assert r.returncode == 0, f"pmlum {' '.join(map(str, argv))} exited {r.returncode}:\n{r.stderr[-3000:]}"
    return r.stdout


# ----------------------------------------------------------------------------- set-up and snippet


def test_the_setup_commands_are_what_ci_runs():
    install, tests = code_blocks(section("Set-up"), "bash")[0].strip().splitlines()
    assert install.startswith("pip install -e '.[test]' && pmlum ")
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install -q -e '.[test]'" in ci
    assert re.search(rf"^{re.escape(tests)}$", ci, re.M), f"{tests!r} is not a line of .ci/run"


@pytest.fixture(scope="module")
def setup_run(tmp_path_factory):
    """The set-up's run part, as typed (after 'pmlum'), in a fresh folder: (folder, stdout)."""
    install = code_blocks(section("Set-up"), "bash")[0].strip().splitlines()[0]
    cwd = tmp_path_factory.mktemp("setup")
    return cwd, pmlum(install.split(" && ")[1].split()[1:], cwd)


def test_the_setup_run_prints_what_the_readme_says(setup_run):
    out = setup_run[1]
    assert re.search(r"status\s+converged", out) and re.search(r"t_converged\s+80\.889", out), out
    said = section("Set-up")
    assert "`status converged`" in said and "`t_converged 80.9`" in said


def test_the_python_snippet_runs_and_prints_its_comments(tmp_path):
    (code,) = code_blocks(section("Python API"), "python")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    first, counts = r.stdout.strip().splitlines()[:2]
    assert first == "converged 80.889" and "# converged 80.889" in code
    assert sum(eval(counts).values()) == 64  # the status counts of the 64 rows
    assert (tmp_path / "demo_report" / "report.md").exists()


def _subset(part, whole, where=""):
    for key, value in part.items():
        assert key in whole, f"{where}{key} is not in the shipped file"
        if isinstance(value, dict):
            _subset(value, whole[key], f"{where}{key}.")
        else:
            assert value == whole[key], f"{where}{key}: README {value!r}, shipped {whole[key]!r}"


def test_the_sweep_file_shown_is_the_shipped_one_in_short():
    import tomllib

    from pmlum_jax.sweep import load_definition

    (block,) = code_blocks(section("A sweep file"), "toml")
    shown = tomllib.loads(block)
    _subset(shown, tomllib.loads((ROOT / "sweeps" / f"{shown['name']}.toml").read_text()))
    assert load_definition(shown).rows.shape[0] == 1000  # valid as shown: 4 levels x 250 draws


# ----------------------------------------------------------------------------- the command table

SWEEP = """name = "doc"
preset = "AAP1"
case = "A"
[base]
profile = "robust"
[run]
dt = 0.01
t_final = 2.0
samples = 4
[axes.q0_3]
uniform = [0.5, 1.1]
"""

# Each command of the table in its smallest form: the arguments (``{tmp}`` is the test's folder)
# and the files it promises there. `simulate` is the set-up's run; `report` reads the sweep's folder.
SMALLEST = {
    "paper": (["paper", "--t-final", "0.5", "--dt", "0.01", "--out", "{tmp}/paper"], ["paper/paper_table.csv"]),
    "sweep": (["sweep", "{tmp}/doc.toml", "--out", "{tmp}/sweep", "--no-progress"], ["sweep/manifest.json"]),
    "report": (["report", "{tmp}/sweep"], ["sweep/report/report.md"]),
    "roa": (
        ["roa", "--nq", "9", "--nv", "5", "--t-final", "20", "--dt", "0.01", "--out", "{tmp}/roa", "--no-progress"],
        ["roa/roa.csv", "roa/roa.png"],
    ),
    "tune": (
        ["tune", "{tmp}/doc.toml", "--tune", "eta1", "eta2", "--iters", "1", "--train-rows", "4", "--rows", "2"]
        + ["--pairs", "1", "--check-rows", "4", "--held-out-rows", "4", "--out", "{tmp}/tune", "--no-progress"],
        ["tune/tuned.toml"],
    ),
}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("commands")
    (folder / "doc.toml").write_text(SWEEP)
    return folder


def run_smallest(name, folder):
    argv, files = SMALLEST[name]
    pmlum([a.replace("{tmp}", str(folder)) for a in argv], folder)
    for f in files:
        assert (folder / f).stat().st_size > 0, f"pmlum {name} did not write {f}"


@pytest.fixture(scope="module")
def swept(workdir):
    run_smallest("sweep", workdir)
    return workdir


def subcommands() -> list[str]:
    (sub,) = [a for a in build_parser()._actions if a.dest == "command"]
    return list(sub.choices)


def test_the_command_table_lists_every_command_and_each_has_a_run():
    listed = [re.match(r"`pmlum (\w+)", row[0]).group(1) for row in table_rows(section("Command line"))]
    assert listed == subcommands()
    missing = set(subcommands()) - set(SMALLEST) - {"simulate"}
    assert not missing, f"no smallest run of {missing} in tests/test_readme.py: a new command needs one"


@pytest.mark.parametrize(
    "command", [pytest.param(c, marks=pytest.mark.slow) if c == "paper" else c for c in subcommands()]
)  # paper: 12 cases on two link counts and a DE IK, 18-45 s
def test_every_documented_command_runs(command, request, workdir):
    if command == "simulate":  # the set-up's run: the new folder the README names, with its three files
        (folder,) = (request.getfixturevalue("setup_run")[0] / "results").iterdir()
        named = re.search(r"`results/([\w-]+)<time>/`", section("Set-up"))
        assert named and re.fullmatch(re.escape(named.group(1)) + r"\d{8}-\d{6}-\d{6}", folder.name), folder.name
        for name in ("summary.json", "trajectory.parquet", "trajectory.png"):
            assert (folder / name).stat().st_size > 0, name
    elif command == "sweep":
        request.getfixturevalue("swept")
    else:
        if command == "report":
            request.getfixturevalue("swept")
        run_smallest(command, workdir)


# ----------------------------------------------------------------------------- numbers, tables, links


def _on_page(value: str, page_numbers: list[float]) -> bool:
    """``value`` as the README writes it (``1.41e7``, ``96.7``) equals a number of the page
    rounded to the README's digits."""
    v = float(value)
    mantissa = value.lower().split("e")[0].lstrip("+-")
    digits = len(mantissa.replace(".", "").lstrip("0")) or 1
    for p in page_numbers:
        if p == v or (p != 0 and v != 0 and float(f"{p:.{digits}g}") == float(f"{v:.{digits}g}")):
            return True
        if "." in mantissa and "e" not in value.lower():  # 96.7 on a page that says 0.967
            decimals = len(mantissa.split(".")[1])
            if math.isclose(round(p * 100, decimals), v) or math.isclose(round(p, decimals), v):
                return True
    return False


def test_every_number_of_what_it_shows_is_on_its_page():
    """Each number of a headline is on the page its row links to (written by its analysis
    script), at the README's precision: a number typed by hand, or left behind by a rerun, fails."""
    rows = table_rows(section("What it shows"))
    assert len(rows) == 6
    for study, headline in rows:
        page = ROOT / "docs" / re.search(r"\(docs/([^)]+)\)", study).group(1)
        generated = page.read_text().split("## What each change bought")[0]  # not the hand-written notes
        numbers = [float(x) for x in NUMBER.findall(generated.replace(",", "").replace(" 000", "000"))]
        text = re.sub(r"\(q2\^0, v0\)|eta = |\+-|2-core", " ", headline)
        for value in NUMBER.findall(text.replace(" 000", "000")):
            assert _on_page(value, numbers), f"{value} of the README's {study} row is not on {page.name}"


def test_the_readme_is_read_in_five_minutes():
    assert len(README.encode()) <= 10_000
    glossary = README.split("## Set-up")[0]  # defined before first use
    for term in ("PL", "PVP", "S_a", "S_b", "McNemar"):
        assert f"**{term}**" in glossary, term


def test_the_options_page_is_exactly_the_generated_one():
    """docs/options.md, linked from the README, is what the declarations give
    (``python -m analysis.options`` rewrites it)."""
    from analysis.options import page

    assert (ROOT / "docs" / "options.md").read_text() == page()
    assert "(docs/options.md)" in README


def test_readme_links_stay_inside_the_repository():
    outside = ("../" + "shared", "METHOD" + ".md")  # spelled apart so this file does not name them
    assert not any(name in README for name in outside)
    links = re.findall(r"\]\(([^)#\s]+)", README)
    for link in links:
        assert not link.startswith(("http://", "https://", "/", "..")), link
        assert (ROOT / link).exists(), link
    for page in ("method", "paper_cases", "monte_carlo", "roa", "tuning", "robustness", "options", "performance"):
        assert f"docs/{page}.md" in links, page
