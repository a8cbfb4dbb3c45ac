"""The house: which package may import which (DESIGN.md, "The house"), read from every module's own imports."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "drivers", "estimation", "sim", "refscan")

# (importer prefix, imported prefix) pairs that must not occur. A prefix matches a module and everything in it.
FORBIDDEN = (
    ("estimation", "app"), ("estimation", "drivers"), ("estimation", "sim"),
    ("drivers", "app"), ("drivers", "estimation"), ("drivers", "sim"),
    ("sim", "app"), ("sim", "drivers"),
    ("app.gui", "drivers"), ("app.gui", "sim"), ("app.gui", "app.cli"),
    ("app.session", "app.acquisition"), ("app.session", "app.methods"), ("app.session", "app.quality"),
    ("app.methods", "app.acquisition"), ("app.methods", "app.quality"),
    ("app.acquisition", "app.methods"), ("app.acquisition", "app.quality"),
    ("app.session", "app.cli"), ("app.acquisition", "app.cli"), ("app.methods", "app.cli"), ("app.quality", "app.cli"),
    # refscan is the public API over the program: it imports the others; none of them imports it
    ("app", "refscan"), ("drivers", "refscan"), ("estimation", "refscan"), ("sim", "refscan"),
    ("refscan", "app.gui"), ("refscan", "app.cli"), ("refscan", "drivers"),
)
# sim sees only estimation's geometry and reflectance model.
SIM_MAY_IMPORT = ("estimation.core",)
# Only the command line starts the GUI.
GUI_IMPORTERS = ("app.cli", "app.gui")
# A function-level import must say why it is lazy: a heavy optional dependency (Qt, Dask).
LAZY_MARK = "lazy:"


@dataclass(frozen=True)
class Import:
    """One imported module, where it is imported and whether inside a function."""

    importer: str
    module: str
    line: int
    lazy: bool
    comment: str


def module_name(path: Path, root: Path = ROOT) -> str:
    """'app/methods/pipeline.py' -> 'app.methods.pipeline' ('__init__' dropped)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_package(path: Path) -> bool:
    """True for a package's __init__.py."""
    return path.name == "__init__.py"


def imports_of(path: Path, known: set[str], root: Path = ROOT) -> list[Import]:
    """Every module a file imports (`from pkg import mod` counts as pkg.mod when that is a known module)."""
    source = path.read_text(encoding="utf-8")
    lines = source.splitlines()
    tree = ast.parse(source, filename=str(path))
    name = module_name(path, root)
    base = name if is_package(path) else name.rpartition(".")[0]
    lazy_nodes = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                  for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                up = base.split(".")[: len(base.split(".")) - (node.level - 1)]
                mod = ".".join([*up, mod] if mod else up)
            targets = list(dict.fromkeys(f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod
                                         for a in node.names))
        else:
            continue
        here = lines[node.lineno - 1]
        above = lines[node.lineno - 2] if node.lineno > 1 else ""
        comment = " ".join(s.partition("#")[2] for s in (above, here) if "#" in s)
        for t in targets:
            out.append(Import(name, t, node.lineno, id(node) in lazy_nodes, comment))
    return out


def project_files(root: Path = ROOT) -> list[Path]:
    """Every Python file of the top-level packages."""
    return sorted(p for pkg in PACKAGES for p in (root / pkg).rglob("*.py"))


def within(module: str, prefix: str) -> bool:
    """True if module is prefix or inside it."""
    return module == prefix or module.startswith(prefix + ".")


def violations(files: list[Path], root: Path = ROOT) -> list[str]:
    """Each import that breaks the house rules, as 'file:line: importer imports module (rule)'."""
    known = {module_name(p, root) for p in files}
    bad = []
    for path in files:
        for imp in imports_of(path, known, root):
            where = f"{path.relative_to(root)}:{imp.line}: {imp.importer} imports {imp.module}"
            for importer, imported in FORBIDDEN:
                if within(imp.importer, importer) and within(imp.module, imported):
                    bad.append(f"{where} ({importer} must not import {imported})")
            if (within(imp.importer, "sim") and within(imp.module, "estimation") and imp.module != "estimation"
                    and not any(within(imp.module, ok) for ok in SIM_MAY_IMPORT)):
                bad.append(f"{where} (sim imports only {', '.join(SIM_MAY_IMPORT)})")
            if within(imp.module, "app.gui") and not any(within(imp.importer, ok) for ok in GUI_IMPORTERS):
                bad.append(f"{where} (only {' and '.join(GUI_IMPORTERS)} import the GUI)")
            if imp.lazy and LAZY_MARK not in imp.comment:
                bad.append(f"{where} (an import inside a function needs a '# {LAZY_MARK} why' comment)")
    return sorted(set(bad))


def test_every_import_points_the_way_the_house_allows():
    assert violations(project_files()) == []


def test_the_checker_sees_every_package():
    names = {module_name(p) for p in project_files()}
    for expected in ("app.session.store", "app.acquisition.run", "app.methods.pipeline", "app.quality.report",
                     "app.cli.main", "app.gui.controller", "estimation.core.rig", "sim.render", "drivers.lamp_bank",
                     "refscan"):
        assert expected in names


@pytest.mark.parametrize(("where", "code", "rule"), [
    ("estimation/core/extra.py", "from app.session.store import Session\n", "estimation must not import app"),
    ("drivers/extra.py", "import estimation.core.rig\n", "drivers must not import estimation"),
    ("sim/extra.py", "from estimation.local import LocalConfig\n", "sim imports only estimation.core"),
    ("app/gui/extra.py", "from drivers.errors import DeviceError\n", "app.gui must not import drivers"),
    ("app/gui/extra.py", "from sim import scenes\n", "app.gui must not import sim"),
    ("app/methods/extra.py", "from app.acquisition.run import acquire\n", "app.methods must not import "
                                                                            "app.acquisition"),
    ("app/quality/extra.py", "from app.gui import launch\n", "only app.cli and app.gui import the GUI"),
    ("app/methods/extra.py", "import refscan\n", "app must not import refscan"),
    ("app/quality/extra.py", "def f():\n    from app.methods import pipeline\n", "needs a '# lazy: why'"),
])
def test_a_forbidden_import_is_named(tmp_path, where, code, rule):
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
    for p in project_files():
        target = tmp_path / p.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(p.read_text(encoding="utf-8"), encoding="utf-8")
    extra = tmp_path / where
    extra.write_text(code, encoding="utf-8")
    found = violations(project_files(tmp_path), tmp_path)
    assert len(found) == 1 and rule in found[0] and found[0].startswith(where), found


def test_a_marked_lazy_import_passes(tmp_path):
    (tmp_path / "app").mkdir()
    f = tmp_path / "app" / "heavy.py"
    f.write_text("def f():\n    from PySide6 import QtCore  # lazy: Qt only when the GUI starts\n", encoding="utf-8")
    assert violations([f], tmp_path) == []
