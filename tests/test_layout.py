"""A layout rule of bsm_ml: no module uses another module's private names, neither by import
(``from .x import _name``, relative or absolute) nor as an attribute (``x._name``, where x is
a name imported from another bsm_ml module: a module, class or function, whose private
attributes are private too).

The check reads the source with ``ast`` (nothing is imported), so it also covers lazy imports.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bsm_ml"


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    """The absolute name of ``from <node.module> import ...`` inside ``module``."""
    if not node.level:
        return node.module or ""
    base = module.split(".")
    base = base[: len(base) - node.level + (1 if is_package else 0)]
    return ".".join(base + ([node.module] if node.module else []))


def private_uses(path: Path, module: str) -> list:
    """(line, text) of every use of another bsm_ml module's private name in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    is_package = path.name == "__init__.py"
    out, modules = [], set()          # local names bound to bsm_ml modules
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            source = _resolve(module, node, is_package)
            if not source.startswith("bsm_ml"):
                continue
            for alias in node.names:
                if _private(alias.name) and source != module:
                    out.append((node.lineno, f"from {source} import {alias.name}"))
                if not _private(alias.name):
                    modules.add(alias.asname or alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("bsm_ml"):
                    modules.add((alias.asname or alias.name).split(".")[0])
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and _private(node.attr)
                and isinstance(node.value, ast.Name) and node.value.id in modules):
            out.append((node.lineno, f"{node.value.id}.{node.attr}"))
    return out


def test_the_checker_sees_private_imports(tmp_path):
    """The checker itself: it flags a relative and an absolute private import and a private
    attribute of an imported module, and not a module's own private names."""
    pkg = tmp_path / "bsm_ml" / "stage"
    pkg.mkdir(parents=True)
    src = pkg / "mod.py"
    src.write_text("from .other import _hidden, public\nfrom bsm_ml.x import _y\n"
                   "from . import other\nimport bsm_ml.calibrate as cal\n"
                   "def f():\n    return other._z + cal._w + public._attr\n"
                   "_own = 1\nprint(_own)\n")
    global PACKAGE
    saved, PACKAGE = PACKAGE, tmp_path / "bsm_ml"
    try:
        found = [text for _, text in private_uses(src, _module_name(src))]
    finally:
        PACKAGE = saved
    assert "from bsm_ml.stage.other import _hidden" in found
    assert "from bsm_ml.x import _y" in found
    assert {"other._z", "cal._w", "public._attr"} <= set(found)
    assert len(found) == 5                      # the module's own _own is not flagged


#: The library and the repository's scripts, which use the library as any user would.
SOURCES = sorted(p for d in (PACKAGE, PACKAGE.parent / "benchmarks", PACKAGE.parent / "training")
                 for p in d.rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE.parent)))
def test_no_private_names_across_modules(path):
    uses = private_uses(path, _module_name(path))
    assert not uses, f"{path.relative_to(PACKAGE.parent)} uses private names of other modules: " \
        + "; ".join(f"line {n}: {t}" for n, t in uses)


def test_no_function_shadows_its_module():
    """``bsm_ml.<package>.<name>`` is the module <name>.py, never a function or class of the
    package namespace with the module's name (``import bsm_ml.metadetect.run as m`` once gave
    the function)."""
    import importlib
    import pkgutil
    import types

    shadowed = []
    for info in pkgutil.walk_packages([str(PACKAGE)], "bsm_ml."):
        module = importlib.import_module(info.name)
        parent, _, name = info.name.rpartition(".")
        if not isinstance(getattr(importlib.import_module(parent), name), types.ModuleType):
            shadowed.append(info.name)
        del module
    assert not shadowed, f"names of the package namespace shadow these modules: {shadowed}"


def imported_modules(path: Path, module: str) -> set:
    """The absolute names of every module ``path`` imports (lazy imports too)."""
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            out.add(_resolve(module, node, path.name == "__init__.py"))
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return out


def test_the_import_checker_sees_relative_and_lazy_imports(tmp_path):
    src = tmp_path / "bsm_ml" / "stage" / "mod.py"
    src.parent.mkdir(parents=True)
    src.write_text("import argparse\nfrom .. import cli\ndef f():\n    from ..cli.train import x\n")
    global PACKAGE
    saved, PACKAGE = PACKAGE, tmp_path / "bsm_ml"
    try:
        found = imported_modules(src, _module_name(src))
    finally:
        PACKAGE = saved
    assert {"argparse", "bsm_ml", "bsm_ml.cli.train"} <= found


#: The library's modules outside the command-line layer bsm_ml/cli.
STAGES = sorted(p for p in PACKAGE.rglob("*.py") if "cli" not in p.relative_to(PACKAGE).parts)


@pytest.mark.parametrize("path", STAGES, ids=lambda p: str(p.relative_to(PACKAGE.parent)))
def test_command_line_glue_only_in_the_cli_package(path):
    """Argument parsing lives in bsm_ml/cli alone, and no stage imports it (data flows one way:
    the command line calls the library, never the reverse)."""
    tree = ast.parse(path.read_text(), str(path))
    names = imported_modules(path, _module_name(path))
    cli = sorted(n for n in names if n == "bsm_ml.cli" or n.startswith("bsm_ml.cli."))
    cli += [f"from bsm_ml import {a.name}" for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and _resolve(
                _module_name(path), node, path.name == "__init__.py") == "bsm_ml"
            for a in node.names if a.name == "cli"]
    assert "argparse" not in names, f"{path.relative_to(PACKAGE.parent)} imports argparse"
    assert not cli, f"{path.relative_to(PACKAGE.parent)} imports the CLI: {cli}"


def test_every_verb_lives_in_the_cli_package():
    from bsm_ml.cli import COMMANDS

    assert all(module.startswith("bsm_ml.cli.") for module, _ in COMMANDS.values())
