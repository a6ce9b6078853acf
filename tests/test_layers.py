"""The layer rules of ARCHITECTURE.md, checked by importing the core with Qt blocked."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules(package: str) -> list[str]:
    mod = __import__(f"fringescan.{package}", fromlist=["_"])
    return [f"fringescan.{package}.{m.name}" for m in pkgutil.iter_modules(mod.__path__)
            if m.name != "__main__"]


def test_core_imports_with_qt_uninstalled():
    mods = _modules("processing") + _modules("devices") + _modules("plugins")
    code = (
        "import sys\n"
        # A None entry in sys.modules makes `import PySide6` raise ImportError, exactly as if
        # PySide6 were uninstalled.
        "for name in ('PySide6', 'pyvistaqt', 'qtpy', 'PyQt5', 'PyQt6'):\n"
        "    sys.modules[name] = None\n"
        f"for m in {mods!r}:\n"
        "    __import__(m)\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('PySide6', 'pyvistaqt')"
        " and sys.modules[m] is not None]\n"
        "print('OK', len(sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "OK" in out.stdout


def test_processing_does_not_import_open3d_at_import_time():
    code = (
        "import sys\n"
        f"for m in {_modules('processing')!r}:\n"
        "    __import__(m)\n"
        "print('open3d' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False", "processing/ must import open3d lazily, inside functions"


# What each layer may import from the project (ARCHITECTURE.md; resources/ is data).
# import-linter cannot check this layout (grimp needs top-level packages; ours are
# mapped under fringescan by package_dir), so the rule is checked here by walking
# every import statement.
ALLOWED = {
    "processing": {"processing", "resources"},
    "devices": {"processing", "devices", "resources"},
    "plugins": {"processing", "devices", "plugins", "resources"},
    "app": {"processing", "devices", "plugins", "app", "resources"},
    "resources": {"resources"},
}
QT = ("PySide6", "PyQt5", "PyQt6", "qtpy", "pyvistaqt")


def _imports(path: Path) -> list[tuple[int, str, bool]]:
    """(line, imported module, at module top level) for every import in a file."""
    import ast

    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module, id(node) in top))
    return out


def test_layers_import_only_downwards_and_never_qt_below_app():
    problems = []
    for layer, allowed in ALLOWED.items():
        for path in (ROOT / layer).rglob("*.py"):
            rel = path.relative_to(ROOT)
            for line, mod, _ in _imports(path):
                parts = mod.split(".")
                if parts[0] == "fringescan" and len(parts) > 1 and parts[1] in ALLOWED:
                    if parts[1] not in allowed:
                        problems.append(f"{rel}:{line} imports {mod} ({layer} may use {allowed})")
                if layer != "app" and parts[0] in QT:
                    problems.append(f"{rel}:{line} imports Qt ({mod}) below app/")
    assert not problems, "\n".join(problems)


def test_processing_imports_open3d_only_inside_functions():
    problems = [f"{p.relative_to(ROOT)}:{line}"
                for p in (ROOT / "processing").rglob("*.py")
                for line, mod, top in _imports(p) if mod.split(".")[0] == "open3d" and top]
    assert not problems, problems


def test_no_qt_import_statements_below_app():
    offenders = []
    for folder in ("processing", "devices", "plugins"):
        for path in (ROOT / folder).rglob("*.py"):
            for line in path.read_text(encoding="utf-8").splitlines():
                s = line.strip()
                if s.startswith(("import ", "from ")) and any(
                        q in s.split("#")[0] for q in ("PySide6", "PyQt", "qtpy", "pyvistaqt")):
                    offenders.append(f"{path.relative_to(ROOT)}: {s}")
    assert not offenders, offenders


def test_package_layout_is_one_distribution():
    # Everything is under the fringescan import package, mapped from the repository folders.
    import fringescan.processing

    assert Path(fringescan.processing.__file__).parent == ROOT / "processing"
    assert fringescan.__version__
