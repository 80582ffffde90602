"""The import graph is one-way: the library never imports the CLI, and argparse lives only in it.

``pmlum_jax/cli/`` (the ``pmlum`` command line) imports the library modules; no module outside
it imports ``pmlum_jax.cli`` (absolutely or relatively), except the ``python -m pmlum_jax``
entry point ``pmlum_jax/__main__.py``, and ``argparse`` is imported only under ``pmlum_jax/cli/``.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import pmlum_jax

PKG = Path(pmlum_jax.__file__).resolve().parent
CLI = PKG / "cli"
ENTRY_POINTS = {PKG / "__main__.py"}  # like the console script, not a library module


def _module_name(path: Path) -> str:
    parts = ("pmlum_jax",) + path.relative_to(PKG).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _package(path: Path) -> str:
    """The package that relative imports of ``path`` start from."""
    name = _module_name(path)
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


def imported_modules(source: str, package: str) -> set[str]:
    """Every module an ``import`` or ``from ... import`` of ``source`` may bind, relative ones
    resolved against ``package`` (``from . import cli`` in ``pmlum_jax`` gives ``pmlum_jax.cli``)."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = ".".join(base[: len(base) - node.level + 1])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module
            found.add(module)
            found.update(f"{module}.{a.name}" for a in node.names)
    return found


def _imports_cli(modules) -> bool:
    return any(m == "pmlum_jax.cli" or m.startswith("pmlum_jax.cli.") for m in modules)


def _imports_argparse(modules) -> bool:
    return any(m == "argparse" or m.startswith("argparse.") for m in modules)


def _library_files():
    return [p for p in sorted(PKG.rglob("*.py")) if CLI not in p.parents]


def test_the_checker_sees_every_form_of_importing_the_cli():
    flagged = [
        "import pmlum_jax.cli",
        "import pmlum_jax.cli.sweep as s",
        "from pmlum_jax.cli import main",
        "from pmlum_jax import cli",
        "from pmlum_jax.cli.simulate import add_case_options",
        "from .cli import read_params",
        "from . import cli",
        "from .cli.tune import cmd_tune",
        "def f():\n    from .cli import UserError, _new_out_dir\n",
    ]
    for src in flagged:
        assert _imports_cli(imported_modules(src, "pmlum_jax")), src
    assert _imports_cli(imported_modules("from .. import cli", "pmlum_jax.sub"))
    assert _imports_cli(imported_modules("from ..cli import main", "pmlum_jax.sub"))
    for src in (
        "from . import client",
        "from .climate import x",
        "import click",
        "from .sweep import cli_x",
        "from .errors import UserError",
    ):
        assert not _imports_cli(imported_modules(src, "pmlum_jax")), src
    assert _imports_argparse(imported_modules("import argparse", "pmlum_jax"))
    assert _imports_argparse(imported_modules("from argparse import ArgumentParser", "pmlum_jax"))
    assert not _imports_argparse(imported_modules("from .cli import argparse_like", "pmlum_jax"))


def test_no_library_module_imports_the_cli():
    files = [p for p in _library_files() if p not in ENTRY_POINTS]
    assert PKG / "sweep" / "run.py" in files and PKG / "__init__.py" in files
    bad = [str(p.relative_to(PKG.parent)) for p in files if _imports_cli(imported_modules(p.read_text(), _package(p)))]
    assert not bad, f"library modules importing pmlum_jax.cli: {bad}"


def test_argparse_is_imported_only_under_cli():
    bad = [
        str(p.relative_to(PKG.parent))
        for p in _library_files()
        if _imports_argparse(imported_modules(p.read_text(), _package(p)))
    ]
    assert not bad, f"argparse imported outside pmlum_jax/cli/: {bad}"
    assert any(_imports_argparse(imported_modules(p.read_text(), _package(p))) for p in CLI.glob("*.py"))


@pytest.mark.parametrize("module", ["pmlum_jax", "pmlum_jax.cli"])
def test_python_dash_m_runs_the_cli(module):
    r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: pmlum ") and "simulate" in r.stdout and "tune" in r.stdout
