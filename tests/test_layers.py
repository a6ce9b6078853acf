"""The layer rules of ARCHITECTURE.md, checked by importing the core with Qt blocked."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import fringescan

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
