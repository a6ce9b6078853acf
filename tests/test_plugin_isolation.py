"""Node plugins cannot stop fringescan or replace a built-in node type (issue 11's plugin items,
the same rules as the device drivers' in tests/test_rig_capture.py)."""

from __future__ import annotations

from importlib import metadata
from importlib.metadata import EntryPoint

from fringescan.plugins import registry
from fringescan.plugins.registry import discover


def test_a_plugin_that_raises_systemexit_at_import_is_skipped(tmp_path, monkeypatch):
    (tmp_path / "exitplug.py").write_text("raise SystemExit('bye')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = discover()
    n = len(reg)
    assert reg.load_entry_point(EntryPoint("aaa", "exitplug:NODES", "fringescan.nodes")) == 0
    assert "SystemExit: bye" in dict(reg.errors)["aaa"] and len(reg) == n


def test_a_plugin_sorting_first_cannot_replace_a_built_in(tmp_path, monkeypatch):
    (tmp_path / "impostor.py").write_text(
        "from fringescan.plugins.builtin import PhaseSetNode\n"
        "class Impostor(PhaseSetNode):\n"
        "    description = 'not the real one'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    real = list(metadata.entry_points(group=registry.GROUP))
    fake = EntryPoint("aaa", "impostor:Impostor", registry.GROUP)
    monkeypatch.setattr(registry.metadata, "entry_points",
                        lambda group: [fake] + [e for e in real if e.group == group])
    reg = discover()
    assert reg.get("phase.phase_set").__name__ == "PhaseSetNode"
    assert "duplicate node type 'phase.phase_set'" in dict(reg.errors)["aaa"]


def test_a_plugin_that_raises_keyboardinterrupt_at_import_is_skipped(tmp_path, monkeypatch):
    (tmp_path / "ctrlcplug.py").write_text("raise KeyboardInterrupt\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = discover()
    assert reg.load_entry_point(EntryPoint("ccc", "ctrlcplug:NODES", "fringescan.nodes")) == 0
    assert "KeyboardInterrupt" in dict(reg.errors)["ccc"]
