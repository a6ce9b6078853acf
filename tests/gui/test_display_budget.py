"""How many points the 3D view draws: chosen by the OpenGL renderer, overridable by name."""

from __future__ import annotations

import logging

import pytest


def test_software_renderers_are_recognised():
    from fringescan.app.viewport import renderer_is_software

    llvmpipe = "OpenGL vendor string:  Mesa\nOpenGL renderer string:  llvmpipe (LLVM 15.0.6)\n"
    assert renderer_is_software(llvmpipe)
    assert renderer_is_software("OpenGL renderer string: Microsoft Basic Render Driver")
    assert not renderer_is_software("OpenGL renderer string: NVIDIA H100 PCIe/PCIe/SSE2")
    assert not renderer_is_software("OpenGL renderer string: AMD Radeon RX 7900 (radeonsi)")
    assert renderer_is_software("")  # nothing reported: assume the slow case


def test_the_budget_follows_the_renderer_and_the_environment(monkeypatch, caplog):
    from fringescan.app import viewport

    monkeypatch.delenv("FRINGESCAN_DISPLAY_POINTS", raising=False)
    monkeypatch.setattr(viewport, "_BUDGET", {})
    assert viewport.display_budget() == viewport.DISPLAY_BUDGET  # before a frame: software
    monkeypatch.setattr(viewport, "_BUDGET", {"points": viewport.GPU_DISPLAY_BUDGET})
    assert viewport.display_budget() == viewport.GPU_DISPLAY_BUDGET
    monkeypatch.setenv("FRINGESCAN_DISPLAY_POINTS", "250000")
    assert viewport.display_budget() == 250_000
    monkeypatch.setenv("FRINGESCAN_DISPLAY_POINTS", "lots")
    with caplog.at_level(logging.WARNING):
        assert viewport.display_budget() == viewport.GPU_DISPLAY_BUDGET
    assert "FRINGESCAN_DISPLAY_POINTS='lots'" in caplog.text


@pytest.mark.usefixtures("qtbot")
def test_a_viewport_under_xvfb_keeps_the_software_budget(qtbot, monkeypatch):
    from fringescan.app import viewport

    monkeypatch.delenv("FRINGESCAN_DISPLAY_POINTS", raising=False)
    monkeypatch.setattr(viewport, "_BUDGET", {})
    vp = viewport.Viewport()
    qtbot.addWidget(vp)
    vp.resize(400, 300)
    vp.show()
    vp.ensure_interactor()
    qtbot.waitUntil(lambda: vp.warmed, timeout=20000)
    caps = str(vp.plotter.ren_win.ReportCapabilities())
    assert viewport.renderer_is_software(caps), caps  # Xvfb has no GPU: llvmpipe
    assert viewport.display_budget() == viewport.DISPLAY_BUDGET
    vp.close_interactor()
