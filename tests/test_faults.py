"""docs/faults.md, the list of faults the README promises to survive and the test that causes
each, cannot rot: every fault names a test, every test it names exists in its file (a top-level
``def``, found by parsing the file, so no test module is imported here), marked slow exactly
where the list says "(slow)", and the README links the list."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "faults.md"
NAMED = re.compile(r"`(tests/test_\w+\.py)::(test_\w+)`( \(slow\))?")


def named_tests(text: str) -> list[tuple[str, str, bool]]:
    """(file, test, listed as slow) for every test the page names."""
    return [(f, name, bool(slow)) for f, name, slow in NAMED.findall(text)]


def defined_tests(path: Path) -> dict[str, bool]:
    """Every top-level test function of a test file -> whether it is marked slow."""
    tree = ast.parse(path.read_text())
    slow_module = any(
        isinstance(n, ast.Assign) and "pytestmark" in ast.unparse(n) and "mark.slow" in ast.unparse(n.value)
        for n in tree.body
    )
    return {
        n.name: slow_module or any("mark.slow" in ast.unparse(d) for d in n.decorator_list)
        for n in tree.body
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.name.startswith("test_")
    }


def test_every_fault_names_a_test():
    rows = [line for line in PAGE.read_text().splitlines() if line.startswith("| ") and not line.startswith("| fault")]
    assert len(rows) >= 25, "the list lost its rows"
    for row in rows:
        assert named_tests(row.split("|")[-2]), f"a fault without its test: {row}"


def test_every_named_test_exists_and_is_slow_where_listed():
    named = named_tests(PAGE.read_text())
    assert len(named) >= 25
    for file, name, listed_slow in named:
        defined = defined_tests(ROOT / file)
        assert name in defined, f"docs/faults.md names {file}::{name}, which does not exist"
        assert defined[name] == listed_slow, f"{file}::{name} is {'' if defined[name] else 'not '}marked slow"


def test_the_checker_sees_slow_marks_and_missing_tests(tmp_path):
    f = tmp_path / "test_x.py"
    f.write_text(
        "import pytest\n@pytest.mark.slow\ndef test_a():\n    pass\n"
        "@pytest.mark.parametrize('x', [1])\ndef test_b(x):\n    def test_inner():\n        pass\n"
    )
    assert defined_tests(f) == {"test_a": True, "test_b": False}
    f.write_text("import pytest\npytestmark = pytest.mark.slow\ndef test_c():\n    pass\n")
    assert defined_tests(f) == {"test_c": True}
    assert named_tests("| x | `tests/test_x.py::test_a` (slow), `tests/test_x.py::test_b` |") == [
        ("tests/test_x.py", "test_a", True),
        ("tests/test_x.py", "test_b", False),
    ]


def test_the_readme_links_the_list():
    assert "](docs/faults.md)" in (ROOT / "README.md").read_text()
