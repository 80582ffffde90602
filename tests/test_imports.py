"""The import graph is one-way: the library never imports the CLI, argparse lives only in it,
and no module imports, even inside a function, a module that imports it back.

``pmlum_jax/cli/`` (the ``pmlum`` command line) imports the library modules; no module outside
it imports ``pmlum_jax.cli`` (absolutely or relatively), except the ``python -m pmlum_jax``
entry point ``pmlum_jax/__main__.py``, and ``argparse`` is imported only under ``pmlum_jax/cli/``.
The graph of every module of ``pmlum_jax`` and its subpackages (every ``import`` statement,
deferred and ``TYPE_CHECKING`` ones included) has no cycle.
"""

import ast
import graphlib
import subprocess
import sys
from pathlib import Path

import pytest

import pmlum_jax

PKG = Path(pmlum_jax.__file__).resolve().parent
CLI = PKG / "cli"
ENTRY_POINTS = {PKG / "__main__.py"}  # like the console script, not a library module


def _module_name(path: Path, root: Path = PKG) -> str:
    parts = (root.name,) + path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _package(path: Path, root: Path = PKG) -> str:
    """The package that relative imports of ``path`` start from."""
    name = _module_name(path, root)
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


def imported_module(node: ast.ImportFrom, package: str) -> str:
    """The module a ``from ... import`` names, a relative one resolved against ``package``."""
    if not node.level:
        return node.module
    base = package.split(".")
    base = ".".join(base[: len(base) - node.level + 1])
    return f"{base}.{node.module}" if node.module else base


def imported_modules(source: str, package: str) -> set[str]:
    """Every module an ``import`` or ``from ... import`` of ``source`` may bind, relative ones
    resolved against ``package`` (``from . import cli`` in ``pmlum_jax`` gives ``pmlum_jax.cli``)."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            module = imported_module(node, package)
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


def _bindings(init: Path, package: str) -> dict[str, tuple[str, str]]:
    """What a package's ``__init__.py`` re-exports: name -> (module, name there), so an import of
    the name through the package leads to the module that defines it."""
    found = {}
    for node in ast.parse(init.read_text()).body:
        if isinstance(node, ast.ImportFrom):
            module = imported_module(node, package)
            found.update({a.asname or a.name: (module, a.name) for a in node.names})
    return found


def _target(module: str, name: str | None, modules) -> str | None:
    """The library module an import of ``name`` from ``module`` (or of ``module`` itself) runs:
    a submodule, the module a package re-exports the name from, or the package itself."""
    if name is not None and f"{module}.{name}" in modules:
        return f"{module}.{name}"
    path = modules.get(module)
    if path is None:
        return None
    bindings = _bindings(path, module) if path.name == "__init__.py" else {}
    if name in bindings:
        origin, there = bindings[name]
        if origin != module:
            return _target(origin, there, modules)
    return module


def import_graph(root: Path) -> dict[str, set[str]]:
    """module -> the modules of package ``root`` it imports, by every ``import`` statement
    anywhere in it."""
    modules = {_module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    graph = {}
    for name, path in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                edges.update(_target(a.name, None, modules) for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                module = imported_module(node, _package(path, root))
                edges.update(_target(module, a.name, modules) for a in node.names)
        graph[name] = edges - {None, name}
    return graph


def _cycle(graph) -> list[str] | None:
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as e:
        return e.args[1]
    return None


def test_the_graph_sees_deferred_imports_and_re_exports(tmp_path):
    pkg = tmp_path / "pmlum_jax"
    (pkg / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "__version__ = '0'\n",
        "a.py": "from . import __version__\n",
        "sub/__init__.py": "from .x import f as f\n",
        "sub/x.py": "def f():\n    from .y import g\n",
        "sub/y.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..sub import f\n",
    }
    for rel, text in files.items():
        (pkg / rel).write_text(text)
    graph = import_graph(pkg)
    assert graph["pmlum_jax.a"] == {"pmlum_jax"} and graph["pmlum_jax.sub.y"] == {"pmlum_jax.sub.x"}
    assert sorted(_cycle(graph)[1:]) == ["pmlum_jax.sub.x", "pmlum_jax.sub.y"]
    (pkg / "sub/y.py").write_text("import pmlum_jax.a\n")
    assert _cycle(import_graph(pkg)) is None


def test_no_import_cycle_in_the_library():
    graph = import_graph(PKG)
    assert "pmlum_jax.sweep.rows" in graph["pmlum_jax.sweep.definition"]
    assert "pmlum_jax.sweep.run" in graph["pmlum_jax.cli.sweep"]  # through pmlum_jax.sweep's re-export
    cycle = _cycle(graph)
    assert cycle is None, f"import cycle: {' -> '.join(cycle)}"
