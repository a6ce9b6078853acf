"""The example third-party plugin, installed for real, shows up in the graph editor's palette.

``examples/fringescan-example-plugin`` declares one node type through the
``fringescan.nodes`` entry-point group. The test installs a copy of it with pip
(offline, no build isolation, into a temporary ``--target`` folder, so neither
the venv nor the repository is touched), then builds a ``GraphEditor`` with
the default registry in a subprocess whose ``PYTHONPATH`` holds that folder
(the running test process's ``importlib.metadata`` state stays as it was), and
lists the palette. The same subprocess without the folder must not list it,
so the test fails if discovery or the palette ignore the installed plugin. It
then adds the node to a graph behind a synthetic modulation source and runs
it, checking the mask against the plugin's documented rule.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PLUGIN_SRC = Path(__file__).resolve().parents[2] / "examples" / "fringescan-example-plugin"
NODE = "example.relative_modulation_mask"

# Runs in a fresh interpreter: the palette of a GraphEditor built with the default
# registry, and (when the example node is there) a graph run through the editor.
CHILD = r"""
import json, sys, time
import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication

app = QApplication([])
from fringescan.app.graph_editor import GraphEditor
from fringescan.plugins.graph import Node, Port

editor = GraphEditor()
palette = []
for i in range(editor.palette.topLevelItemCount()):
    top = editor.palette.topLevelItem(i)
    for j in range(top.childCount()):
        palette.append([top.text(0), top.child(j).data(0, Qt.UserRole)])
out = {"palette": palette, "errors": [list(e) for e in editor.registry.errors], "runs": {}}
case = json.loads(sys.argv[1])
if case["node"] in editor.palette_types():
    out["origin"] = editor.registry.origin(case["node"])

    class SyntheticModulation(Node):
        type_name = "test.synthetic_modulation"
        category = "test"
        description = "a fixed modulation map (test source)"
        outputs = (Port("modulation", "modulation"),)

        def run(self, inputs, params, progress):
            return {"modulation": np.array(case["modulation"], dtype=np.float64)}

    assert editor.registry.register(SyntheticModulation, origin="test")
    src = editor.add_node("test.synthetic_modulation")
    node = editor.add_node(case["node"])
    assert editor.connect_ports(f"{src}.modulation", f"{node}.modulation"), editor.last_message
    for fraction in case["fractions"]:
        ok, msg = editor.set_param(node, "fraction", fraction)
        assert ok, msg
        assert editor.run(), editor.last_message
        end = time.monotonic() + 60
        while editor.is_running and time.monotonic() < end:
            app.processEvents()
            time.sleep(0.005)
        assert not editor.is_running, "the graph run did not finish"
        mask = editor.last_results[node]["mask"]
        out["runs"][str(fraction)] = [str(mask.dtype), mask.tolist()]
print("RESULT:" + json.dumps(out))
"""

# The plugin's rule (its description and docstring): valid where the modulation is
# finite and >= fraction x the largest finite modulation. Here the largest is 10.0:
# fraction 0.4 -> threshold 4.0 keeps 10, 5 and 4.0 (equality counts) but not 3.9 or 1;
# fraction 1.0 keeps only the 10; NaN is never valid.
MODULATION = [[1.0, 5.0, 10.0], [float("nan"), 4.0, 3.9]]
EXPECTED = {"0.4": [[False, True, True], [False, True, False]],
            "1.0": [[False, False, True], [False, False, False]]}


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    """A folder holding the example plugin as pip installs it (module + dist-info)."""
    pytest.importorskip("setuptools", reason="building the example plugin needs setuptools")
    tmp = tmp_path_factory.mktemp("example_plugin")
    src = tmp / "src"
    # build from a copy: setuptools writes build/ and *.egg-info next to the sources
    shutil.copytree(PLUGIN_SRC, src,
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    site = tmp / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
         "--no-index", "--no-input", "--disable-pip-version-check", "--target",
         os.fspath(site), os.fspath(src)],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    eps = list(site.glob("fringescan_example_plugin-*.dist-info/entry_points.txt"))
    assert len(eps) == 1, sorted(p.name for p in site.iterdir())
    text = eps[0].read_text()
    assert "[fringescan.nodes]" in text and "fringescan_example_plugin:" in text, text
    return site


def _palette(extra_path: Path | None) -> dict:
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", QT_API="pyside6")
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if extra_path is not None:
        paths.insert(0, os.fspath(extra_path))
    env["PYTHONPATH"] = os.pathsep.join(paths)
    case = {"node": NODE, "modulation": MODULATION, "fractions": [0.4, 1.0]}
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(case)], env=env,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT:")]
    assert len(lines) == 1, proc.stdout[-3000:]
    return json.loads(lines[0][len("RESULT:"):])


def test_installed_example_plugin_is_in_the_palette_and_runs(plugin_site):
    with_plugin = _palette(plugin_site)
    without = _palette(None)
    names_with = [name for _, name in with_plugin["palette"]]
    names_without = [name for _, name in without["palette"]]

    # the palette is listed in both cases (the built-in nodes are there) ...
    assert "phase.phase_set" in names_with and "phase.phase_set" in names_without
    # ... and the example node exactly when the plugin is installed
    assert NODE in names_with
    assert NODE not in names_without
    assert set(names_with) - set(names_without) == {NODE}
    # grouped as a plugin: "<category> (plugin <entry point name>)"
    assert [cat for cat, name in with_plugin["palette"] if name == NODE] \
        == ["example (plugin example)"]
    assert with_plugin["origin"] == "example"
    assert with_plugin["errors"] == [] and without["errors"] == []

    # run through the editor's graph: source -> example node
    assert with_plugin["runs"] == {k: ["bool", v] for k, v in EXPECTED.items()}
