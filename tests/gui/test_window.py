"""The window driven as a user would: capture, process, view, export, save and reopen.

Timings are printed (run with ``-s``), never asserted: launch-to-window time
and the longest event-loop stall of each phase (capture, process and draw, a graph run
in the editor, stitch + mesh + draw), measured with a 10 ms timer
(:class:`fringescan.app.stall_meter.StallMeter`), with what the stall was made of: the
CPU each thread of the window's process used during it and the longest event-loop turn
(``benchmarks/bench_gui_stall.py --runs N`` prints the same over several runs).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from PySide6.QtCore import QSettings

from fringescan.app.stall_meter import StallMeter


@pytest.fixture
def settings(tmp_path):
    return QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat)


def _window(qtbot, settings):
    from fringescan.app.gui import MainWindow

    w = MainWindow(settings=settings)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    qtbot.waitUntil(lambda: w.viewport.plotter is not None, timeout=15000)
    qtbot.waitUntil(lambda: w.viewport.warmed, timeout=15000)
    # start-up ends when the editor has loaded the processing kernels (graph_editor.
    # preload_kernels: their loading holds the GIL, as the viewport's warm-up holds the GUI)
    from fringescan.app.graph_editor import kernels_preloaded

    qtbot.waitUntil(kernels_preloaded, timeout=60000)
    return w


@pytest.fixture
def window(qtbot, settings):
    w = _window(qtbot, settings)
    yield w
    w.close()


def test_launch_to_window_time():
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "fringescan.app", "--exit-when-shown"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    shown = time.perf_counter() - t0
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "window shown" in line
    # Whether VTK and open3d stayed out of the start-up path is what matters here.
    print(f"\nlaunch-to-window: {shown:.2f} s from process start ({line.strip()})")


def test_window_starts_without_open3d_or_vtk():
    code = ("import sys, os\n"
            "os.environ.setdefault('QT_API', 'pyside6')\n"
            "from PySide6.QtWidgets import QApplication\n"
            "app = QApplication([])\n"
            "from fringescan.app.gui import MainWindow\n"
            "w = MainWindow()\n"
            "print(sorted(m for m in ('open3d', 'vtk', 'pyvista', 'vtkmodules') "
            "if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


N_VIEWS = 12  # the thesis's sculpture protocol: a view every 30 degrees


@pytest.mark.slow
def test_turntable_session_to_textured_mesh_export_and_reopen(window, qtbot, tmp_path, shots,
                                                               settings):
    """A user's session: 12 views x 30 deg of the bunny on the virtual rig, captured,
    processed with the default graph, stitched and meshed from the session panel, the
    textured mesh seen in the viewport, exported, the project saved and reopened."""
    w = window
    panel = w.session_panel
    session = tmp_path / "bunny"
    panel.set_settings(panel.settings().__class__(object="bunny", protocol="demo",
                                                  views=N_VIEWS, step_deg=30.0))
    assert panel.rate.text() == "256 gray levels: 47 fps, 2.11 ms per frame (Table 4.1)"
    panel.folder.setText(str(session))
    meter = StallMeter()
    meter.start()
    with qtbot.waitSignal(panel.capture_finished, timeout=240000):
        panel.capture_button.click()
    meter.stop()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    print(f"\nlongest event-loop stall during a {N_VIEWS}-view capture: "
          f"{meter.report()} ({meter.ticks} ticks of 10 ms)")
    print(f"  {meter.details()}")
    assert panel.ring.states == dict.fromkeys(range(N_VIEWS), "captured")
    # the raw frame and its histogram: 10 ms exposure leaves the 14-bit camera unsaturated
    w.tabs.setCurrentIndex(1)
    panel.select_view(0)
    w.images.kind.setCurrentText("raw frame")
    w.images.frame.setValue(0)  # the white frame
    assert w.images.current is not None and w.images.current.shape == (1024, 1280)
    assert w.images.saturated == 0.0
    w.images.frame.setValue(8)  # a 128 px fringe of the captured view, with its histogram
    w.screenshot(shots / "session.png")
    w.tabs.setCurrentIndex(0)
    qtbot.wait(300)  # the tab's first frame is the switch's, not the processing's

    meter = StallMeter()
    meter.start()
    with qtbot.waitSignal(panel.process_finished, timeout=300000):
        panel.process_button.click()
    with qtbot.waitSignal(w.viewport.clouds_shown, timeout=60000):
        pass
    meter.stop()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    print(f"longest event-loop stall while processing {N_VIEWS} views and drawing their "
          f"clouds: {meter.report()}")
    print(f"  {meter.details()}")
    assert panel.ring.states == dict.fromkeys(range(N_VIEWS), "processed")
    names = [f"view_{i:03d}" for i in range(N_VIEWS)]
    assert w.viewport.actor_names() == names
    assert set(names) <= set(w.viewport.plotter.renderer.actors)
    # at most the display budget is drawn, every view thinned alike
    from fringescan.app.viewport import DISPLAY_BUDGET, display_budget

    shown = sum(w.viewport.dataset(n).n_points for n in names)
    # software OpenGL under Xvfb: the software budget (FRINGESCAN_DISPLAY_POINTS unset)
    assert display_budget() == DISPLAY_BUDGET
    assert 0.5 * DISPLAY_BUDGET < shown <= DISPLAY_BUDGET
    cloud = w.viewport.dataset("view_000")
    assert cloud.n_points > 5000 and "intensity" in cloud.array_names
    # the clouds sit around the turntable axis (object frame of view 0): within the bunny's
    # extent of it, which is well under 300 mm on this rig
    c = np.array([0.0, 0.0, 1100.0])
    assert np.median(np.linalg.norm(np.asarray(cloud.points) - c, axis=1)) < 300
    text = w.viewport.pick(np.asarray(cloud.points[0]))
    assert text.startswith("view_000: x ") and "intensity" in text
    w.viewport.set_standard_view("isometric")
    w.viewport.reset_view()
    w.viewport.screenshot(shots / "viewport.png")
    w.screenshot(shots / "window_viewport.png")

    # maps of the processed view, a profile and its spectrum
    w.tabs.setCurrentIndex(1)
    panel.select_view(0)
    w.images.kind.setCurrentText("unwrapped phase")
    unwrapped = w.images.current
    assert unwrapped is not None and np.isfinite(unwrapped).any()
    # the profile along the longest valid run of the middle row
    row = 512
    ok = np.isfinite(unwrapped[row])
    runs, start = [], None
    for col, good in enumerate(np.append(ok, False)):
        if good and start is None:
            start = col
        elif not good and start is not None:
            runs.append((col - start, start, col - 1))
            start = None
    n, c0, c1 = max(runs)
    assert n > 100
    w.images.kind.setCurrentText("wrapped phase")
    w.images.set_profile((float(c0), float(row)), (float(c1), float(row)))
    f, a = w.images.spectrum
    # A wrapped phase is a sawtooth whose fundamental is the fringe frequency along the
    # line, |dPhi/du| / (2 pi); the unwrapped phase of the same view gives its local range.
    slope = np.abs(np.diff(unwrapped[row, c0:c1 + 1])) / (2 * np.pi)
    lo, hi = np.percentile(slope, [5, 95])
    bin_width = f[1]  # 1 / n: the spectrum's resolution
    peak = f[1 + int(np.argmax(a[1:]))]
    assert lo - bin_width <= peak <= hi + bin_width, (peak, lo, hi)
    w.screenshot(shots / "images.png")
    # the default graph, run from the editor's button on the open session's selected view
    w.tabs.setCurrentIndex(2)
    qtbot.wait(300)  # as a user clicks the tab, then Run
    meter = StallMeter()
    meter.start()
    with qtbot.waitSignal(w.editor.run_finished, timeout=60000):
        w.editor.run_button.click()
    meter.stop()
    print(f"longest event-loop stall during a graph run in the editor (worker thread): "
          f"{meter.report()}")
    print(f"  {meter.details()}")
    qtbot.waitUntil(lambda: not w.editor.is_running, timeout=5000)
    assert all(w.editor.node_state(n)[0] == "done" for n in w.editor.graph.node_ids)
    assert "graph_result" in w.viewport.actor_names()
    # the same view, frames and graph as the panel's processing: the same points as its PLY
    from fringescan.processing.session import read_ply

    ply = read_ply(session / "view_000" / "results" / "points.ply")
    shown_pts = np.asarray(w.viewport.dataset("graph_result").points)
    every = int(np.ceil(len(ply["x"]) / (display_budget() // 4)))  # drawn thinned
    ply_pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1)[::every]
    assert len(shown_pts) == len(ply_pts)
    # placed by the turntable like the view clouds: view 0 is at angle 0, so unchanged
    # (PLY coordinates are float32: 1e-3 mm at 1100 mm)
    assert np.allclose(shown_pts, ply_pts, atol=1e-3)
    w.editor.fit_view()
    w.screenshot(shots / "window_graph.png")
    w.viewport.remove("graph_result")

    # stitch + mesh from the panel: the textured mesh in the viewport
    w.tabs.setCurrentIndex(0)
    qtbot.wait(300)  # the tab's first frame (and the removed cloud's) before Stitch + mesh
    meter = StallMeter()
    meter.start()
    with qtbot.waitSignal(panel.model_finished, timeout=400000) as blocker:
        panel.model_button.click()
    with qtbot.waitSignal(w.viewport.model_shown, timeout=60000):
        pass
    meter.stop()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    print(f"longest event-loop stall during stitch + mesh + texture of {N_VIEWS} views and "
          f"drawing the textured mesh: {meter.report()}")
    print(f"  {meter.details()}")
    result = blocker.args[0]
    reg = result["registration"]
    assert reg["views"] == list(range(N_VIEWS)) and result["rescan"] == []
    assert all(d["merged"] for d in reg["diagnostics"])
    assert result["mesh"]["watertight"]
    print(f"model: {result['mesh']['triangles']} triangles; loop closure "
          f"{reg['loop_closure_deg']:.4f} deg / {reg['loop_closure_mm']:.4f} mm")
    actor = w.viewport.plotter.renderer.actors["model"]
    assert actor.texture is not None and actor.GetVisibility()
    assert not w.viewport.plotter.renderer.actors["view_000"].GetVisibility()
    model = w.viewport.dataset("model")
    assert model.n_cells <= 50000 and model.active_texture_coordinates is not None
    _check_model_against_the_rig(model, w.viewport._mesh_style["model"]["texture"], session)
    w.viewport.set_standard_view("isometric")
    w.viewport.reset_view()
    w.viewport.screenshot(shots / "viewport_model.png")
    # a vertical cut through the middle of the model: it crosses the closed surface, so the
    # section chains into at least one closed profile no wider than the model itself
    lo, hi = np.asarray(model.bounds).reshape(3, 2).T
    mid = 0.5 * (lo[0] + hi[0])
    tool = w.section_tool
    tool.set_enabled(True)
    tool.set_plane("x", float(mid))
    qtbot.waitUntil(lambda: tool.section() is not None and tool.section().length_mm() > 0,
                    timeout=10000)
    sec = tool.sections()["model"]
    pts = np.asarray(sec.points).reshape(-1, 3)
    assert np.allclose(pts[:, 0], mid, atol=1e-6)
    assert np.all(pts[:, 1:] >= lo[1:] - 1e-6) and np.all(pts[:, 1:] <= hi[1:] + 1e-6)
    assert "section" in w.viewport.plotter.renderer.actors
    assert "section" not in w.viewport.actor_names()
    w.viewport.set_standard_view("side")
    w.screenshot(shots / "window_model.png")
    tool.set_enabled(False)

    # export the mesh as a user would: STL for CAD, OBJ with its texture
    for name, texture in (("bunny.stl", 0), ("bunny.obj", 1024)):
        with qtbot.waitSignal(panel.export_finished, timeout=400000) as blocker:
            assert panel.export_mesh(tmp_path / name, texture_px=texture)
        qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
        assert blocker.args[0][0] == str(tmp_path / name)
    import trimesh

    stl = trimesh.load(tmp_path / "bunny.stl")  # float32 coordinates: a few vertices merge
    assert len(stl.faces) == result["mesh"]["triangles"]
    assert abs(stl.area - result["mesh"]["area_mm2"]) < 1e-4 * result["mesh"]["area_mm2"]
    assert (tmp_path / "bunny.png").is_file() and (tmp_path / "bunny.obj.json").is_file()
    out = w.viewport.export("view_000", tmp_path / "view_000.ply")
    import pyvista as pv

    assert pv.read(out).n_points == cloud.n_points

    # save the project, reopen it in a new window, find the same state
    proj = w.save_project(tmp_path / "p.fsproj")
    before = w.project().to_dict()
    assert settings.value("recent_projects")[0] == str(proj.resolve())
    w.close()
    w2 = _window(qtbot, settings)
    try:
        with qtbot.waitSignal(w2.viewport.model_shown, timeout=60000):
            w2.open_project(proj)
        qtbot.waitUntil(lambda: not w2.viewport.is_loading, timeout=60000)
        assert w2.project().to_dict() == before
        # the mesh, the views and (where some surface is filled, not measured) its overlay
        shown = w2.viewport.actor_names()
        assert [n for n in shown if n != "model_filled"] == sorted([*names, "model"])
        assert w2.session_panel.ring.states == dict.fromkeys(range(N_VIEWS), "processed")
        assert w2.recent.paths()[0] == str(proj.resolve())
    finally:
        w2.close()


def _check_model_against_the_rig(model, texture_image, session):
    """The textured viewing mesh against the virtual rig's ground truth, and its texture.

    Geometry: the rig's true surface seen from view 0 (camera frame = the model's object
    frame), every 8th pixel, must lie within 1 mm of the mesh for 99 % of the points, the
    bound the core's fused-mesh test derives (Poisson cell 0.73 mm). Decimating 330k to
    50k triangles lengthens the edges about sqrt(6.6) = 2.6 times, to about 2 mm; a flat
    triangle of edge h departs from a surface of radius r by h^2 / (8 r), 0.1 mm at the
    bunny's 5 mm ears, well inside that bound.
    Texture: the atlas sampled at each vertex's UV (OBJ convention, v up: row
    (1 - v) H) must give the colour the full mesh carries at that place (its nearest
    vertex, 0.7 mm away at most): the fringe background varies over a few mm, so the
    median difference stays under 2 % of full scale (times the model's colour gain, one
    factor on every colour), while a flipped or shifted atlas reads another part of the
    surface.
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    from fringescan.devices.virtual import RigConfig, VirtualRig
    from fringescan.processing.session import Session

    dev = Session.open(session).manifest["device"]
    rig = VirtualRig(dev["object"], RigConfig.from_dict(dev["config"]))
    rig.set_turntable(0.0)
    gt = rig.ground_truth()
    seen = gt.points[::8, ::8][gt.mask[::8, ::8]]
    faces = np.asarray(model.faces).reshape(-1, 4)[:, 1:]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(model.points, dtype=np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(seen.astype(np.float32))).numpy()
    print(f"textured model vs the rig's surface: {np.mean(d < 1.0):.4f} within 1 mm, "
          f"median {np.median(d):.3f} mm")
    assert np.mean(d < 1.0) >= 0.99

    full = o3d.io.read_triangle_mesh(str(session / "model" / "mesh.ply"))
    fv, fc = np.asarray(full.vertices), np.asarray(full.vertex_colors)
    uv = np.asarray(model.active_texture_coordinates)
    img = np.asarray(texture_image.to_array() if hasattr(texture_image, "to_array")
                     else texture_image)
    h, wd = img.shape[:2]
    cols = np.clip((uv[:, 0] * wd).astype(int), 0, wd - 1)
    rows = np.clip(((1.0 - uv[:, 1]) * h).astype(int), 0, h - 1)
    sampled = img[rows, cols, 0] / 255.0
    _, j = cKDTree(fv).query(np.asarray(model.points))
    diff = np.abs(sampled - fc[j, 0])
    flipped = np.abs(img[np.clip((uv[:, 1] * h).astype(int), 0, h - 1), cols, 0] / 255.0
                     - fc[j, 0])
    gain = json.loads((session / "model" / "mesh.json").read_text())["colour_gain"]
    print(f"texture vs vertex colours: median |diff| {np.median(diff):.4f} "
          f"(v flipped: {np.median(flipped):.4f}; colour gain {gain:.2f})")
    assert np.median(diff) < 0.02 * gain


def test_rescan_reproduces_the_view_and_cancel_keeps_frames(window, qtbot, tmp_path):
    from fringescan.processing.session import Session, read_image

    panel = window.session_panel
    panel.set_settings(panel.settings().__class__(object="sphere", protocol="demo", views=2,
                                                  step_deg=180.0))
    panel.folder.setText(str(tmp_path / "s"))
    # cancel during the first view: finished frames stay, the view stays missing
    failed = []
    panel.work_failed.connect(failed.append)
    assert panel.capture()
    qtbot.waitUntil(lambda: panel.progress.value() > 0, timeout=20000)
    panel.cancel()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=20000)
    assert failed == ["capture cancelled"]
    s = Session.open(tmp_path / "s")
    assert s.missing_frames()  # not complete
    # resume completes it
    with qtbot.waitSignal(panel.capture_finished, timeout=60000):
        panel.capture()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    assert panel.ring.states == {0: "captured", 1: "captured"}
    first = read_image(Session.open(tmp_path / "s").frame_path(1, 5))
    # rescan view 1: the per-frame seeds make the new frames identical
    panel.select_view(1)
    with qtbot.waitSignal(panel.capture_finished, timeout=60000):
        panel.rescan_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=5000)
    again = read_image(Session.open(tmp_path / "s").frame_path(1, 5))
    assert np.array_equal(first, again)
    assert panel.ring.states[1] == "captured"



def test_worker_process_that_cannot_start_is_reported(window, qtbot, tmp_path, monkeypatch):
    """When the OS refuses the worker process (out of memory or process slots), the panel
    says so, keeps the session as it was and is ready again, instead of staying busy."""
    from multiprocessing.context import SpawnProcess

    def refuse(self):
        raise OSError(12, "Cannot allocate memory")

    panel = window.session_panel
    panel.set_settings(panel.settings().__class__(object="sphere", protocol="demo", views=2,
                                                  step_deg=180.0))
    panel.folder.setText(str(tmp_path / "s"))
    monkeypatch.setattr(SpawnProcess, "start", refuse)
    failed = []
    panel.work_failed.connect(failed.append)
    assert panel.capture()
    qtbot.waitUntil(lambda: not panel.is_busy, timeout=10000)
    assert failed == ["could not start the capture process: [Errno 12] Cannot allocate memory"]
    assert "Cannot allocate memory" in panel.status.text()
    assert panel.capture_button.isEnabled() and not panel.cancel_button.isEnabled()

def test_viewport_shows_meshes_with_scalars_and_texture(window, shots):
    import pyvista as pv

    vp = window.viewport
    sphere = pv.Sphere(radius=50.0, center=(-120.0, 0, 1100), theta_resolution=60,
                       phi_resolution=60)
    # a deviation map in mm, as a stitched mesh compared with its CAD would carry
    sphere["deviation"] = 0.05 * np.asarray(sphere.points)[:, 1] / 50.0
    vp.show_mesh(sphere, name="deviation_mesh", scalars="deviation")
    assert "deviation_mesh" in vp.plotter.renderer.actors
    from fringescan.app.viewport import scale_bar_title

    assert scale_bar_title("deviation", "mm") in vp.plotter.scalar_bars  # on two lines
    with pytest.raises(ValueError, match="no array 'uncertainty'"):
        vp.show_mesh(sphere, name="x", scalars="uncertainty")

    # the rig's bunny, textured with a checker image through planar texture coordinates
    from fringescan.devices.virtual import load_mesh

    o3 = load_mesh("bunny")
    v = np.asarray(o3.vertices)
    f = np.asarray(o3.triangles)
    bunny = pv.PolyData(v + [80.0, 0, 1100.0], np.hstack([np.full((len(f), 1), 3), f]))
    bunny = bunny.texture_map_to_plane()
    checker = ((np.indices((256, 256)) // 32).sum(axis=0) % 2 * 155 + 100).astype(np.uint8)
    vp.add_mesh(bunny, name="textured_bunny", texture=np.dstack([checker] * 3))
    actor = vp.plotter.renderer.actors["textured_bunny"]
    assert actor.texture is not None
    with pytest.raises(ValueError, match="texture coordinates"):
        vp.show_mesh(pv.PolyData(v), name="y", texture=np.dstack([checker] * 3))
    vp.reset_view()
    vp.screenshot(shots / "viewport_mesh.png")
    vp.remove("deviation_mesh")
    assert vp.actor_names() == ["textured_bunny"]



def test_hidden_clouds_stay_hidden_when_restyled(window):
    """Unticking "view clouds" hides the clouds and their scale bar; a new colour map redraws
    the clouds and must keep both hidden until the box is ticked again."""
    vp = window.viewport
    rng = np.random.default_rng(0)
    for k in range(2):
        pts = rng.normal([0.0, 0.0, 1100.0], 20.0, (500, 3))
        vp.show_cloud(f"view_{k:03d}", pts, {"z": pts[:, 2], "intensity": rng.random(500)})
    bars = vp.plotter.scalar_bars
    vp.show_clouds.setChecked(False)
    for key in ("intensity", "z", "solid", "z"):
        vp.color_by.setCurrentText(key)
        actors = vp.plotter.renderer.actors
        assert not any(actors[f"view_{k:03d}"].GetVisibility() for k in range(2)), key
        assert not any(bar.GetVisibility() for bar in bars.values()), key
    vp.show_clouds.setChecked(True)
    actors = vp.plotter.renderer.actors
    assert all(actors[f"view_{k:03d}"].GetVisibility() for k in range(2))
    from fringescan.app.viewport import scale_bar_title

    title = scale_bar_title("z", "mm")
    assert list(bars.keys()) == [title] and bars[title].GetVisibility()

def test_gui_subcommand_and_project_refusals(tmp_path):
    import argparse
    import json

    from fringescan.app.cli_gui import add_commands, cmd_gui
    from fringescan.app.project import load_project

    ap = argparse.ArgumentParser(prog="fringescan")
    add_commands(ap.add_subparsers())
    args = ap.parse_args(["gui", "p.fsproj"])
    assert args.func is cmd_gui and args.project == "p.fsproj"
    bad = tmp_path / "new.fsproj"
    bad.write_text(json.dumps({"format": "fringescan-project", "version": 99}))
    with pytest.raises(ValueError, match="new.fsproj: project format version 99 is newer"):
        load_project(bad)
    (tmp_path / "x.fsproj").write_text("{not json")
    with pytest.raises(ValueError, match="x.fsproj: not valid JSON"):
        load_project(tmp_path / "x.fsproj")
